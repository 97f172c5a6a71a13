"""The demo's quick run writes a complete report with finite numbers."""

import json
import math

from sparselight.demo import run_demo
from sparselight.methods import comparison


def test_quick_demo_writes_a_complete_report(tmp_path):
    summary = run_demo(tmp_path, quick=True, cache=tmp_path / "cache", progress=False, log=lambda msg: None)
    for name in (
        "report.html",
        "report.md",
        "results.json",
        "recovery.png",
        "transfer.png",
        "lights.png",
        "coefficients.png",
        "insertion.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    results = json.loads((tmp_path / "results.json").read_text())
    assert [m["method"] for m in results["methods"]] == [label for label, _, _ in comparison()]
    for m in results["methods"]:
        for key in ("recovery_rms255", "transfer_rms255", "recovery_rel_l2", "transfer_rel_l2", "fit_s"):
            assert math.isfinite(m[key]), (m["method"], key)
    html = (tmp_path / "report.html").read_text()
    assert "recovery.png" in html and "<table>" in html
    assert len(list((tmp_path / "lights").glob("*.json"))) == len(results["methods"])
    assert summary["report"].endswith("report.html")
