"""End to end with device frames: the demo's two displacement sensors on one simulated serial
device (two heads, ``frames = true``) → one bridgeid.FrameBlock per block time over Zenoh → the
pipeline child (feed_frame, the MCAP writer thread, the live view) → the log holds every frame,
once, as ``/frame/<device>``; both passages are identified, re-identifying the log reproduces
every logged result exactly (without the loop, to stay cheap), and a Foxglove client is shown
each channel's rows decimated to 100 Hz, none missing."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from pipeline.core.site.config import parse_site
from pipeline.core.transport import free_port
from pipeline.sim.streams import passage_series
from pipeline.stream.decimate import decimate
from replay.reader import open_log
from replay.reidentify import compare_results, reidentify
from tests.support.foxglove_client import run_watched

LASER = '''[[devices.channels]]
name = "w:s4"
scale = 0.001                             # the device speaks mm
range = [-0.5, 0.5]
'''
CAN_S3 = '''[[devices.channels]]
message = "DISP_A"
signal = "Disp1"
name = "w:s3"
scale = 0.001
'''


def frames_text() -> str:
    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    assert LASER in text and CAN_S3 in text
    text = text.replace("passages = 3", "passages = 2")
    text = text.replace(CAN_S3, "")
    return text.replace(LASER, 'frames = true\n' + LASER.replace('range', 'head = 0\nrange')
                        + '[[devices.channels]]\nname = "w:s3"\nscale = 0.001\nhead = 1\n')


def test_frames_end_to_end_are_logged_identified_replayed_and_shown(tmp_path: Path) -> None:
    text = frames_text()
    site = parse_site(text, "<demo-frames>")
    assert [d.frames for d in site.devices] == [True, False]
    series = passage_series(site)
    (child, counters), client = run_watched(site, text, series.signals, tmp_path, free_port(),
                                            passages=2, diagnose=False)
    assert child.proc.returncode == 0, child.lines[-5:]
    results = [r for r in child.results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok", "ok"], results
    for r in results:
        assert abs(r["EI"] - series.recording.EI) < 3 * r["EI_std"]
    (log_path,) = sorted(tmp_path.glob("*.mcap"))
    frames = []
    with open_log(log_path) as log:
        assert not [t for t, i in log.metadata.topics.items() if i.kind == "raw"]
        for msg in log.messages(kinds=("frame",)):
            assert msg.channel == "laser4" and msg.decoded.channels == ("w:s4", "w:s3")
            frames.append(msg.decoded)
    seqs = [f.seq for f in frames]
    assert counters.blocks["w:s3"] == counters.blocks["w:s4"] == len(seqs) > 100
    assert sorted(seqs) == list(range(len(seqs)))  # every frame logged once
    assert child.summary["received"]["frame"] == len(seqs)
    re = reidentify(str(log_path), diagnose=False)
    assert len(re.results) == len(re.logged) == 2
    assert compare_results(re.results, re.logged) == 0.0
    assert child.summary["view"]["dropped"] == 0
    for k, channel in enumerate(("w:s4", "w:s3")):  # the view: each row, decimated
        shown = client.messages[f"/bridgeid/{channel.replace(':', '/')}"]
        values = np.concatenate([f.values[k] for f in frames])
        expected = decimate(values, frames[0].start_ns, frames[0].rate_hz, 2)  # 200 → 100 Hz
        by_time = dict(zip(expected.t_ns.tolist(), zip(expected.mean.tolist(),
                                                       expected.min.tolist(),
                                                       expected.max.tolist())))
        assert len(shown) == len(by_time) > 1000
        for t, m in shown:
            assert (m["value"], m["min"], m["max"]) == by_time[t]
