"""End to end with device frames: the demo's two displacement sensors on one simulated serial
device (two heads, ``frames = true``) → one bridgeid.FrameBlock per block time over Zenoh → the
pipeline child (feed_frame, the MCAP writer thread) → the log holds every frame, once, as
``/frame/<device>``; both passages are identified and re-identifying the log reproduces every
logged result exactly (without the loop, to stay cheap)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from pipeline.app.live import run_with_child_pipeline
from pipeline.core.config import parse_site
from pipeline.sim.streams import passage_series
from replay.reader import open_log
from replay.reidentify import compare_results, reidentify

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


def test_frames_end_to_end_are_logged_identified_and_replayed(tmp_path: Path) -> None:
    text = frames_text()
    site = parse_site(text, "<demo-frames>")
    assert [d.frames for d in site.devices] == [True, False]
    series = passage_series(site)
    child, counters = run_with_child_pipeline(site, text, signals=series.signals,
                                              log_dir=str(tmp_path), passages=2, timeout=120.0,
                                              diagnose=False)
    assert child.proc.returncode == 0, child.lines[-5:]
    results = [r for r in child.results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok", "ok"], results
    for r in results:
        assert abs(r["EI"] - series.recording.EI) < 3 * r["EI_std"]
    (log_path,) = sorted(tmp_path.glob("*.mcap"))
    seqs: list[int] = []
    with open_log(log_path) as log:
        assert not [t for t, i in log.metadata.topics.items() if i.kind == "raw"]
        for msg in log.messages(kinds=("frame",)):
            assert msg.channel == "laser4" and msg.decoded.channels == ("w:s4", "w:s3")
            seqs.append(msg.decoded.seq)
    assert counters.blocks["w:s3"] == counters.blocks["w:s4"] == len(seqs) > 100
    assert sorted(seqs) == list(range(len(seqs)))  # every frame logged once
    assert child.summary["received"]["frame"] == len(seqs)
    re = reidentify(str(log_path), diagnose=False)
    assert len(re.results) == len(re.logged) == 2
    assert compare_results(re.results, re.logged) == 0.0
