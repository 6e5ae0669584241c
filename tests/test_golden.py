"""The committed demo recording replays to its expected results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from replay.reader import open_log
from replay.reidentify import (
    REPRODUCED_RTOL,
    compare_results,
    describe_reproduction,
    reidentify,
)

HERE = Path(__file__).resolve().parent.parent / "recordings"


def test_golden_recording_reproduces_expected_and_logged_results():
    log = HERE / "demo-golden.mcap"
    expected = json.loads((HERE / "demo-golden.expected.json").read_text())
    re = reidentify(str(log))
    assert [(r["stage"], r["status"]) for r in re.results] == [
        ("identify", "ok"), ("diagnosis", "ok")] * 3
    # Recorded on another machine: the same to rounding (replay.reidentify.REPRODUCED_RTOL).
    assert compare_results(re.results, expected) <= REPRODUCED_RTOL
    assert compare_results(re.results, re.logged) <= REPRODUCED_RTOL
    for new, old in zip(re.results, expected):
        assert new["window_ns"] == old["window_ns"]
        if new["stage"] == "identify":
            np.testing.assert_allclose([s["W0"] for s in new["per_sensor"]],
                                       [s["W0"] for s in old["per_sensor"]],
                                       rtol=REPRODUCED_RTOL, atol=0)
        else:
            assert [e["name"] for e in new["effects"]] == [e["name"] for e in old["effects"]]


def test_golden_recording_is_self_describing():
    with open_log(HERE / "demo-golden.mcap") as log:
        meta = log.metadata
    assert meta.site == "a2-demo"
    assert "[structure]" in meta.site_config_text
    assert meta.software_version
    assert (HERE / "demo-golden.mcap").stat().st_size <= 5 * 2**20


def test_a_reproduction_is_exact_or_to_rounding():
    """The word a re-identification prints: rounding (another machine's SIMD, 1e-15) is a
    reproduction and says so; a difference a thousand times above it is not."""
    assert describe_reproduction(0.0) == "yes"
    assert describe_reproduction(1.05e-15) == "yes (to rounding: max rel. diff 1.05e-15)"
    assert describe_reproduction(1e-9) == "no (max rel. diff 1e-09)"
    assert describe_reproduction(float("inf")) == "no (max rel. diff inf)"
