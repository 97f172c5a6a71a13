"""Reports: Markdown tables and self-contained HTML pages around the figures of `sparselight.plot`."""

import html
from pathlib import Path

from .io import atomic_write

__all__ = ["write_html", "markdown_table"]


def markdown_table(header, rows, fmt="{:.2f}"):
    """A Markdown table; floats formatted with ``fmt``."""

    def cell(v):
        return fmt.format(v) if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_html(path, title, sections):
    """A self-contained HTML page from (heading, markdown-ish text, [png names]) sections.

    Text is escaped; Markdown tables (lines starting with '|') become HTML tables.
    """
    parts = [
        f"<!doctype html><meta charset='utf-8'><title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}"
        "img{max-width:100%}</style>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    for heading, text, images in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        table = []
        for line in text.splitlines() + [""]:
            if line.startswith("|"):
                table.append(line)
                continue
            if table:
                rows = [r.strip("|").split("|") for r in table if not set(r) <= set("|-: ")]
                head, body = rows[0], rows[1:]
                parts.append(
                    "<table><tr>"
                    + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head)
                    + "</tr>"
                    + "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in r) + "</tr>" for r in body)
                    + "</table>"
                )
                table = []
            if line.strip():
                parts.append(f"<p>{html.escape(line)}</p>")
        for img in images:
            parts.append(f"<p><img src='{html.escape(str(img))}'></p>")
    text = "\n".join(parts)
    atomic_write(Path(path), lambda tmp: tmp.write_text(text))
    return Path(path)
