"""MCAP recorder: standard readers decode it, metadata stored, rotation, flushing, disk full."""

from __future__ import annotations

import io
import os
import subprocess
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.core import wire
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import ConfigError, LogError, LogSpaceError
from pipeline.service.recorder import LoggingSettings, McapRecorder, parse_logging
from replay.recover import recover
from tests.support.full_disk import FullAfter

CONFIG = '[site]\nname = "a9"\nspan_m = 24.0\n'
WHERE = "sites/a9.toml"


def _blocks(n: int, channel: str = "w:s4", size: int = 100, seed: int = 0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        yield SampleBlock(channel, 1_000_000_000 + i * size * 1_000_000, 1000.0,
                          rng.standard_normal(size), i, "m", "sim")


def _read_all(path: Path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in r.iter_messages(log_time_order=False)]


# ------------------------------------------------------------------ settings


def test_parse_logging_defaults_and_values() -> None:
    assert parse_logging({}, WHERE) == LoggingSettings()
    s = parse_logging({"directory": "/data/logs", "rotate_bytes": 1000000, "rotate_seconds": 60,
                       "flush_interval_s": 0.5, "compression": "lz4", "chunk_size": 65536,
                       "fsync": False}, WHERE)
    assert (s.rotate_bytes, s.rotate_seconds, s.flush_interval_s, s.compression, s.fsync) == (
        1000000, 60.0, 0.5, "lz4", False)
    assert LoggingSettings().min_free_bytes == 200 << 20  # the default floor, 200 MiB
    assert parse_logging({"min_free_bytes": 0}, WHERE).min_free_bytes == 0  # no floor


@pytest.mark.parametrize("table,needle", [
    ({"dir": "x"}, "logging.dir: unknown key"),
    ({"compression": "gzip"}, "compression"),
    ({"rotate_bytes": -1}, "rotate_bytes"),
    ({"rotate_bytes": 1.5}, "rotate_bytes"),
    ({"flush_interval_s": "1"}, "flush_interval_s"),
    ({"chunk_size": 10}, "chunk_size"),
    ({"directory": ""}, "directory"),
    ({"fsync": 1}, "fsync"),
    ({"min_free_bytes": -1}, "logging.min_free_bytes"),
    ({"min_free_bytes": 1.5}, "logging.min_free_bytes"),
])
def test_parse_logging_errors(table: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_logging(table, WHERE)
    assert WHERE in str(info.value) and needle in str(info.value)


# ------------------------------------------------------------------ writing and reading


def test_recorded_file_is_standard_mcap_with_schema_metadata_and_attachment(tmp_path) -> None:
    new_files: list[Path] = []
    blocks = list(_blocks(50))
    with McapRecorder(tmp_path, "a9", CONFIG, "0.1.0", LoggingSettings(flush_interval_s=0.05),
                      on_new_file=new_files.append) as rec:
        sent = [rec.write_block(b, log_time_ns=5_000_000_000 + b.seq) for b in blocks]
        rec.write_event(Event("axle", 1_000_000_123, "det0", "x:T1", {"axle": 2}, b"\x01"),
                        log_time_ns=5_000_000_100)
        rec.write_result({"EI": 2.1e10, "u_EI": 1e8}, log_time_ns=5_000_000_200)
        rec.write_status({"state": "running"}, log_time_ns=5_000_000_300)
        rec.write_preview(blocks[0], 10, log_time_ns=5_000_000_400)
        path = rec.current_path
    assert new_files == [path] and rec.current_path is None
    assert path.name.startswith("a9_") and path.name.endswith("_0000.mcap")
    assert rec.counts == {"/raw/w:s4": 50, "/event": 1, "/result": 1, "/status": 1,
                          "/preview/w:s4": 1}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        assert summary.statistics.message_count == 54
        schemas = {s.name: s for s in summary.schemas.values()}
        assert schemas["bridgeid.SampleBlock"].encoding == "protobuf"
        assert schemas["bridgeid.Event"].encoding == "jsonschema"
        assert {c.topic: c.message_encoding for c in summary.channels.values()}["/raw/w:s4"] == \
            "protobuf"
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta["bridgeid"]["software_version"] == "0.1.0"
        assert meta["bridgeid"]["site"] == "a9"
        att = list(r.iter_attachments())
        assert [(a.name, a.media_type, a.data.decode()) for a in att] == [
            ("site.toml", "application/toml", CONFIG)]
        # The standard protobuf decoder (no bridgeid code) reads the blocks.
        decoded = [(m, d) for _, _, m, d in r.iter_decoded_messages(topics=["/raw/w:s4"])]
    assert [m.data for m, _ in decoded] == sent
    for (m, d), b in zip(decoded, blocks, strict=True):
        assert d.seq == b.seq and m.sequence == b.seq
        assert m.publish_time == b.start_ns and m.log_time == 5_000_000_000 + b.seq
        np.testing.assert_array_equal(np.array(d.values), b.values)


def test_write_bytes_records_exactly_the_bytes_given(tmp_path) -> None:
    b = next(_blocks(1))
    data = wire.encode_block(b)
    with McapRecorder(tmp_path, "a9", CONFIG, "0.1.0") as rec:
        rec.write_bytes("raw", data, log_time_ns=42)  # channel and publish time from the block
        rec.write_bytes("event", wire.encode_event(Event("fault", 7)), log_time_ns=43)
        path = rec.current_path
    got = _read_all(path)
    assert got[0] == ("/raw/w:s4", 42, b.start_ns, 0, data)
    assert got[1][0] == "/event" and got[1][2] == 43


def test_rotation_by_size_keeps_every_message_in_complete_files(tmp_path) -> None:
    paths: list[Path] = []
    settings = LoggingSettings(rotate_bytes=20_000, chunk_size=4096, compression="none",
                               fsync=False)
    with McapRecorder(tmp_path, "a9", CONFIG, "0.1.0", settings, on_new_file=paths.append) as rec:
        blocks = list(_blocks(200))
        for b in blocks:
            rec.write_block(b)
    assert len(paths) >= 5 and paths == rec.files
    assert [p.name[-10:] for p in paths[:3]] == ["_0000.mcap", "_0001.mcap", "_0002.mcap"]
    seqs = []
    for p in paths:
        # each file complete (footer, summary), below rotate_bytes + one chunk + summary
        assert p.stat().st_size < 20_000 + 4096 + 8192
        with open(p, "rb") as f:
            r = make_reader(f)
            assert [a.name for a in r.iter_attachments()] == ["site.toml"]
        seqs += [wire.decode_block(d).seq for *_, d in _read_all(p)]
    assert seqs == list(range(200))


def test_rotation_by_time(tmp_path) -> None:
    # rotate_seconds smaller than any write interval: every write after the first rotates.
    settings = LoggingSettings(rotate_seconds=1e-9, fsync=False)
    with McapRecorder(tmp_path, "a9", CONFIG, "0.1.0", settings) as rec:
        for b in _blocks(4):
            rec.write_block(b)
    assert len(rec.files) == 5  # the first file is left empty by the first write's rotation
    assert sum(len(_read_all(p)) for p in rec.files) == 4


def test_timer_flush_makes_data_readable_without_further_writes(tmp_path) -> None:
    flushed = threading.Event()
    rec = McapRecorder(tmp_path, "a9", CONFIG, "0.1.0",
                       LoggingSettings(flush_interval_s=0.05, compression="zstd"),
                       on_flush=lambda n: flushed.set() if n == 3 else None)
    try:
        for b in _blocks(3):
            rec.write_block(b)
        assert flushed.wait(10)
        # Without a footer, a copy of the file as it is now must give back the three blocks.
        report = recover(rec.current_path, tmp_path / "copy.mcap")
        assert report.messages == 3 and not report.complete
    finally:
        rec.close()


def test_closed_recorder_refuses(tmp_path) -> None:
    rec = McapRecorder(tmp_path, "a9", CONFIG, "0.1.0")
    rec.close()
    rec.close()
    with pytest.raises(LogError, match="closed"):
        rec.write_event(Event("axle", 1))


# ------------------------------------------------------------------ disk full


def _fill_until_full(rec: McapRecorder, nmax: int) -> LogError:
    for b in _blocks(nmax):
        try:
            rec.write_block(b)
        except LogError as exc:
            return exc
    raise AssertionError("the disk never filled")


def test_disk_full_simulated_stops_cleanly_and_keeps_flushed_data(tmp_path) -> None:
    settings = LoggingSettings(flush_interval_s=0.0, chunk_size=4096, fsync=False)
    rec = McapRecorder(tmp_path, "a9", CONFIG, "0.1.0", settings,
                       opener=lambda p: io.BufferedWriter(FullAfter(p, 60_000)))
    exc = _fill_until_full(rec, 10_000)
    assert "disk full" in str(exc) and rec.files[0].name in str(exc)
    flushed = rec.messages_flushed
    assert flushed > 10 and rec.failed
    with pytest.raises(LogError, match="disk full"):
        rec.write_event(Event("axle", 1))
    rec.close()  # harmless after the failure
    report = recover(rec.files[0], tmp_path / "fixed.mcap")
    assert report.messages == flushed  # flush_interval 0: every message before the failure
    seqs = [wire.decode_block(d).seq for *_, d in _read_all(tmp_path / "fixed.mcap")]
    assert seqs == list(range(flushed))


def _try_mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                       check=False, capture_output=True)
    return r.returncode == 0


def test_disk_full_on_a_real_tiny_tmpfs(tmp_path) -> None:
    mnt = tmp_path / f"tiny-{uuid.uuid4().hex[:8]}"
    mnt.mkdir()
    if not _try_mount_tmpfs(mnt, "128k"):
        pytest.skip("cannot mount a tmpfs here (needs root); the simulated test covers ENOSPC")
    try:
        # no floor, and no room for the reserve: ENOSPC leaves a file without its footer
        settings = LoggingSettings(flush_interval_s=0.0, chunk_size=8192, fsync=True,
                                   min_free_bytes=0)
        rec = McapRecorder(mnt, "a9", CONFIG, "0.1.0", settings)
        exc = _fill_until_full(rec, 100_000)
        assert "disk full" in str(exc)
        flushed = rec.messages_flushed
        rec.close()
        report = recover(rec.files[0], tmp_path / "fixed.mcap")
        assert flushed > 10 and report.messages >= flushed
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


@pytest.fixture
def tmpfs_4m(tmp_path):
    """A 4 MiB tmpfs of its own (root only: skipped, saying why, where it cannot be mounted)."""
    mnt = tmp_path / f"fs-{uuid.uuid4().hex[:8]}"
    mnt.mkdir()
    if not _try_mount_tmpfs(mnt, "4m"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=True)


def _closed_messages(path: Path) -> int:
    with open(path, "rb") as f:  # the seeking reader: needs the footer and summary
        return sum(1 for _ in make_reader(f).iter_messages())


def test_enospc_uses_the_reserve_and_closes_a_valid_file(tmpfs_4m) -> None:
    # no floor: the disk really fills; the reserve takes the last write and the footer
    settings = LoggingSettings(flush_interval_s=0.0, chunk_size=8192, fsync=False,
                               min_free_bytes=0, rotate_bytes=1 << 20)
    rec = McapRecorder(tmpfs_4m, "a9", CONFIG, "0.1.0", settings)
    exc = _fill_until_full(rec, 100_000)
    assert isinstance(exc, LogSpaceError) and "disk full" in str(exc)
    assert f"{rec.messages_written} messages" in str(exc) and "closed and readable" in str(exc)
    rec.close()
    assert rec.messages_written > 1000
    assert len(rec.files) > 1  # rotated at 1 MiB, each file closed, the last one too
    assert sum(_closed_messages(f) for f in rec.files) == rec.messages_written
    assert not list(tmpfs_4m.glob(".bridgeid-space-reserve*"))  # given back


def test_free_space_floor_stops_the_log_closed_before_the_disk_fills(tmpfs_4m) -> None:
    settings = LoggingSettings(flush_interval_s=0.0, chunk_size=8192, fsync=False,
                               min_free_bytes=2 << 20)
    rec = McapRecorder(tmpfs_4m, "a9", CONFIG, "0.1.0", settings)
    import pipeline.service.recorder as recorder_mod

    # the floor is looked at once per SPACE_CHECK_S of the monotonic clock: check every write
    old, recorder_mod.SPACE_CHECK_S = recorder_mod.SPACE_CHECK_S, 0.0
    try:
        exc = _fill_until_full(rec, 100_000)
    finally:
        recorder_mod.SPACE_CHECK_S = old
    assert isinstance(exc, LogSpaceError) and "below the floor of 2.0 MiB" in str(exc)
    free = os.statvfs(tmpfs_4m).f_bavail * os.statvfs(tmpfs_4m).f_frsize
    assert free > 1 << 20  # stopped near the floor, far from ENOSPC
    with pytest.raises(LogSpaceError, match="below the floor"):
        rec.write_event(Event("axle", 1))
    rec.close()
    assert _closed_messages(rec.files[0]) == rec.messages_written > 100


def test_check_log_directory_names_the_folder_and_the_cause(tmp_path) -> None:
    from pipeline.service.recorder import check_log_directory

    assert check_log_directory(tmp_path / "a" / "b", 0).is_dir()
    with pytest.raises(LogSpaceError, match=r"/proc/bridgeid-x cannot be created"):
        check_log_directory("/proc/bridgeid-x", 0)
    (tmp_path / "file").write_text("x")
    with pytest.raises(LogSpaceError, match="is not a directory"):
        check_log_directory(tmp_path / "file", 0)
    with pytest.raises(LogSpaceError, match=r"free, below the floor of .* min_free_bytes"):
        check_log_directory(tmp_path, 1 << 62)
