"""A device whose spec says ``frames = true`` delivers its channels' blocks of one time as one
FrameBlock (acquire/framing.py), through the real adapter and acquisition loop; blocks that do
not share a clock stay as they came."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest

from acquire.framing import group_frames
from acquire.node import AcquisitionNode
from acquire.registry import make_adapter
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import parse_devices
from tests.support.adapters import no_leaks

T0 = 1_700_000_000_000_000_000


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


def _b(ch: str, seq: int, start: int = T0, n: int = 4, source: str = "d") -> SampleBlock:
    return SampleBlock(ch, start, 100.0, np.arange(n, dtype=float) + seq, seq, "m", source)


def test_group_frames_keeps_order_and_what_does_not_line_up() -> None:
    ev = Event("axle", T0, "d")
    t1 = T0 + 40_000_000
    items = [_b("a", 0), _b("a", 1, t1), _b("b", 0), _b("b", 1, t1), _b("c", 1, t1, n=3),
             ev, _b("a", 2), _b("a", 2, source="e")]
    out = group_frames(items)
    assert [type(x).__name__ for x in out] == ["FrameBlock", "FrameBlock", "SampleBlock",
                                               "Event", "SampleBlock", "SampleBlock"]
    f0, f1 = out[0], out[1]
    assert f0.channels == ("a", "b") and f0.seq == 0 and f0.units == ("m", "m")
    assert f1.channels == ("a", "b") and f1.seq == 1 and f1.start_ns == t1
    np.testing.assert_array_equal(f0.values, [items[0].values, items[2].values])
    assert out[2] is items[4] and out[3] is ev  # no block moves past an event


def test_group_frames_never_reorders_one_channel() -> None:
    t1 = T0 + 40_000_000
    # b's block at t1 first, then a's two: grouping would put a's t1 before its t0
    run = [_b("b", 1, t1), _b("a", 0), _b("a", 1, t1)]
    assert group_frames(run) == run
    twice = [_b("a", 0), _b("a", 0)]
    assert group_frames(twice) == twice


def test_sim_device_with_frames_delivers_one_frame_per_block_time() -> None:
    rng = np.random.default_rng(2)
    n = 512
    sig = {"w:s1": rng.uniform(-0.01, 0.01, n), "w:s2": rng.uniform(-0.01, 0.01, n)}
    (spec,) = parse_devices([{
        "id": "sim1", "kind": "sim_serial", "protocol": "keyence", "rate_hz": 1000.0,
        "block_size": 128, "frames": True,
        "channels": [{"name": "w:s1", "scale": 0.001, "head": 0},
                     {"name": "w:s2", "scale": 0.001, "head": 1}]}], "sim.toml")
    assert spec.frames
    q: queue.Queue = queue.Queue()
    got: list = []
    with AcquisitionNode([make_adapter(spec, sig)], q.put):
        deadline = time.monotonic() + 20.0
        while sum(x.n * len(x.channels) for x in got if isinstance(x, FrameBlock)) < 2 * n:
            assert time.monotonic() < deadline, got
            try:
                got.append(q.get(timeout=0.5))
            except queue.Empty:
                continue
    frames = [x for x in got if isinstance(x, FrameBlock)]
    assert not [x for x in got if isinstance(x, SampleBlock)]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert all(f.channels == ("w:s1", "w:s2") and f.source == "sim1" for f in frames)
    for k, name in enumerate(("w:s1", "w:s2")):
        values = np.concatenate([f.values[k] for f in frames])
        np.testing.assert_allclose(values, sig[name], rtol=0, atol=1e-11)


def test_frames_key_must_be_a_bool() -> None:
    with pytest.raises(ConfigError, match="frames"):
        parse_devices([{"id": "x", "kind": "sim_serial", "protocol": "plain", "rate_hz": 10.0,
                        "frames": 1, "channels": [{"name": "w:s1"}]}], "sim.toml")
