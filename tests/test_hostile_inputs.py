"""Broken and hostile inputs (issue #11), through the command line in a subprocess under a
memory limit: each case ends in a clear one-line error (exit 2, naming the file and the field)
or a correct result, never a traceback, a hang or an allocation of what a damaged length says.

The limit: ``RLIMIT_AS`` = 2 GiB of virtual memory for every command line run here
(``resource.setrlimit`` in ``preexec_fn``). Measured on this machine: the pipeline process
(zenoh's runtime reserves its thread stacks) hangs at start under 800 MiB and runs under 1 GiB;
``identify`` of the 5-million-row CSV (1.18 GB resident) needs 1.5 GiB; 2 GiB is the issue's
bound with room for both. A hang is caught by the subprocess timeout (30 s a case).

File inputs run in batches (tests/support/cli_batch.py: one interpreter, ``main(argv)`` per
case, stdout/stderr captured per case): the imports are paid once, not thirty times.
"""

from __future__ import annotations

import json
import os
import re
import resource
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import site_text, vehicle
from reliability_harness import SHORT_SPAN

from pipeline.core.block import SampleBlock
from pipeline.service.recorder import LoggingSettings, McapRecorder
from replay.reader import open_log

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo-golden.mcap"
DEMO_SITE = ROOT / "pipeline" / "sites" / "demo.toml"
BATCH = ROOT / "tests" / "support" / "cli_batch.py"
LIMIT_BYTES = 2 * 2**30  # RLIMIT_AS, see the module docstring
CASE_TIMEOUT_S = 30.0


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_BYTES, LIMIT_BYTES))


def run_batch(cases: list[list[str]], cwd: Path) -> list[dict]:
    """Each argv of ``cases`` through ``bridgeid`` in one subprocess under the memory limit."""
    proc = subprocess.run([sys.executable, str(BATCH)], input=json.dumps(cases), text=True, check=False,
                          capture_output=True, preexec_fn=_limited, cwd=cwd,
                          timeout=CASE_TIMEOUT_S * len(cases))
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == len(cases), proc.stderr[-2000:]
    return results


def run_cli(argv: list[str], cwd: Path, timeout: float = CASE_TIMEOUT_S):
    """One ``bridgeid`` command line in its own process under the memory limit."""
    return subprocess.run([sys.executable, "-m", "pipeline.app.cli", *argv], text=True, check=False,
                          capture_output=True, preexec_fn=_limited, cwd=cwd, timeout=timeout)


def assert_clear_error(name: str, r: dict, needle: str, names: str | None) -> None:
    """Exit 2, one line on stderr starting 'bridgeid: error:', naming ``names`` (a file) and
    containing ``needle``; no traceback."""
    err = r["err"]
    assert "Traceback" not in err, (name, err[-1500:])
    assert r["rc"] == 2, (name, r["rc"], err, r["out"][-500:])
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bridgeid: error: "), (name, lines)
    assert needle in lines[0], (name, needle, lines[0])
    if names is not None:
        assert names in lines[0], (name, names, lines[0])


# ---------------------------------------------------------------------------------------------
# CSV records and site files

SENSORS = [{"id": "m1", "x": 5.0}, {"id": "m2", "x": 16.0}]
TRUCK = [vehicle("T", 10.0, 1.0, [(1.0e5, 0.0), (1.5e5, 3.0)])]
GOOD_SITE = site_text([10.0, 12.0], SENSORS, TRUCK, EI=5.0e8, mass=3.0e4, elements_per_span=8,
                      simulation={"rate_hz": 50.0, "pre": 4.0, "noise_std": 1.0e-5, "seed": 3})


def _site_edit(old: str, new: str) -> str:
    assert old in GOOD_SITE, old
    return GOOD_SITE.replace(old, new, 1)


#: name -> (site text, needle of the error); the record is the good one
SITE_CASES = {
    "TOML nested 10^5 deep": (GOOD_SITE + "deep = " + "[" * 10**5 + "]" * 10**5,
                              "nested too deeply"),
    "dotted key of 20 000 parts": (GOOD_SITE + "\n" + ".".join(["a"] * 20_000) + " = 1\n",
                                   "a key of more than 64 dotted parts"),
    "EI_design = 1e-300": (_site_edit("EI_design = 500000000.0", "EI_design = 1e-300"),
                           "structure.EI_design: 1e-300 N m² is outside the physical range"),
    "mass_per_length = 1e300": (_site_edit("mass_per_length = 30000.0",
                                           "mass_per_length = 1e300"),
                                "structure.mass_per_length: 1e+300 kg/m is outside"),
    "spans = [1e-300]": (_site_edit("spans = [10.0, 12.0]", "spans = [1e-300]"),
                         "structure.spans[0]: 1e-300 m is outside the physical range"),
    "10^4 spans": (_site_edit("spans = [10.0, 12.0]", "spans = [" + "10.0, " * 10**4 + "]"),
                   "structure.spans: 10000 spans; at most 200"),
    "10^6 spans": (_site_edit("spans = [10.0, 12.0]", "spans = [" + "10.0, " * 10**6 + "]"),
                   "a site file has at most 4194304"),
    "elements_per_span = 10^7": (_site_edit("elements_per_span = 8",
                                            "elements_per_span = 10000000"),
                                 "structure.elements_per_span: 10000000 per span"),
    "NUL in the site name": (_site_edit('name = "', 'name = "a\\u0000'), "site.name: must be"),
    "entry_time after the record": (_site_edit("entry_time = 1.0", "entry_time = 1000.0"),
                                    "outside the record (-4 … "),
}


def _csv_cell(lines: list[str], row: int, col: int, value: str) -> list[str]:
    cells = lines[row].split(",")
    cells[col] = value
    return lines[:row] + [",".join(cells)] + lines[row + 1:]


def _csv_all(lines: list[str], value: str) -> list[str]:
    return [lines[0]] + [ln.split(",")[0] + f",{value},{value}" for ln in lines[1:]]


#: name -> (edit of the record's lines, encoding, needle of the error); the site is the good one
CSV_CASES = {
    "a Latin-1 byte": (lambda ls: _csv_cell(ls, 5, 1, "1\xb0"), "latin-1",
                       "row 6, column 'w:m1': not a number: '1°'"),
    "a field of 200 000 characters": (lambda ls: _csv_cell(ls, 5, 1, '"' + "1" * 200_000 + '"'),
                                      "utf-8", "row 6: field larger than field limit (131072)"),
    "a cell 1_0": (lambda ls: _csv_cell(ls, 5, 1, "1_0"), "utf-8",
                   "row 6, column 'w:m1': not a number: '1_0'"),
    "all-zero displacement": (lambda ls: _csv_all(ls, "0.0"), "utf-8",
                              "every response channel is zero"),
    "values of 1e300": (lambda ls: _csv_all(ls, "1e300"), "utf-8",
                        "beyond the physical limit ±10 m"),
}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A good site file and its simulated record (exit 0 through the same batch runner)."""
    d = tmp_path_factory.mktemp("hostile-inputs")
    (d / "site.toml").write_text(GOOD_SITE)
    [made] = run_batch([["simulate", "--config", "site.toml", "--csv", "rec.csv"]], d)
    assert made["rc"] == 0, made
    return d


def test_hostile_site_files_and_csv_records_are_clear_errors(work):
    lines = (work / "rec.csv").read_text().splitlines()
    cases, expect = [["identify", "rec.csv", "--config", "site.toml"]], []
    for i, (name, (text, needle)) in enumerate(SITE_CASES.items()):
        (work / f"site{i}.toml").write_text(text)
        cases.append(["identify", "rec.csv", "--config", f"site{i}.toml"])
        # the entry time is the site's, the time range the record's: the record is named
        expect.append((name, needle, "rec.csv" if "entry_time" in name else f"site{i}.toml"))
    for i, (name, (edit, encoding, needle)) in enumerate(CSV_CASES.items()):
        (work / f"rec{i}.csv").write_bytes(("\n".join(edit(lines)) + "\n").encode(encoding))
        cases.append(["identify", f"rec{i}.csv", "--config", "site.toml"])
        expect.append((name, needle, f"rec{i}.csv"))
    with open(work / "huge.csv", "wb") as f:  # sparse: 600 MiB said, nothing written
        f.truncate(600 * 2**20)
    cases.append(["identify", "huge.csv", "--config", "site.toml"])
    expect.append(("a 600 MiB record", "629145600 bytes; a CSV record has at most 536870912",
                   "huge.csv"))
    good, *results = run_batch(cases, work)
    assert good["rc"] == 0 and "EI =" in good["out"], good  # the setup identifies
    for (name, needle, names), r in zip(expect, results):
        assert_clear_error(name, r, needle, names)


# ---------------------------------------------------------------------------------------------
# Logs


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record, walking the data section record by record."""
    out, p = [], 8  # after the magic
    while p + 9 <= len(data):
        op, length = data[p], struct.unpack_from("<Q", data, p + 1)[0]
        if op == 0x06:
            out.append((p, 9 + length))
        if op == 0x0F:  # data end
            break
        p += 9 + length
    return out


def _summary_start(data: bytes) -> int:
    return struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)[0]


def _flip_bits(data: bytes, start: int, length: int, seed: int) -> bytes:
    b = bytearray(data)
    rng = np.random.default_rng(seed)
    for i in rng.integers(start + 60, start + length, 20):
        b[int(i)] ^= 1 << int(rng.integers(8))
    return bytes(b)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """The golden log, damaged in each way of the issue, and a log storing a hostile site."""
    d = tmp_path_factory.mktemp("hostile-logs")
    data = GOLDEN.read_bytes()
    chunks = _chunks(data)
    mid, length = chunks[len(chunks) // 2]
    b = bytearray(data)
    head = mid + 9 + 28
    (name_len,) = struct.unpack_from("<I", b, head)
    struct.pack_into("<Q", b, head + 4 + name_len, 2**40)
    (d / "len40.mcap").write_bytes(bytes(b))
    (d / "flips.mcap").write_bytes(_flip_bits(data, mid, length, 7))
    (d / "flips-first.mcap").write_bytes(_flip_bits(data, *chunks[0], 8))
    ss = _summary_start(data)
    (d / "cut-summary.mcap").write_bytes(data[:ss + (len(data) - ss) // 2])
    (d / "renamed.mcap").write_bytes(data.replace(b"bridgeid.SampleBlock",
                                                  b"bridgeid.SampleBlocX"))
    (d / "existing.mcap").write_bytes(b"keep me")
    os.link(d / "flips.mcap", d / "hardlink.mcap")
    site = SHORT_SPAN.replace("elements_per_span = 12", "elements_per_span = 10000000")
    (d / "stored").mkdir()
    with McapRecorder(d / "stored", "short-span", site, "test", LoggingSettings()) as rec:
        for i in range(20):
            blk = SampleBlock("w:s1", 10**9 + i * 10**8, 1000.0, np.zeros(100), i)
            rec.write_block(blk, log_time_ns=blk.end_ns)
        written = rec.current_path
    os.replace(written, d / "stored-site.mcap")
    return d


def _count(path: Path) -> tuple[int, int]:
    """(messages, last log time) of a readable log."""
    with open_log(path) as log:
        return log.metadata.message_count, log.metadata.end_ns


def test_damaged_logs_are_clear_errors_and_recover_keeps_every_intact_chunk(logs):
    total, end_ns = _count(GOLDEN)
    flips_size = (logs / "flips.mcap").stat().st_size
    cases = {
        "identify len40": (["identify", "len40.mcap"], "damaged lengths (data 1099511627776"),
        "replay len40": (["replay", "len40.mcap"], "damaged lengths (data 1099511627776"),
        "identify flips": (["identify", "flips.mcap", "--no-diagnose"], "bridgeid recover"),
        "replay flips": (["replay", "flips.mcap", "--no-diagnose"], "bridgeid recover"),
        "identify renamed": (["identify", "renamed.mcap"], "has schema 'bridgeid.SampleBlocX'"),
        "replay stored site": (["replay", "stored-site.mcap"],
                               "(stored site configuration): structure.elements_per_span"),
        "recover onto existing": (["recover", "flips.mcap", "existing.mcap"], "exists"),
        "recover onto itself": (["recover", "flips.mcap", "flips.mcap"], "exists"),
        "recover onto a hard link": (["recover", "flips.mcap", "hardlink.mcap"], "exists"),
        "identify LOG --report --window": (["identify", "flips.mcap", "--report", "rep",
                                            "--window", "0", "1"],
                                           "--window, --report apply to a CSV record"),
        "replay in-process --speed --wait": (["replay", "flips.mcap", "--speed", "5", "--wait",
                                              "1"], "--speed, --wait apply to republishing"),
        "replay --to --no-diagnose": (["replay", "flips.mcap", "--to", "tcp/127.0.0.1:7447",
                                       "--no-diagnose"], "--diagnose/--no-diagnose apply"),
    }
    recovers = [["recover", "len40.mcap", "fixed-len40.mcap"],
                ["recover", "flips.mcap", "fixed-flips.mcap"],
                ["recover", "flips-first.mcap", "fixed-first.mcap"],
                ["recover", "cut-summary.mcap", "fixed-cut.mcap"]]
    results = run_batch([argv for argv, _ in cases.values()] + recovers, logs)
    for (name, (argv, needle)), r in zip(cases.items(), results):
        assert_clear_error(name, r, needle, argv[2] if argv[0] == "recover" else argv[1])
    assert (logs / "existing.mcap").read_bytes() == b"keep me"
    assert (logs / "flips.mcap").stat().st_size == flips_size and not (logs / "rep").exists()
    len40, flips, first, cut = results[len(cases):]
    for r in (len40, flips, first, cut):
        assert "Traceback" not in r["err"] and r["err"] == "", r
    # a damaged length alone loses nothing: the chunk's data decompress by their own frame
    assert len40["rc"] == 0 and f"recovered {total} of {total} (0 lost)" in len40["out"]
    assert _count(logs / "fixed-len40.mcap") == (total, end_ns)
    # bit flips in the middle chunk: that chunk lost, every chunk after it kept, exit 1
    m = re.search(rf"recovered (\d+) of {total} \((\d+) lost\)", flips["out"])
    assert flips["rc"] == 1 and m and 0 < int(m[2]) < total // 10, flips
    assert _count(logs / "fixed-flips.mcap") == (int(m[1]), end_ns)
    # flips in the first chunk (the channel records' chunk): the summary declares the channels
    m = re.search(rf"recovered (\d+) of {total} \((\d+) lost\)", first["out"])
    assert first["rc"] == 1 and m and int(m[1]) > 0.9 * total, first
    # cut inside the summary: every message is before the cut
    assert cut["rc"] == 0 and f"recovered {total} messages" in cut["out"], cut
    assert _count(logs / "fixed-cut.mcap") == (total, end_ns)


# ---------------------------------------------------------------------------------------------
# Endpoints, ports and options


def test_endpoints_ports_and_options_from_the_command_line(tmp_path):
    from pipeline.core import transport as tr

    taken = tr.loopback_settings()
    session = tr.open_session(taken)
    try:
        site = str(DEMO_SITE)
        cases = {
            "--listen notanendpoint": (["pipeline", "--config", site, "--listen",
                                        "notanendpoint"], "is not '<proto>/<host>:<port>'"),
            "--listen on every interface": (["pipeline", "--config", site, "--listen",
                                             "tcp/0.0.0.0:7448"], "not a wildcard"),
            "a port in use": (["pipeline", "--config", site, "--listen", taken.listen[0],
                               "--timeout", "1"], f"{taken.listen[0]}: address already in use"),
            "replay --to where nothing listens": (
                ["replay", str(GOLDEN), "--to", f"tcp/127.0.0.1:{tr.free_port()}", "--max",
                 "--wait", "0.5"], "nothing was sent"),
        }
        results = run_batch([argv for argv, _ in cases.values()], tmp_path)
    finally:
        session.close()
    for (name, (_, needle)), r in zip(cases.items(), results):
        assert_clear_error(name, r, needle, None)


# ---------------------------------------------------------------------------------------------
# A 5-million-row record


DIGITS = 9  # of each fixed-width cell


def _fixed_width_csv(path: Path, t0_ticks: int, tick_exp: int, columns: dict[str, np.ndarray],
                     value_exp: int) -> None:
    """A CSV of integer-coded cells, written as bytes by numpy at once (savetxt takes 18 s for
    5 million rows): time ``±DDDDDDDDDe<tick_exp>`` s (ticks t0_ticks, t0_ticks + 1, …), each
    channel ``±DDDDDDDDDe<value_exp>``; ``columns`` are integer arrays of |v| < 10⁹."""
    n = len(next(iter(columns.values())))
    fields = [t0_ticks + np.arange(n, dtype=np.int64)] + [np.asarray(c, np.int64)
                                                           for c in columns.values()]
    parts = []
    for k, v in enumerate(fields):
        exp = f"e{tick_exp if k == 0 else value_exp}".encode()
        a = np.abs(v)
        assert a.max() < 10**DIGITS  # a digit more would be cut silently
        cell = np.empty((n, 1 + DIGITS + len(exp) + 1), np.uint8)
        cell[:, 0] = np.where(v < 0, ord("-"), ord("+"))
        for d in range(DIGITS):
            cell[:, DIGITS - d] = 48 + (a // 10**d) % 10
        cell[:, 1 + DIGITS:1 + DIGITS + len(exp)] = np.frombuffer(exp, np.uint8)
        cell[:, -1] = ord("\n") if k == len(fields) - 1 else ord(",")
        parts.append(cell)
    header = ",".join(["t", *columns]) + "\n"
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(np.hstack(parts).tobytes())


@pytest.fixture(scope="module")
def long_record(tmp_path_factory) -> Path:
    """The good site's passage at 100 kHz: 5 000 000 rows (50 s), 1e-5 m noise, in nm."""
    from pipeline.core.site.config import parse_site
    from pipeline.sim.scenario import SimulationOptions, simulate_site

    d = tmp_path_factory.mktemp("long-record")
    (d / "site.toml").write_text(GOOD_SITE)
    site = parse_site(GOOD_SITE, "<good>")
    rec = simulate_site(site, SimulationOptions(rate_hz=1000.0, pre=4.0, noise_std=0.0, seed=3))
    n = 5_000_000
    ticks0 = -400_000  # t = -4 s, in ticks of 10 µs
    t = (ticks0 + np.arange(n)) * 1e-5
    rng = np.random.default_rng(11)
    nm = {k: np.rint((np.interp(t, rec.t, v) + 1e-5 * rng.standard_normal(n)) * 1e9)
          for k, v in rec.channels.items()}
    _fixed_width_csv(d / "long.csv", ticks0, -5, nm, -9)
    return d


def test_a_five_million_row_record_is_identified_and_the_loop_refused_by_its_budget(
        long_record):
    """Identified from every sample (default options: the loop on), the loop refused with a
    note (it was stuck for over 300 s; tens of seconds even on 20 000 averaged samples)."""
    r = run_cli(["identify", "long.csv", "--config", "site.toml", "--json", "out.json"],
                long_record)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert ("note: diagnosis not run: the record has 5000000 samples, over the loop's budget "
            "of 50000") in r.stdout
    report = json.loads((long_record / "out.json").read_text())
    assert abs(report["EI"] / 5.0e8 - 1) < 3 * report["EI_std"] / 5.0e8 + 1e-3, report["EI"]
    assert report["EI_std"] > 0 and len(report["analysis_notes"]) == 1


# ---------------------------------------------------------------------------------------------
# Hostile events into a running pipeline


def test_a_running_pipeline_rejects_hostile_events_and_identifies_the_next_passage(tmp_path):
    """Events anyone on the bus could publish (time_ns = 10⁴⁰, speed 0 or "fast", no entry
    time, bytes that are not an event) into a live ``bridgeid pipeline`` on loopback, then a
    normal passage: it is identified, each bad event counted in the status and logged; Ctrl-C
    then stops the process with one line, exit 130, its log finished (footer, readable)."""
    import signal
    from dataclasses import replace

    from pipeline.app.supervise import PipelineChild
    from pipeline.core.block import Event
    from pipeline.core.site.config import parse_site
    from pipeline.core.transport import Publisher, ZenohSettings, free_port
    from pipeline.sim.streams import passage_series

    text = SHORT_SPAN.replace("passages = 3", "passages = 1")
    site = parse_site(text, "<short span>")
    (tmp_path / "site.toml").write_text(text)
    series = passage_series(site, replace(site.simulation, passages=1))
    rate, w = series.rate_hz, series.signals["w:s1"]
    t0_ns = 1_700_000_000 * 10**9
    listen = f"tcp/127.0.0.1:{free_port()}"
    child = PipelineChild(str(tmp_path / "site.toml"), listen, log_dir=str(tmp_path / "log"),
                          passages=None, timeout=120.0, diagnose=False)
    hostile = [Event("axle", 10**40, "attacker", data={"detector": 0}),
               Event("vehicle", t0_ns, "attacker", data={"speed": 0, "entry_time_ns": t0_ns}),
               Event("vehicle", t0_ns, "attacker",
                     data={"speed": "fast", "entry_time_ns": t0_ns}),
               Event("vehicle", t0_ns, "attacker", data={"speed": 5.0}),  # no entry time
               Event("vehicle", t0_ns, "attacker",
                     data={"speed": 5.0, "entry_time_ns": 10**40})]
    try:
        assert child.ready.wait(60.0), child.lines[-5:]
        with Publisher(ZenohSettings(mode="peer", connect=(listen,)), site.name) as pub:
            assert pub.wait_for_subscribers("raw", "w:s1", timeout=20.0)
            block = 25
            blocks = [SampleBlock("w:s1", t0_ns + round(i * 1e9 / rate), rate, w[i:i + block],
                                  i // block) for i in range(0, len(w), block)]
            pub.publish_block(blocks[0])  # the data clock starts
            for e in hostile:
                pub.publish_event(e)
            pub.publish_bytes("event", b"{not an event")
            for b in blocks[1:]:
                pub.publish_block(b)
            deadline_ok = _wait(lambda: any(r.get("status") == "ok" for r in child.results)
                                and _status(tmp_path / "log") is not None, child, 60.0)
        assert deadline_ok, child.lines[-5:]
        child.proc.send_signal(signal.SIGINT)
        rc = child.proc.wait(30.0)
    finally:
        child.stop()
        if child.proc.stdout is not None:
            child.proc.stdout.close()
    ok = [r for r in child.results if r.get("status") == "ok"]
    assert len(ok) == 1 and abs(ok[0]["EI"] / series.recording.EI - 1) < 0.02, child.results
    assert rc == 130, (rc, child.lines[-3:])
    [path] = (tmp_path / "log").glob("*.mcap")
    with open_log(path) as log:  # the footer is there: it opens without recover
        events = [m for m in log.messages(kinds=("event",), decode=False)]
        statuses = [json.loads(m.data) for m in log.messages(kinds=("status",), decode=False)]
    # every event is logged as it came; the bytes that are not an event as a rejected event
    # with those bytes and the reason
    # (once more if a history query brought it again: it is rejected each time it comes)
    rejected = [json.loads(m.data) for m in events if b'"kind":"rejected"' in m.data]
    assert len(events) - len(rejected) == len(hostile), [m.data[:80] for m in events]
    assert rejected and all("cannot decode JSON" in r["data"]["reason"]
                            and r["raw_b64"] == "e25vdCBhbiBldmVudA==" for r in rejected), rejected
    last = statuses[-1]
    assert last["rejected_events"] == len(hostile), last
    assert last["rejected_messages"] >= 1, last


def _status(log_dir: Path) -> dict | None:
    """The last status line of the log being written, or None (read from its complete part)."""
    from reliability_harness import read_messages

    files = sorted(log_dir.glob("*.mcap"))
    msgs = [d for p in files for topic, _, d in read_messages(p) if topic == "/status"]
    return json.loads(msgs[-1]) if msgs else None


def _wait(pred, child, timeout: float) -> bool:
    """Wait (on the child's result notifications, with a deadline) until ``pred()``."""
    import time

    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline or child.done.is_set():
            return pred()
        child.changed.wait(0.5)
        child.changed.clear()
    return True


def test_a_block_time_far_outside_the_log_is_refused_not_allocated(tmp_path):
    """A raw block 10⁸ s after the previous one, on its grid: reassembling the channel would
    fill the gap with 10¹¹ NaN (745 GiB; a MemoryError before). It is refused by name."""
    from pipeline.core.errors import DataError
    from replay.reader import load_passage_arrays

    with McapRecorder(tmp_path, "short-span", SHORT_SPAN, "test", LoggingSettings()) as rec:
        for i in range(20):
            blk = SampleBlock("w:s1", 10**18 + i * 10**8, 1000.0, np.zeros(100), i)
            rec.write_block(blk, log_time_ns=blk.end_ns)
        far = SampleBlock("w:s1", 10**18 + 10**17, 1000.0, np.zeros(100), 20)
        rec.write_block(far, log_time_ns=10**18 + 21 * 10**8)
        path = rec.current_path
    with pytest.raises(DataError, match=r"block seq 20 starts at 1100000000000000000 ns, 1e\+08 s "
                                        r"after the previous block \(seq 19\)"):
        load_passage_arrays(path, on_gap="mark")
