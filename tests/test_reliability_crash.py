"""Crash safety and Zenoh faults, through a real ``bridgeid pipeline``
child process.

The pipeline child is SIGKILLed in the middle of a passage while the acquisition (this process,
real pty, real-time pace) goes on publishing and logging locally. Then:

* its MCAP log, cut without a footer, is rebuilt by ``bridgeid recover``; every block it received
  more than one flush interval before the kill is in the rebuilt file (the loss is measured);
* a restarted pipeline child catches up from the acquisition's history caches
  (``pipeline/core/history.py``, ``[zenoh] history_s``): the interrupted passage is identified whole,
  flagged ``catch_up``, and so is the passage before it (reported again, same window);
* without history (``history_s = 0``) the restarted child starts a fresh segment: the
  interrupted passage is never reported as identified, the next passage is;
* the acquisition's own local log holds every block, including those published while no
  pipeline was subscribed.
"""

from __future__ import annotations

import signal
import time
from dataclasses import replace
from pathlib import Path

import pytest
from reliability_harness import SHORT_SPAN, Run, logged_blocks, read_messages, specs_of

from acquire.serial.simulated import SimSerialAdapter
from pipeline.app.cli import main
from pipeline.core.site.config import parse_site
from pipeline.sim.streams import passage_series
from replay.reader import open_log

FLUSH_S = 0.5


@pytest.mark.parametrize("history_s", [60.0, 0.0], ids=["history", "no-history"])
def test_sigkill_mid_passage_recover_and_restart(tmp_path: Path, history_s: float) -> None:
    text = SHORT_SPAN.replace("interval = 5.0", "interval = 7.0") + (
        f"\n[logging]\nflush_interval_s = {FLUSH_S}\nfsync = false\n"
        f"\n[zenoh]\nhistory_s = {history_s}\n")
    site = parse_site(text, "<short span>")
    series = passage_series(site)
    rate = series.rate_hz
    spec = replace(specs_of(site)["laser"], pace=1.0)
    laser = SimSerialAdapter(spec, {"w:s1": series.signals["w:s1"]})
    kill_at = int(12.5 * rate)  # passage 2: onset 12.0 s, decay ~14.9 s (record time)
    with Run(site, text, [laser], tmp_path) as run:
        first = run.start_child()
        acq = run.start_acquisition()
        assert run.wait_until(lambda: acq.counters.samples.get("w:s1", 0) >= kill_at, 30.0)
        first.proc.send_signal(signal.SIGKILL)
        t_kill = time.time_ns()
        first.proc.wait(10.0)
        first_results = list(first.results)
        second = run.start_child()  # same endpoint; the acquisition's session reconnects
        results = run.wait_results(3 if history_s else 1, timeout=40.0, child=second)
        assert laser.sensor is not None and laser.sensor.wait_done(40.0)
        acq.stop()
        run.acq = None
        sent = dict(acq.counters.blocks)
        run.wait_until(lambda: sum(1 for b in logged_blocks(_files(run, second))) > 0, 10.0)
        run.child.stop()
    assert first.proc.returncode == -signal.SIGKILL

    # -- the killed child's log: unreadable as is, rebuilt by `bridgeid recover`
    (broken,) = _files(run, first)
    try:
        open_log(broken).close()
        raise AssertionError("a SIGKILLed log should have no footer")
    except Exception as exc:  # noqa: BLE001 - LogError pointing at recover
        assert "recover" in str(exc)
    fixed = tmp_path / "fixed.mcap"
    assert main(["recover", str(broken), str(fixed)]) == 0
    with open_log(fixed) as log:
        recovered = [m.decoded for m in log.messages(kinds=("raw",))]
        assert log.metadata.site == site.name
    # -- loss bounded by the flush interval: compare with the acquisition's local log
    local = [(lt, _block(d)) for p in sorted(run.acq_log.glob("*.mcap"))
             for t, lt, d in read_messages(p) if t.startswith("/raw/")]
    assert sorted(b.seq for _, b in local) == list(range(sent["w:s1"]))  # nothing lost locally
    got = {b.seq for b in recovered}
    assert got == set(range(len(got)))  # a prefix: complete up to the cut
    lost = [(lt, b) for lt, b in local if lt < t_kill and b.seq not in got]
    lost_s = (t_kill - min(lt for lt, _ in lost)) / 1e9 if lost else 0.0
    assert lost_s <= FLUSH_S + 0.3, (lost_s, len(lost))
    print(f"\nSIGKILL: flush interval {FLUSH_S} s; recovered {len(got)} blocks; lost "
          f"{len(lost)} blocks = the last {lost_s:.3f} s before the kill "
          f"({len(lost) * spec.block_size} samples); the acquisition's local log kept all "
          f"{sent['w:s1']}")

    first_passages = [r for r in first_results if r.get("stage") != "diagnosis"]
    assert [r["status"] for r in first_passages] == ["ok"]
    t0 = local[0][1].start_ns

    def onset_s(r: dict) -> float:
        return (r["window_ns"]["onset"] - t0) / 1e9

    if history_s:
        # -- caught up from the acquisition's cache: passages 1 (again) and 2 (interrupted)
        assert [r["status"] for r in results[:3]] == ["ok", "ok", "ok"], results
        again, interrupted, after = results[:3]
        assert again["catch_up"] and interrupted["catch_up"]
        assert again["window_ns"] == first_passages[0]["window_ns"]  # the same passage, again
        assert abs(again["EI"] / first_passages[0]["EI"] - 1) < 1e-9
        assert 10.0 < onset_s(interrupted) < 14.0 and onset_s(after) > 17.0
        # the restarted child's own log holds every block, from its cache and live, once each
        caught = sorted(b.seq for b in logged_blocks(_files(run, second)))
        assert caught == list(range(sent["w:s1"])), (len(caught), sent)
        for r in (interrupted, after):
            assert abs(r["EI"] / series.recording.EI - 1) < 1e-2
            assert abs(r["EI"] / series.recording.EI - 1) < 4 * r["EI_std"] / r["EI"]
        print(f"history: the restarted child logged {len(caught)} of {sent['w:s1']} blocks "
              f"(cache + live, no duplicate); interrupted passage EI {interrupted['EI']:.5e} "
              f"± {interrupted['EI_std']:.2e} (true {series.recording.EI:.5e})")
        return

    # -- no history: the interrupted passage is never reported identified
    assert results and results[0]["status"] == "ok", results
    t_passage3 = results[0]["window_ns"]["onset"]
    assert (t_passage3 - t0) / 1e9 > 17.0, "the first result after the restart is passage 3"
    assert all(r["status"] != "ok" or (r["window_ns"]["onset"] - t0) / 1e9 > 17.0
               for r in results)
    assert abs(results[0]["EI"] / series.recording.EI - 1) < 1e-2


def _files(run: Run, child) -> list[Path]:
    """MCAP files a child wrote (each child starts its own file)."""
    idx = run.children.index(child)
    files = sorted(run.pipe_log.glob("*.mcap"))
    return [files[idx]] if idx < len(files) else []


def _block(data: bytes):
    from pipeline.core import wire
    return wire.decode_block(data)
