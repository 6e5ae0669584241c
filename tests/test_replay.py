"""Reading logs, reassembling channel arrays, replay over Zenoh, recovery after SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline.app.cli import main as cli_main
from pipeline.core import transport as tr
from pipeline.core import wire
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import DataError, LogError
from pipeline.service.recorder import LoggingSettings, McapRecorder
from replay.player import Player, Progress
from replay.reader import load_passage_arrays, open_log
from replay.recover import recover

CONFIG = '[site]\nname = "a9"\n'
RATE = 1000.0
N = 100  # samples per block
DT_BLOCK = int(N * 1e9 / RATE)


def _block(ch: str, i: int, rng: np.random.Generator, t0: int = 1_000_000_000,
           seq: int | None = None) -> SampleBlock:
    return SampleBlock(ch, t0 + i * DT_BLOCK, RATE, rng.standard_normal(N),
                       i if seq is None else seq, "m", "sim")


def _record(path_dir: Path, blocks, events=(), settings=None) -> Path:
    with McapRecorder(path_dir, "a9", CONFIG, "0.1.0", settings or LoggingSettings()) as rec:
        for b in blocks:
            rec.write_block(b, log_time_ns=b.start_ns + DT_BLOCK)  # received one block later
        for e in events:
            rec.write_event(e, log_time_ns=e.time_ns)
        return rec.current_path


def test_open_log_metadata_and_log_time_order(tmp_path) -> None:
    rng = np.random.default_rng(0)
    blocks = [_block(ch, i, rng) for i in range(30) for ch in ("w:s1", "w:s2")]
    events = [Event("axle", 1_000_000_000 + k * 250_000_000, "det0") for k in range(4)]
    # small chunks, events written last but in the middle of the time range
    path = _record(tmp_path, blocks, events, LoggingSettings(chunk_size=2048))
    with open_log(path) as log:
        md = log.metadata
        assert (md.site, md.software_version, md.site_config_text) == ("a9", "0.1.0", CONFIG)
        assert md.counts == {"/raw/w:s1": 30, "/raw/w:s2": 30, "/event": 4}
        assert md.topics["/raw/w:s1"].kind == "raw" and md.topics["/raw/w:s1"].channel == "w:s1"
        assert md.start_ns == events[0].time_ns and md.end_ns == blocks[-1].start_ns + DT_BLOCK
        msgs = list(log.messages())
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times) and len(msgs) == 64
    ev = [m for m in msgs if m.kind == "event"]
    assert [m.decoded for m in ev] == events
    raw = [m for m in msgs if m.kind == "raw"]
    assert all(m.data == wire.encode_block(m.decoded) for m in raw)
    assert all(m.publish_time_ns == m.decoded.start_ns for m in raw)


def test_messages_stream_without_holding_the_log(tmp_path) -> None:
    rng = np.random.default_rng(1)
    blocks = (SampleBlock("w:s1", i * 10**9, 1000.0, rng.standard_normal(1000), i)
              for i in range(2000))  # 16 MB of samples
    path = _record(tmp_path, blocks, settings=LoggingSettings(chunk_size=256 * 1024,
                                                              compression="none"))
    assert path.stat().st_size > 15e6
    with open_log(path) as log:
        tracemalloc.start()
        try:
            n = sum(1 for _ in log.messages(decode=False))
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    assert n == 2000
    assert peak < 3e6, f"peak {peak / 1e6:.1f} MB while reading a 16 MB log"


def test_load_passage_arrays_reassembles_channels(tmp_path) -> None:
    rng = np.random.default_rng(2)
    s1 = [_block("w:s1", i, rng) for i in range(20)]
    # s2 starts 3 samples later (a different device), same rate
    s2 = [_block("w:s2", i, rng, t0=1_003_000_000) for i in range(20)]
    path = _record(tmp_path, [b for pair in zip(s1, s2, strict=True) for b in pair])
    pa = load_passage_arrays(path)
    np.testing.assert_array_equal(pa.series["w:s1"].values,
                                  np.concatenate([b.values for b in s1]))
    assert pa.series["w:s2"].start_ns == 1_003_000_000 and pa.gaps == []
    assert pa.rate_hz == RATE and pa.start_ns == 1_003_000_000
    assert pa.t.shape == (1997,) and pa.t[1] == pytest.approx(1e-3)
    np.testing.assert_array_equal(pa.channels["w:s1"], pa.series["w:s1"].values[3:])
    np.testing.assert_array_equal(pa.channels["w:s2"], pa.series["w:s2"].values[:1997])
    only = load_passage_arrays(path, ["w:s2"])
    assert list(only.series) == ["w:s2"]
    with pytest.raises(DataError, match="w:s9"):
        load_passage_arrays(path, ["w:s9"])


def test_gap_is_an_error_or_marked_never_bridged(tmp_path) -> None:
    rng = np.random.default_rng(3)
    blocks = [_block("w:s1", i, rng) for i in range(10) if i != 4]  # block 4 lost
    path = _record(tmp_path, blocks)
    with pytest.raises(DataError, match=r"w:s1.*gap after block seq 3.*100 samples missing"):
        load_passage_arrays(path)
    pa = load_passage_arrays(path, on_gap="mark")
    v = pa.series["w:s1"].values
    assert v.shape == (1000,) and np.isnan(v[400:500]).all() and not np.isnan(v[:400]).any()
    assert [(g.after_seq, g.next_seq, g.missing) for g in pa.gaps] == [(3, 5, 100)]


def test_time_jump_with_contiguous_seq_is_a_gap(tmp_path) -> None:
    rng = np.random.default_rng(4)
    blocks = [_block("w:s1", i, rng) for i in range(3)]
    blocks.append(SampleBlock("w:s1", blocks[-1].end_ns + 50_000_000, RATE,
                              rng.standard_normal(N), 3))  # seq fine, 50 samples of time lost
    path = _record(tmp_path, blocks)
    with pytest.raises(DataError, match="50 samples missing"):
        load_passage_arrays(path)


@pytest.mark.parametrize("bad", ["overlap", "offgrid", "rate"])
def test_inconsistent_blocks_always_raise(tmp_path, bad: str) -> None:
    rng = np.random.default_rng(5)
    blocks = [_block("w:s1", i, rng) for i in range(2)]
    start = {"overlap": blocks[-1].end_ns - 10_000_000, "offgrid": blocks[-1].end_ns + 500_000,
             "rate": blocks[-1].end_ns}[bad]
    rate = 500.0 if bad == "rate" else RATE
    blocks.append(SampleBlock("w:s1", start, rate, rng.standard_normal(N), 2))
    path = _record(tmp_path, blocks)
    with pytest.raises(DataError, match="w:s1"):
        load_passage_arrays(path, on_gap="mark")


def test_open_log_on_a_cut_file_points_to_recover(tmp_path) -> None:
    rng = np.random.default_rng(6)
    path = _record(tmp_path, [_block("w:s1", i, rng) for i in range(50)])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(LogError, match="recover"):
        open_log(cut)
    with pytest.raises(LogError):
        open_log(tmp_path / "missing.mcap")


# ------------------------------------------------------------------ replay over Zenoh


@pytest.fixture
def peers():
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    a = tr.open_session(listen)
    b = tr.open_session(tr.loopback_settings(port, listen=False))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.mark.parametrize("speed", [None, 20.0])
def test_player_republishes_the_recorded_bytes(tmp_path, peers, speed) -> None:
    rng = np.random.default_rng(7)
    blocks = [_block(ch, i, rng) for i in range(10) for ch in ("w:s1", "w:s2")]
    events = [Event("axle", 1_000_000_000 + 300_000_000, "det0", data={"axle": 1})]
    path = _record(tmp_path, blocks, events)
    with open_log(path) as log:
        recorded = [(m.kind, m.data) for m in log.messages(decode=False)]
        span = log.metadata.end_ns - log.metadata.start_ns
    sa, sb = peers
    progress: list[Progress] = []
    with tr.Subscriber(sa, "replay") as sub, tr.Publisher(sb, "replay") as pub:
        for ch in ("w:s1", "w:s2"):
            assert pub.wait_for_subscribers("raw", ch, timeout=10)
        assert pub.wait_for_subscribers("event", timeout=10)
        report = Player(path, pub, speed=speed, progress=progress.append, progress_every=5).run()
        got = [sub.get(timeout=10) for _ in recorded]
    assert [(m.kind, m.payload) for m in got] == recorded
    assert report.sent == {"raw": 20, "event": 1} and report.total == 21 and not report.stopped
    assert progress[-1].sent == 21 and [p.sent for p in progress[:4]] == [5, 10, 15, 20]
    if speed is not None:
        # pacing never sends early: the last message waits for span / speed
        assert report.elapsed_s >= span * 1e-9 / speed
    assert report.log_span_ns == span


def test_player_stop_interrupts_pacing(tmp_path) -> None:
    rng = np.random.default_rng(8)
    path = _record(tmp_path, [_block("w:s1", i, rng) for i in range(100)])  # 10 s of data
    with tr.Publisher(tr.loopback_settings(), "x") as pub:
        player = Player(path, pub, speed=1.0,
                        progress=lambda p: player.stop() if p.sent >= 2 else None,
                        progress_every=1)
        report = player.run()
    assert report.stopped and report.sent["raw"] == 2
    with pytest.raises(DataError, match="speed"):
        Player(path, None, speed=0.0)  # type: ignore[arg-type]


# ------------------------------------------------------------------ recovery after SIGKILL

WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from pipeline.core.block import SampleBlock
    from pipeline.service.recorder import LoggingSettings, McapRecorder
    rec = McapRecorder(sys.argv[1], "a9", "[site]\\n", "0.1.0",
                       LoggingSettings(flush_interval_s=0.2, fsync=False, chunk_size=1 << 20))
    print(rec.current_path, flush=True)
    rng = np.random.default_rng(0)
    i = 0
    while True:
        rec.write_block(SampleBlock("w:s4", i * 100_000_000, 1000.0, rng.standard_normal(100), i))
        i += 1
        # written, flushed: the parent checks recovery against these
        print(i, rec.messages_flushed, flush=True)
        time.sleep(0.002)  # a data rate like a device's, not synchronisation
""")


def test_recover_after_sigkill_loses_at_most_the_last_interval(tmp_path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path / "logs")],
                            stdout=subprocess.PIPE, text=True)
    written = flushed = 0
    try:
        path = Path(proc.stdout.readline().strip())
        for line in proc.stdout:  # blocks until the child reports; the child stops only on kill
            written, flushed = map(int, line.split())
            if flushed >= 1 and written >= flushed + 20 and written > 150:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        for line in proc.stdout:  # anything printed before the kill landed
            written, flushed = map(int, line.split())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(LogError):
        open_log(path)
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert not report.complete and report.channels == 1 and report.bytes_lost >= 0
    # Everything flushed is there; only what came after the last flush (< one interval) is lost.
    assert flushed <= report.messages <= written
    with open(fixed, "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    assert [wire.decode_block(m.data).seq for _, _, m in msgs] == list(range(report.messages))
    with open_log(fixed) as log:
        assert log.metadata.site == "a9" and log.metadata.software_version == "0.1.0"


def test_recover_complete_file_and_cli(tmp_path, capsys) -> None:
    rng = np.random.default_rng(9)
    path = _record(tmp_path, [_block("w:s1", i, rng) for i in range(10)])
    report = recover(path, tmp_path / "same.mcap")
    assert report.complete and report.messages == 10 and report.bytes_lost == 0
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert cli_main(["recover", str(cut), str(tmp_path / "fixed.mcap")]) == 0
    assert "messages on" in capsys.readouterr().out
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert cli_main(["recover", str(tmp_path / "junk.mcap"), str(tmp_path / "j2.mcap")]) == 2
    assert not (tmp_path / "j2.mcap").exists()


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(offset, length in bytes) of each chunk record of a complete MCAP file, from its
    summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _seqs_in(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return sorted(wire.decode_block(m.data).seq for _, _, m in make_reader(f).iter_messages())


@pytest.mark.parametrize("damage", ["bit flip", "length 2^40"])
def test_recover_skips_a_damaged_chunk_and_keeps_every_intact_one_after_it(tmp_path,
                                                                          damage) -> None:
    rng = np.random.default_rng(4)
    path = _record(tmp_path, [_block("w:s1", i, rng) for i in range(400)],
                   settings=LoggingSettings(chunk_size=16 * 1024))
    chunks = _chunks(path)
    assert len(chunks) >= 5
    data = bytearray(path.read_bytes())
    start, length = chunks[2]
    if damage == "bit flip":
        data[start + length // 2] ^= 0x40  # inside the compressed records: the CRC fails
    else:  # the chunk record's own length: it cannot be followed, the next record is found
        data[start + 1: start + 9] = (2**40).to_bytes(8, "little")
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    assert len(report.damaged) == 1 and report.damaged[0][0] == start
    # skipped: that chunk by its own length, or (length unusable) up to the next valid record,
    # its message index: the chunk's bytes either way
    skipped = report.damaged[0][1]
    assert report.bytes_lost == skipped
    assert skipped == length
    kept = _seqs_in(fixed)
    assert len(kept) == report.messages and 0 < len(kept) < 400
    lost = sorted(set(range(400)) - set(kept))
    assert lost == list(range(lost[0], lost[-1] + 1))  # one chunk's run of blocks, nothing else
    assert kept[-1] == 399  # every chunk after the damaged one is there
    # something was lost
    assert cli_main(["recover", str(broken), str(tmp_path / "again.mcap")]) == 1


def test_recover_never_writes_over_a_file_or_its_input(tmp_path) -> None:
    rng = np.random.default_rng(5)
    path = _record(tmp_path, [_block("w:s1", i, rng) for i in range(10)])
    original = path.read_bytes()
    other = tmp_path / "other.mcap"
    other.write_bytes(b"precious")
    linked = tmp_path / "linked.mcap"
    os.link(path, linked)  # the same file under another name
    for target in (other, path, linked):
        with pytest.raises(LogError, match="never writes over"):
            recover(path, target)
    assert other.read_bytes() == b"precious" and path.read_bytes() == original
    assert cli_main(["recover", str(path), str(other)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_no_recorder_flush_thread_outlives_its_recorder() -> None:
    # Guard against leaks from the recorder's flush thread in this module's tests.
    names = [t.name for t in threading.enumerate() if t.name.startswith("mcap-flush")]
    assert names == []


def test_replay_to_a_listening_pipeline_reaches_it(capsys) -> None:
    """``bridgeid replay LOG --to EP`` waits for the subscriber, then every raw block arrives."""
    from pipeline.app.cli import main

    golden = Path(__file__).resolve().parents[1] / "recordings" / "demo-golden.mcap"
    with open_log(golden) as log:
        n_raw = sum(t.count for t in log.metadata.topics.values() if t.kind == "raw")
        site = log.metadata.site
    listen = tr.loopback_settings()
    got: list[int] = []
    with tr.Subscriber(listen, site, kinds={"raw"}, callback=lambda m: got.append(1)):
        assert main(["replay", str(golden), "--to", listen.listen[0], "--max"]) == 0
        done = threading.Event()
        for _ in range(200):  # delivery to the callback, polled with a deadline
            if len(got) >= n_raw:
                break
            done.wait(0.05)
    assert len(got) == n_raw
