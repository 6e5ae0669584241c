"""Fail safe on logs and recover (issue #28): a log is bridgeid's or it is refused, a result
not reproduced says which and why, times that run backwards are named, and ``recover`` keeps
every intact record after a damaged one.

Every probe is made on a real file: the recorder's log (zstd chunks of 16 KiB), the golden log
rewritten record by record with one change, an MCAP written by mcap's own Writer as another
program would, sparse files for the sizes.
"""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.writer import Writer
from reliability_harness import SHORT_SPAN

from pipeline.app.cli import main as cli_main
from pipeline.service.recorder import (
    CONFIG_ATTACHMENT,
    METADATA_NAME,
)
from replay.recover import exit_status, recover
from tests.support.logs import message_time_span, recorded_log, rewrite_log

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo-golden.mcap"
DEMO_SITE = ROOT / "pipeline" / "sites" / "demo.toml"
RATE, N, BLOCKS = 1000.0, 100, 300


def _err_line(capsys) -> str:
    """The one stderr line of a refused command (no traceback)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bridgeid: error: "), lines
    return lines[0]


# ---------------------------------------------------------------------------------------------
# A log is bridgeid's or it is refused


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    """A valid MCAP another program wrote: JSON topics, one of them named with U+202E."""
    path = tmp_path_factory.mktemp("foreign") / "imu.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="another-program")
        sid = w.register_schema("imu.Reading", "jsonschema", b"{}")
        imu = w.register_channel("/imu", "json", sid)
        odd = w.register_channel("/gps\u202e", "json", sid)
        for i in range(10):
            w.add_message(imu, i * 10**6, b'{"a": 1}', i * 10**6)
        w.add_message(odd, 5, b"{}", 5)
        w.finish()
    return path


@pytest.mark.parametrize("command", [["identify"], ["replay"], ["replay", "--to",
                                                                "tcp/127.0.0.1:9"]])
def test_a_log_of_another_program_is_refused_naming_what_it_holds(foreign, command, capsys):
    # (--to: refused before any session is opened, so the port is never tried)
    assert cli_main([command[0], str(foreign), *command[1:], "--config", str(DEMO_SITE)]) == 2
    line = _err_line(capsys)
    assert str(foreign) in line and "not a bridgeid log" in line
    assert "11 messages on 2 topic(s)" in line and "'/imu' (schema 'imu.Reading'" in line
    # the name from the log is escaped, never printed raw
    assert "\u202e" not in line and "\\u202e" in line


def test_a_series_of_foreign_logs_fails_and_says_why(foreign, tmp_path, capsys):
    (tmp_path / "a.mcap").write_bytes(foreign.read_bytes())
    (tmp_path / "b.mcap").write_bytes(foreign.read_bytes())
    manifest = tmp_path / "campaign.csv"
    manifest.write_text("file,start,vehicle\na.mcap,,\nb.mcap,,\n")
    assert cli_main(["series", str(manifest), "--config", str(DEMO_SITE), "--workers", "1"]) == 1
    cap = capsys.readouterr()
    assert cap.out.count("FAILED:") == 2 and "not a bridgeid log" in cap.out
    assert "none of the 2 passage(s)" in cap.err


def test_a_result_not_reproduced_names_the_passage_stage_key_and_both_values(tmp_path, capsys):
    def nudge(topic, t, pt, data):
        if topic == "/result":
            r = json.loads(data)
            if r.get("passage") == 2 and r.get("stage") == "identify":
                r["EI"] *= 1 + 1e-6
                return t, t, json.dumps(r).encode()
        return t, t, data

    log = rewrite_log(GOLDEN, tmp_path / "nudged.mcap", message=nudge)
    assert cli_main(["identify", str(log), "--no-diagnose"]) == 1
    err = capsys.readouterr().err
    assert "the logged results were not reproduced" in err
    [why] = [ln for ln in err.splitlines() if "passage 2 identify: EI = " in ln]
    assert "N m² logged" in why and "N m² recomputed" in why and "rel. diff 1e-06 > 1e-12" in why
    assert "passage 1" not in err and "passage 3" not in err  # only the one that differs


def test_a_log_whose_times_run_backwards_says_where_and_by_how_much(tmp_path, capsys):
    lo, hi = message_time_span(GOLDEN)
    log = rewrite_log(GOLDEN, tmp_path / "backwards.mcap",
                      message=lambda topic, t, pt, data: (hi + lo - t, hi + lo - t, data))
    assert cli_main(["identify", str(log), "--no-diagnose"]) == 1
    err = capsys.readouterr().err
    [warning] = [ln for ln in err.splitlines() if "WARNING: sample times run backwards" in ln]
    assert "first on topic '/raw/" in warning and "at message " in warning
    assert "a block starting 0.25 s before the one fed before it" in warning
    assert "(the sample times run backwards, see above)" in err
    assert "passage 1 identify: logged ('ok'), not found again" in err


# ---------------------------------------------------------------------------------------------
# recover keeps every intact record after a damaged one


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    return recorded_log(tmp_path_factory.mktemp("recorded"), SHORT_SPAN, blocks=BLOCKS,
                        rate_hz=RATE, samples=N)


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record of an MCAP file."""
    out, pos = [], 8
    while pos < len(data) - 8:
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        out.append((pos, data[pos], length))
        pos += 9 + length
    return out


def _contents(path: Path) -> tuple[int, list[str], list[str]]:
    with open(path, "rb") as f:
        r = make_reader(f)
        return (sum(1 for _ in r.iter_messages()), [a.name for a in r.iter_attachments()],
                [m.name for m in r.iter_metadata()])


def test_recover_skips_a_chunk_whose_compression_is_mislabelled(recorded, tmp_path):
    data = recorded.read_bytes()
    chunks = [r for r in _records(data) if r[1] == 0x06]
    at, _, length = chunks[len(chunks) // 2]
    chunk = Chunk.read(ReadDataStream(io.BytesIO(data[at + 9:at + 9 + length])))
    assert chunk.compression == "zstd"
    chunk.compression = "lz4"  # the zstd data stay: lz4 raises a bare RuntimeError on them
    b = RecordBuilder()
    chunk.write(b)
    bad = tmp_path / "lz4.mcap"
    bad.write_bytes(data[:at] + b.end() + data[at + 9 + length:])
    rep = recover(bad, tmp_path / "fixed.mcap")
    assert len(rep.damaged) == 1 and rep.damaged[0][0] == at
    assert f"chunk at byte offset {at} (compression 'lz4') does not decompress" in rep.damaged[0][2]
    assert exit_status(rep) == 1
    messages, attachments, metadata = _contents(tmp_path / "fixed.mcap")
    assert 0 < messages == rep.messages < BLOCKS  # only that chunk's are lost
    assert attachments == [CONFIG_ATTACHMENT] and metadata == [METADATA_NAME]


def test_recover_resynchronises_after_a_length_that_claims_more_than_the_file(recorded, tmp_path,
                                                                             capsys):
    data = bytearray(recorded.read_bytes())
    [(meta, _, _)] = [r for r in _records(bytes(data)) if r[1] == 0x0C]
    struct.pack_into("<Q", data, meta + 1, 2**30)  # the metadata record claims 1 GiB
    bad = tmp_path / "meta.mcap"
    bad.write_bytes(bytes(data))
    fixed = tmp_path / "fixed.mcap"
    assert cli_main(["recover", str(bad), str(fixed)]) == 1
    out = capsys.readouterr().out
    assert f"first at offset {meta}: RecordLengthLimitExceeded" in out
    messages, attachments, metadata = _contents(fixed)
    # every message and the site file attached after the damaged record are kept
    assert messages == BLOCKS and attachments == [CONFIG_ATTACHMENT] and metadata == []


def test_recover_skips_an_attachment_whose_crc_fails(recorded, tmp_path):
    data = bytearray(recorded.read_bytes())
    [(att, _, length)] = [r for r in _records(bytes(data)) if r[1] == 0x09]
    data[att + 9 + length // 2] ^= 0x20  # one bit of the site file's text
    bad = tmp_path / "att.mcap"
    bad.write_bytes(bytes(data))
    rep = recover(bad, tmp_path / "fixed.mcap")
    assert [d[0] for d in rep.damaged] == [att] and "its CRC does not check" in rep.damaged[0][2]
    assert _contents(tmp_path / "fixed.mcap") == (BLOCKS, [], [METADATA_NAME])


def test_a_log_of_no_passage_says_so(recorded, capsys):
    # bridgeid's own log of noise: nothing to identify, and the command says it found nothing
    assert cli_main(["identify", str(recorded)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == (
        f"0 passage(s) re-identified from {BLOCKS} messages; the log holds no results to compare")
