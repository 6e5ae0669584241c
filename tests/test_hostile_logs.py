"""Damaged and hostile MCAP logs: a clear error naming the file and the damage,
never a traceback or an allocation of what a damaged length says, and ``recover`` still copies
every intact chunk.

Each damage is made on a real log (the recorder's, zstd chunks of 16 KiB): a chunk's data
length, uncompressed size or record length set to 2^40, its compression name length garbled,
its index pointing past the end of the file, and seeded bursts of bit flips inside it.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from reliability_harness import SHORT_SPAN

from pipeline.app.cli import main as cli_main
from pipeline.core.errors import LogError
from replay.reader import open_log
from replay.recover import recover
from tests.support.logs import recorded_log

RATE, N = 1000.0, 100
BLOCKS = 300


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return recorded_log(tmp_path_factory.mktemp("hostile"), SHORT_SPAN, blocks=BLOCKS,
                        rate_hz=RATE, samples=N)


def _chunks(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _damaged(log: Path, tmp: Path, damage: str) -> Path:
    data = bytearray(log.read_bytes())
    chunks = _chunks(log)
    start, length = chunks[len(chunks) // 2]
    head = start + 9 + 28  # opcode, record length; start, end, uncompressed size and crc
    (name_len,) = struct.unpack_from("<I", data, head)
    if damage == "data length 2^40":
        struct.pack_into("<Q", data, head + 4 + name_len, 2**40)
    elif damage == "uncompressed size 2^40":
        struct.pack_into("<Q", data, start + 9 + 16, 2**40)
    elif damage == "record length 2^40":
        struct.pack_into("<Q", data, start + 1, 2**40)
    elif damage == "compression name length":
        struct.pack_into("<I", data, head, 2**31)
    elif damage == "index past the end":
        data = data[:start + length // 2] + data[start + length:]  # the chunk's second half
    else:  # "bit flips k": 20 flips anywhere in the chunk's compressed records
        rng = np.random.default_rng(int(damage.split()[-1]))
        for i in rng.integers(head + 12 + name_len, start + length, 20):
            data[int(i)] ^= 1 << int(rng.integers(8))
    out = tmp / (damage.replace(" ", "_").replace("^", "") + ".mcap")
    out.write_bytes(bytes(data))
    return out


DAMAGES = ["data length 2^40", "uncompressed size 2^40", "record length 2^40",
           "compression name length", "index past the end"] + [f"bit flips {k}" for k in range(5)]


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_log_is_refused_by_name_and_recover_keeps_the_rest(log, tmp_path, damage,
                                                                     capsys):
    bad = _damaged(log, tmp_path, damage)
    with pytest.raises(LogError) as err, open_log(bad) as f:
        for _ in f.messages():
            pass
    assert str(bad) in str(err.value) and "recover" in str(err.value)
    # the command lines: one line on stderr, exit 2, no traceback
    for argv in (["identify", str(bad)], ["replay", str(bad)]):
        assert cli_main(argv) == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines[-1].startswith("bridgeid: error: ") and str(bad) in lines[-1], lines
        assert not any("Traceback" in ln for ln in lines)
    # recover copies every intact chunk and reports what it skipped (a damaged size field alone
    # loses nothing: recover decompresses the chunk by its own frame)
    report = recover(bad, tmp_path / "fixed.mcap")
    assert 0 < report.messages <= BLOCKS
    assert (report.messages < BLOCKS) == bool(report.damaged), report
    with open_log(tmp_path / "fixed.mcap") as f:
        seqs = [m.decoded.seq for m in f.messages()]
    assert seqs == sorted(seqs) and len(seqs) == report.messages and seqs[-1] >= BLOCKS - 60


def test_the_intact_log_reads_whole(log, capsys):
    with open_log(log) as f:
        assert [m.decoded.seq for m in f.messages()] == list(range(BLOCKS))
    assert cli_main(["identify", str(log)]) == 0
