"""The second round of hostile inputs (issue #28): files that are not files (FIFOs, symlinks to
/dev/zero, directories, symlink loops), odd encodings, empty and channel-less logs, logged
results of NaN and inf, terminal escapes in a log, a stored site file with a bidirectional
control, recover from a FIFO and into a missing folder, 100 000 sensors in a site file within
its size limit, a manifest row whose file name holds U+202E, simulated records and device
blocks of absurd size (a rate of 10^7 Hz, 10^12 s before the passage, blocks of 10^12 samples).

Each probe is a command line, all run in one subprocess under ``RLIMIT_AS`` = 2 GiB
(tests/support/cli_batch.py, as tests/test_hostile_inputs.py): a clear error (exit 2, one line
naming the file and what it is) or the right verdict, never a traceback, a hang (the batch's
timeout) or an allocation of what the file pretends to hold. Before this round, the FIFOs hung
every command, /dev/zero as a site file ended in MemoryError, a Latin-1 site file in a
UnicodeDecodeError traceback, and a logged EI of NaN or inf came back "reproduced: yes".
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.writer import Writer

from tests.support.logs import rewrite_log

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo-golden.mcap"
DEMO_SITE = ROOT / "pipeline" / "sites" / "demo.toml"
BATCH = ROOT / "tests" / "support" / "cli_batch.py"
LIMIT_BYTES = 2 * 2**30
BATCH_TIMEOUT_S = 600.0  # the golden log is re-identified five times; a hang ends here


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_BYTES, LIMIT_BYTES))


def _result_edit(passage: int, key: str, value):
    def edit(topic: str, t: int, pt: int, data: bytes) -> tuple[int, int, bytes]:
        if topic == "/result":
            r = json.loads(data)
            if r.get("passage") == passage and r.get("stage") == "identify":
                r[key] = value
                return t, pt, json.dumps(r).encode()
        return t, pt, data
    return edit


def _probes(d: Path) -> list[tuple[str, list[str], int, str]]:
    """(name, argv, exit status, text the last stderr line holds), files made in ``d``."""
    demo = DEMO_SITE.read_text()
    g, site = str(GOLDEN), str(DEMO_SITE)
    out = []

    def probe(name, argv, rc, needle):
        out.append((name, argv, rc, needle))

    os.mkfifo(d / "site_fifo.toml")
    probe("site file is a FIFO", ["identify", g, "--config", "site_fifo.toml"], 2,
          "site_fifo.toml: a FIFO (named pipe), expected a site file")
    os.symlink("/dev/zero", d / "site_zero.toml")
    probe("site file -> /dev/zero", ["identify", g, "--config", "site_zero.toml"], 2,
          "site_zero.toml: a character device, expected a site file")
    (d / "site_dir.toml").mkdir()
    probe("site file is a directory", ["identify", g, "--config", "site_dir.toml"], 2,
          "site_dir.toml: a directory, expected a site file")
    os.symlink("loop_b.toml", d / "loop_a.toml")
    os.symlink("loop_a.toml", d / "loop_b.toml")
    probe("site file is a symlink loop", ["identify", g, "--config", "loop_a.toml"], 2,
          "loop_a.toml: cannot read a site file: Too many levels of symbolic links")
    (d / "site_latin1.toml").write_bytes(demo.encode() + "# 20 \xb0C\n".encode("latin-1"))
    probe("site file in Latin-1", ["identify", g, "--config", "site_latin1.toml"], 2,
          f"site_latin1.toml: line {demo.count(chr(10)) + 1}: byte 0xb0 at offset "
          f"{len(demo.encode()) + 5} is not UTF-8 text")
    (d / "site_bom.toml").write_text("\ufeff" + demo, encoding="utf-8")
    probe("site file with a UTF-8 BOM", ["identify", g, "--config", "site_bom.toml"], 2,
          "site_bom.toml: starts with a byte-order mark (U+FEFF)")
    os.symlink("/dev/zero", d / "zero.dbc")
    (d / "site_dbc.toml").write_text(demo.replace('interface = "virtual"',
                                                  'interface = "virtual"\ndbc = "zero.dbc"'))
    probe("DBC -> /dev/zero", ["identify", g, "--config", "site_dbc.toml"], 2,
          "zero.dbc': /dev/zero: a character device, expected a DBC file")
    (d / "site_pw.toml").write_text(demo + '\n[zenoh]\nmode = "peer"\n[zenoh.auth]\n'
                                    'user = "u"\npassword_file = "/dev/zero"\n')
    probe("password_file = /dev/zero", ["identify", g, "--config", "site_pw.toml"], 2,
          "zenoh.auth.password_file: /dev/zero: a character device")
    at = demo.index("[[vehicles]]")
    (d / "site_many.toml").write_text(demo[:at] + "".join(
        f'[[sensors]]\nid = "z{i}"\nx = 10.0\n' for i in range(100_000)) + demo[at:])
    probe("100 000 sensors in 3.4 MB", ["simulate", "--config", "site_many.toml", "--csv",
                                        "many.csv"], 2,
          "site_many.toml: sensors: 100002 tables; at most 1000")
    for name, old, new, needle in [
            ("simulation rate_hz = 1e7", "[simulation]\nrate_hz = 200.0",
             "[simulation]\nrate_hz = 1.0e7", "simulation: a record of 9.75e+08 samples"),
            ("simulation pre = 1e12 s", "pre = 14.0", "pre = 1.0e12",
             "simulation: a record of 2e+14 samples"),
            ("device block_size = 1e12", "block_size = 50", "block_size = 1000000000000",
             "devices[0].block_size: 1000000000000 samples = 5e+09 s at 200 Hz"),
            ("device rate_hz = 1e300", "rate_hz = 200.0\nblock_size = 50",
             "rate_hz = 1e300\nblock_size = 50", "devices[0].rate_hz: 1e+300 Hz; at most")]:
        assert old in demo, old
        file = name.replace(" ", "_").replace("=", "") + ".toml"
        (d / file).write_text(demo.replace(old, new, 1))
        probe(name, ["simulate", "--config", file, "--csv", "x.csv"], 2, f"{file}: {needle}")
    (d / "rec\u202e.mcap").write_bytes(b"")
    (d / "m_rtl.csv").write_text("file,start,vehicle\nrec\u202e.mcap,,\n")
    probe("manifest row named with U+202E", ["series", "m_rtl.csv", "--config", site], 1,
          "none of the 1 passage(s) of m_rtl.csv was identified")
    os.mkfifo(d / "log_fifo.mcap")
    probe("log is a FIFO", ["identify", "log_fifo.mcap"], 2,
          "log_fifo.mcap: a FIFO (named pipe), expected an MCAP log")
    os.symlink("/dev/zero", d / "log_zero.mcap")
    probe("log -> /dev/zero", ["replay", "log_zero.mcap"], 2,
          "log_zero.mcap: a character device, expected an MCAP log")
    (d / "empty.mcap").write_bytes(b"")
    probe("empty log", ["identify", "empty.mcap"], 2, "empty.mcap: empty file (0 bytes)")
    with open(d / "bare.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    probe("valid MCAP without channels", ["replay", "bare.mcap", "--config", site], 2,
          "bare.mcap: not a bridgeid log: no topic /raw/<channel>")
    os.symlink("/dev/zero", d / "manifest_zero.csv")
    probe("manifest -> /dev/zero", ["series", "manifest_zero.csv", "--config", site], 2,
          "manifest_zero.csv: a character device, expected a campaign manifest")
    (d / "m16.csv").write_text("file,start,vehicle\nrec.csv,2026-06-01T08:00:00Z,T1\n",
                               encoding="utf-16")
    probe("manifest in UTF-16", ["series", "m16.csv", "--config", site], 2,
          "m16.csv: UTF-16 text (it starts with a UTF-16 byte-order mark)")
    os.mkfifo(d / "rec_fifo.csv")
    probe("CSV record is a FIFO", ["identify", "rec_fifo.csv", "--config", site], 2,
          "rec_fifo.csv: a FIFO (named pipe), expected a record")
    os.mkfifo(d / "broken_fifo.mcap")
    probe("recover from a FIFO", ["recover", "broken_fifo.mcap", "fixed.mcap"], 2,
          "broken_fifo.mcap: a FIFO (named pipe), expected an MCAP log to recover")
    probe("recover into a missing folder", ["recover", g, "no/such/dir/fixed.mcap"], 2,
          "recover: cannot write no/such/dir/fixed.mcap: No such file or directory")
    rewrite_log(GOLDEN, d / "nan_ei.mcap", message=_result_edit(2, "EI", float("nan")))
    probe("logged EI = NaN", ["identify", "nan_ei.mcap", "--no-diagnose"], 1,
          "passage 2 identify: EI = nan N m² logged")
    rewrite_log(GOLDEN, d / "inf_ei.mcap", message=_result_edit(1, "EI", float("inf")))
    probe("logged EI = inf", ["identify", "inf_ei.mcap", "--no-diagnose"], 1,
          "passage 1 identify: EI = inf N m² logged")
    rewrite_log(GOLDEN, d / "esc.mcap", message=_result_edit(3, "stage", "identify\x1b]0;owned\x07\u202e"))
    probe("terminal escapes in a logged result", ["identify", "esc.mcap", "--no-diagnose"], 1,
          "passage 3 identify: found by the re-identification ('ok'), not in the log")

    def rtl(name: str, data: bytes) -> bytes:
        return data.replace(b'id = "s4"', 'id = "s\u202e4"'.encode()) if name == "site.toml" \
            else data
    rewrite_log(GOLDEN, d / "rtl.mcap", attachment=rtl)
    probe("stored site file with U+202E", ["identify", "rtl.mcap"], 2,
          "rtl.mcap (stored site configuration): sensors[1].id: must be printable text")
    return out


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    d = tmp_path_factory.mktemp("round2")
    probes = _probes(d)
    proc = subprocess.run([sys.executable, str(BATCH)], input=json.dumps([p[1] for p in probes]),
                          text=True, check=False, capture_output=True, preexec_fn=_limited,
                          cwd=d, timeout=BATCH_TIMEOUT_S)
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == len(probes), proc.stderr[-2000:]
    assert not (d / "fixed.mcap").exists()  # nothing written for a refused input
    return {p[0]: (p, r) for p, r in zip(probes, results)}


NAMES = ["site file is a FIFO", "site file -> /dev/zero", "site file is a directory",
         "site file is a symlink loop", "site file in Latin-1", "site file with a UTF-8 BOM",
         "DBC -> /dev/zero", "password_file = /dev/zero", "log is a FIFO", "log -> /dev/zero",
         "empty log", "valid MCAP without channels", "manifest -> /dev/zero",
         "manifest in UTF-16", "CSV record is a FIFO", "recover from a FIFO",
         "recover into a missing folder", "logged EI = NaN", "logged EI = inf",
         "terminal escapes in a logged result", "stored site file with U+202E",
         "100 000 sensors in 3.4 MB", "manifest row named with U+202E",
         "simulation rate_hz = 1e7", "simulation pre = 1e12 s", "device block_size = 1e12",
         "device rate_hz = 1e300"]


@pytest.mark.parametrize("name", NAMES)
def test_round_two_probe(outcomes, name):
    (_, _argv, rc, needle), r = outcomes[name]
    err = r["err"]
    assert "Traceback" not in err, (name, err[-1500:])
    assert r["rc"] == rc, (name, r["rc"], err[-1500:])
    lines = err.strip().splitlines()
    if rc == 2:  # a refusal: one line, naming the file
        assert len(lines) == 1 and lines[0].startswith("bridgeid: error: "), (name, lines)
        assert needle in lines[0], (name, needle, lines[0])
    else:  # not reproduced: the reason among the lines
        assert any(needle in ln for ln in lines), (name, needle, lines)
    if name == "manifest row named with U+202E":
        assert "rec\\u202e.mcap" in r["out"] and "empty file (0 bytes)" in r["out"], r["out"]
    # whatever the log held, nothing reaches the terminal raw
    assert not any(c in err + r["out"] for c in "\x1b\x07\u202e"), (name, err)


def test_every_probe_is_checked(outcomes):
    assert sorted(outcomes) == sorted(NAMES)
