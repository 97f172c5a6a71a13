"""The paper's experiments, reproducible from one command each.

- ``sparselight experiment paper``: Tables 1–3 and the synthetic figures (`paper`, its report
  `paper_report`, the modern peer `peer`);
- ``sparselight experiment photos``: Tables 4–5 on synthesised photos (`photos`, `photos_report`).

What they share (configuration, the compared methods, the fit runner, probes, render caches) is in
`_common`.
"""
