"""`bridgeid identify --diagnose --report DIR`: the closed-loop JSON keys and the report."""

from __future__ import annotations

import json

from pipeline.app.cli import main
from pipeline.core.csvdata import write_csv
from tests.support.scenarios import EI_TRUE, simulate, site_toml


def test_identify_writes_the_loop_keys_and_a_report(tmp_path):
    sc = simulate("speed_profile", 3)
    site = tmp_path / "site.toml"
    site.write_text(site_toml())
    data = tmp_path / "rec.csv"
    write_csv(data, sc.record.t, sc.record.channels)
    out = tmp_path / "out.json"
    rep = tmp_path / "report"
    assert main(["identify", str(data), "--config", str(site), "--json", str(out),
                 "--report", str(rep)]) == 0
    js = json.loads(out.read_text())
    for key in ("EI", "EI_before", "EI_after", "EI_std", "residual_before", "residual_after",
                "effects", "unexplained", "per_sensor", "window"):
        assert key in js, key
    assert js["EI"] == js["EI_after"]
    assert [e["name"] for e in js["effects"]] == ["speed_profile"]
    e = js["effects"][0]
    assert set(e) == {"name", "params", "params_std", "criterion"}
    assert e["criterion"]["delta_bic"] > 10
    assert abs(js["EI_after"] / EI_TRUE - 1) < 0.01 < abs(js["EI_before"] / EI_TRUE - 1)
    assert js["residual_after"] < js["residual_before"]
    md = (rep / "report.md").read_text()
    assert "speed_profile" in md and "EI before" in md
    for fig in ("fit.png", "residuals.png", "integrals.png", "effects.png"):
        assert (rep / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_diagnose_keeps_the_core_report(tmp_path):
    sc = simulate("clean", 0)
    site = tmp_path / "site.toml"
    site.write_text(site_toml())
    data = tmp_path / "rec.csv"
    write_csv(data, sc.record.t, sc.record.channels)
    out = tmp_path / "out.json"
    assert main(["identify", str(data), "--config", str(site), "--json", str(out),
                 "--no-diagnose"]) == 0
    js = json.loads(out.read_text())
    assert "EI" in js and "effects" not in js
