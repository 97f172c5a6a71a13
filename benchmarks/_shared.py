"""Where the benchmarks find the full-size probes: ../shared/probes beside the repository (not shipped)."""

import sys
from pathlib import Path

from sparselight.envmap import bundled_probe, bundled_probe_names, read_envmap

SHARED_PROBES = Path(__file__).resolve().parents[1] / ".." / "shared" / "probes"


def probe_files(folder):
    """The .exr/.hdr files in ``folder``, sorted; exits with a one-line message when there are none."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".exr", ".hdr")) if folder.is_dir() else []
    if not files:
        sys.exit(f"{folder}: no .exr/.hdr probes there (this benchmark needs the full-size probes; pass --probes DIR)")
    return files


def probes(folder):
    """(name, envmap) of the full-size probes in ``folder`` when it has any, else the bundled copies; and which."""
    if folder is not None and folder.is_dir() and any(p.suffix.lower() in (".exr", ".hdr") for p in folder.iterdir()):
        return [(p.stem, read_envmap(p)) for p in probe_files(folder)], f"probes from {folder.resolve()}"
    return [(n, bundled_probe(n)) for n in bundled_probe_names()], "bundled 256×128 probes (no ../shared/probes)"
