"""The committed demo recording replays to its expected results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from replay.reader import open_log
from replay.reidentify import (
    REPRODUCED_RTOL,
    compare_stages,
    describe_reproduction,
    reidentify,
    reproduced,
)

HERE = Path(__file__).resolve().parent.parent / "recordings"


def test_golden_recording_reproduces_expected_and_logged_results():
    log = HERE / "demo-golden.mcap"
    expected = json.loads((HERE / "demo-golden.expected.json").read_text())
    re = reidentify(str(log))
    assert [(r["stage"], r["status"]) for r in re.results] == [
        ("identify", "ok"), ("diagnosis", "ok")] * 3
    # Recorded on another machine: the same to rounding (replay.reidentify.REPRODUCED_RTOL).
    assert reproduced(compare_stages(re.results, expected))
    assert reproduced(compare_stages(re.results, re.logged))
    for new, old in zip(re.results, expected):
        assert new["window_ns"] == old["window_ns"]
        if new["stage"] == "identify":
            np.testing.assert_allclose([s["W0"] for s in new["per_sensor"]],
                                       [s["W0"] for s in old["per_sensor"]],
                                       rtol=REPRODUCED_RTOL["identify"], atol=0)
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
    """The word a re-identification prints: rounding is a reproduction and says so, per stage
    (another machine's BLAS kernels: 1e-15 in an identification, 1e-8 in a loop's σ); a
    difference a thousand times above a stage's tolerance is not."""
    assert describe_reproduction({"identify": 0.0, "diagnosis": 0.0}) == "yes"
    assert describe_reproduction({"identify": 1.05e-15, "diagnosis": 1.5e-8}) == (
        "yes (to rounding: max rel. diff identify 1.05e-15, diagnosis 1.5e-08)")
    assert describe_reproduction({"identify": 1e-9}) == "no (max rel. diff identify 1e-09)"
    assert not reproduced({"identify": 0.0, "diagnosis": 1e-3})
    assert not reproduced({"campaign": 1e-9})  # a stage without its own: the strict one
    assert describe_reproduction({"passages": float("inf")}) == "no (max rel. diff passages inf)"
