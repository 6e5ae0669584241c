"""The committed demo recording replays to its expected results."""

from __future__ import annotations

import json
from pathlib import Path

from replay.reader import open_log
from replay.reidentify import compare_results, reidentify

HERE = Path(__file__).resolve().parent.parent / "recordings"


def test_golden_recording_reproduces_expected_and_logged_results():
    log = HERE / "demo-golden.mcap"
    expected = json.loads((HERE / "demo-golden.expected.json").read_text())
    re = reidentify(str(log))
    assert [(r["stage"], r["status"]) for r in re.results] == [
        ("identify", "ok"), ("diagnosis", "ok")] * 3
    assert compare_results(re.results, expected) == 0.0
    assert compare_results(re.results, re.logged) == 0.0
    for new, old in zip(re.results, expected):
        assert new["window_ns"] == old["window_ns"]
        if new["stage"] == "identify":
            assert [s["W0"] for s in new["per_sensor"]] == [s["W0"] for s in old["per_sensor"]]
        else:
            assert new["effects"] == old["effects"]


def test_golden_recording_is_self_describing():
    with open_log(HERE / "demo-golden.mcap") as log:
        meta = log.metadata
    assert meta.site == "a2-demo"
    assert "[structure]" in meta.site_config_text
    assert meta.software_version
    assert (HERE / "demo-golden.mcap").stat().st_size <= 5 * 2**20
