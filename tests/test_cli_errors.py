"""Bad input through the command line: ``bridgeid identify`` exits with 2
and prints one message on stderr naming the file and the row and column (CSV) or the key (TOML).
A valid pair of files identifies (exit 0), so each failure is the defect's, not the setup's.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import site_text, vehicle

from pipeline.app.cli import main

SENSORS = [{"id": "m1", "x": 5.0}, {"id": "m2", "x": 16.0}]
TRUCK = [vehicle("T", 10.0, 1.0, [(1.0e5, 0.0), (1.5e5, 3.0)])]


def _good_toml(**kw) -> str:
    return site_text([10.0, 12.0], SENSORS, TRUCK, EI=5.0e8, mass=3.0e4, elements_per_span=8,
                     simulation={"rate_hz": 50.0, "pre": 4.0, "noise_std": 1.0e-5, "seed": 3},
                     **kw)


def _csv_lines(n: int = 40) -> list[str]:
    t = np.arange(n) * 0.02
    lines = ["t,w:m1,w:m2,F:Ta1"]
    lines += [f"{ti:.2f},{1e-4 * np.sin(ti):.6e},{2e-4 * np.cos(ti):.6e},100000.0" for ti in t]
    return lines


def _run(capsys, tmp_path, toml: str, csv_lines: list[str] | None = None) -> tuple[int, str]:
    cfg = tmp_path / "site.toml"
    cfg.write_text(toml)
    data = tmp_path / "rec.csv"
    text = "\n".join(csv_lines if csv_lines is not None else _csv_lines()) + "\n"
    # latin-1 keeps a test's "\xb0" one byte (not UTF-8); every other character is ASCII
    data.write_bytes(text.encode("latin-1"))
    capsys.readouterr()
    rc = main(["identify", str(data), "--config", str(cfg)])
    out = capsys.readouterr()
    return rc, out.err


def test_valid_files_identify(tmp_path, capsys):
    cfg = tmp_path / "site.toml"
    cfg.write_text(_good_toml())
    data = tmp_path / "sim.csv"
    assert main(["simulate", "--config", str(cfg), "--csv", str(data)]) == 0
    assert main(["identify", str(data), "--config", str(cfg),
                 "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr()
    assert "EI =" in out.out and out.err == ""


def _set_line(lines: list[str], lineno: int, col: int, value: str) -> list[str]:
    """Replace column col (0-based) of file line lineno (1-based, header = 1)."""
    cells = lines[lineno - 1].split(",")
    cells[col] = value
    lines = list(lines)
    lines[lineno - 1] = ",".join(cells)
    return lines


@pytest.mark.parametrize("defect, pattern", [
    (lambda ls: _set_line(ls, 7, 1, "nan"), r"row 7, column 'w:m1': nan is not a finite number"),
    (lambda ls: _set_line(ls, 12, 2, "inf"), r"row 12, column 'w:m2': inf is not a finite"),
    (lambda ls: _set_line(ls, 9, 2, "abc"), r"row 9, column 'w:m2': not a number: 'abc'"),
    (lambda ls: _set_line(ls, 5, 3, ""), r"row 5, column 'F:Ta1': not a number: ''"),
    (lambda ls: _set_line(ls, 10, 0, "0.10"), (r"row 10, column 't': time 0.1 s does not "
                                               r"increase \(previous row has 0.14 s\)")),
    (lambda ls: _set_line(ls, 10, 0, "0.14"), (r"row 10, column 't': time 0.14 s does not "
                                               r"increase \(previous row has 0.14 s\)")),
    (lambda ls: _set_line(ls, 15, 0, "0.265"), (r"row 15, column 't': step 0\.025\d* s "
                                                r"differs from the sample interval 0\.02\d* s")),
    # a plain name (m2) or an unknown prefix (q:m2) is a DAQ's extra column, ignored with a
    # note (tests/test_daq_formats.py); no time column is an error
    (lambda ls: _set_line(ls, 1, 0, "tick"), r"row 1, column 1: no time column"),
    (lambda ls: _set_line(ls, 1, 2, "time"), r"two time columns, 't' and 'time'"),
    (lambda ls: ls[:20] + [ls[20] + ",1.0"] + ls[21:], r"row 21: 5 values, header has 4"),
    # float() would take these and change the record silently
    (lambda ls: _set_line(ls, 8, 3, "1_00000.0"), r"row 8, column 'F:Ta1': not a number: '1_00000"),
    (lambda ls: _set_line(ls, 6, 1, "0x1p-3"), r"row 6, column 'w:m1': not a number: '0x1p-3'"),
    (lambda ls: _set_line(ls, 4, 2, "1e"), r"row 4, column 'w:m2': not a number: '1e'"),
    # not UTF-8, so read as Windows-1252: the degree sign is text; a field over the limit
    (lambda ls: _set_line(ls, 3, 3, "1\xb0"), r"row 3, column 'F:Ta1': not a number: '1°'"),
    (lambda ls: _set_line(ls, 11, 2, '"' + "1" * 200_000 + '"'), r"row 11: field larger than"),
])
def test_csv_errors_name_row_and_column(tmp_path, capsys, defect, pattern):
    rc, err = _run(capsys, tmp_path, _good_toml(), defect(_csv_lines()))
    assert rc == 2
    assert err.startswith("bridgeid: error: ")
    assert str(tmp_path / "rec.csv") in err
    assert re.search(pattern, err), err


def _edit(toml: str, old: str, new: str) -> str:
    assert old in toml, old
    return toml.replace(old, new, 1)


_SUPPORTS = [{"x": 0.0}, {"x": 10.0}, {"x": 22.0}]

TOML_CASES = {
    "unknown key": (
        lambda: _edit(_good_toml(), "damping_ratio = 0.02", "damping_ratio = 0.02\ncolour = 1"),
        r"structure\.colour: unknown key"),
    "unknown top-level table": (
        lambda: _good_toml() + "[sensorz]\nx = 1\n", r"sensorz: unknown key"),
    "missing key": (
        lambda: _edit(_good_toml(), "mass_per_length = 30000.0\n", ""),
        r"structure\.mass_per_length: missing required key"),
    "missing axle load": (
        lambda: _edit(_good_toml(), 'load = 150000.0\n', ""),
        r"vehicles\[0\]\.axles\[1\]\.load: missing required key"),
    "wrong type": (
        lambda: _edit(_good_toml(), "speed = 10.0", 'speed = "fast"'),
        r"vehicles\[0\]\.speed: expected a number in m/s, got str 'fast'"),
    "wrong type (bool)": (
        lambda: _edit(_good_toml(), "elements_per_span = 8", "elements_per_span = true"),
        r"structure\.elements_per_span: expected an integer, got a boolean"),
    "negative span": (
        lambda: _edit(_good_toml(), "spans = [10.0, 12.0]", "spans = [10.0, -12.0]"),
        r"structure\.spans\[1\]: must be > 0, got -12\.0"),
    "sensor outside": (
        lambda: _edit(_good_toml(), "x = 16.0", "x = 30.0"),
        r"sensors\[1\]\.x: sensor outside the structure \[0, 22\.0\] m: x = 30\.0 m"),
    "two supports at one point": (
        lambda: _good_toml(supports=[{"x": 0.0}, {"x": 10.0}, {"x": 10.0}]),
        r"structure\.supports\[2\]\.x: two supports at x = 10\.0 m"),
    "support off a span end": (
        lambda: _good_toml(supports=[{"x": 0.0}, {"x": 11.0}, {"x": 22.0}]),
        r"structure\.supports\[1\]\.x: support 1 must sit at span end x = 10\.0 m"),
    "not TOML": (lambda: _good_toml() + "spans = [\n", r"not valid TOML"),
    # limits: each of these took seconds to hours, gigabytes, or ended in a traceback
    "nested 100 000 deep": (lambda: _good_toml() + "deep = " + "[" * 100_000 + "]" * 100_000,
                            r"nested too deeply"),
    "dotted key of 20 000 parts": (lambda: _good_toml() + "\n" + ".".join(["a"] * 20_000)
                                   + " = 1\n", r"line \d+: a key of more than 64 dotted parts"),
    "100 000 spans": (
        lambda: _edit(_good_toml(), "spans = [10.0, 12.0]", "spans = [" + "10.0, " * 10**5 + "]"),
        r"structure\.spans: 100000 spans; at most 200"),
    "a 6 MB file": (lambda: _good_toml() + "# " + "x" * 6_000_000 + "\n",
                    r"6000\d+ bytes; a site file has at most 4194304"),
    "tiny span": (
        lambda: _edit(_good_toml(), "spans = [10.0, 12.0]", "spans = [10.0, 1e-300]"),
        r"structure\.spans\[1\]: 1e-300 m is outside the physical range"),
    "ten million elements": (
        lambda: _edit(_good_toml(), "elements_per_span = 8", "elements_per_span = 10000000"),
        r"structure\.elements_per_span: 10000000 per span"),
    "EI 1e-300": (lambda: _edit(_good_toml(), "EI_design = 500000000.0", "EI_design = 1e-300"),
                  r"structure\.EI_design: 1e-300 N m² is outside the physical range"),
    "mass 1e300": (lambda: _edit(_good_toml(), "mass_per_length = 30000.0",
                                 "mass_per_length = 1e300"),
                   r"structure\.mass_per_length: 1e\+300 kg/m is outside"),
    "axle load 1e300": (lambda: _edit(_good_toml(), "load = 100000.0", "load = 1e300"),
                        r"vehicles\[0\]\.axles\[0\]\.load: 1e\+300 N is outside"),
    "speed 1e-9": (lambda: _edit(_good_toml(), "speed = 10.0", "speed = 1e-9"),
                   r"vehicles\[0\]\.speed: 1e-09 m/s is outside the physical range"),
    "entry a year late": (lambda: _edit(_good_toml(), "entry_time = 1.0", "entry_time = 3.2e7"),
                          r"vehicles\[0\]\.entry_time: 3\.2e\+07 s is outside"),
    "NUL in the site name": (lambda: _edit(_good_toml(), 'name = "', 'name = "a\\u0000'),
                             r"site\.name: must be a non-empty key-safe name \(printable"),
}


@pytest.mark.parametrize("name", list(TOML_CASES))
def test_toml_errors_name_the_key(tmp_path, capsys, name):
    make, pattern = TOML_CASES[name]
    rc, err = _run(capsys, tmp_path, make())
    assert rc == 2
    assert err.startswith("bridgeid: error: ")
    assert str(tmp_path / "site.toml") in err
    assert re.search(pattern, err), err
    assert err.count("\n") == 1  # one message, no traceback


def test_csv_with_a_utf8_bom_and_plain_numbers_reads(tmp_path):
    from pipeline.core.csvdata import read_csv

    path = tmp_path / "bom.csv"
    path.write_bytes("\ufeff".encode() + b"t,w:m1\n0.0,+1.5e-3\n0.5,.25\n1.0,-2.\n")
    rec = read_csv(path)
    assert list(rec.channels) == ["w:m1"] and rec.channels["w:m1"].tolist() == [1.5e-3, 0.25, -2.0]


def test_identify_without_config_is_an_error(tmp_path, capsys):
    data = tmp_path / "rec.csv"
    data.write_text("\n".join(_csv_lines()) + "\n")
    assert main(["identify", str(data)]) == 2
    assert "--config" in capsys.readouterr().err


def test_missing_data_file_is_an_error(tmp_path, capsys):
    cfg = tmp_path / "site.toml"
    cfg.write_text(_good_toml())
    assert main(["identify", str(tmp_path / "nope.csv"), "--config", str(cfg)]) == 2
    assert "nope.csv: cannot read" in capsys.readouterr().err


ROOT = Path(__file__).resolve().parents[1]
DEMO_SITE = str(ROOT / "pipeline" / "sites" / "demo.toml")
GOLDEN = str(ROOT / "recordings" / "demo-golden.mcap")


@pytest.mark.parametrize("args,needle", [
    (["pipeline", "--config", DEMO_SITE, "--listen", "tcp/0.0.0.0:7448"], "wildcard"),
    (["pipeline", "--config", DEMO_SITE, "--listen", "notanendpoint"], "'<proto>/<host>:<port>'"),
    (["pipeline", "--config", DEMO_SITE, "--connect", "tcp/[::]:7447"], "wildcard"),
    (["replay", GOLDEN, "--to", "tcp/0.0.0.0:7447"], "wildcard"),
])
def test_command_line_endpoints_obey_the_site_file_rules(capsys, args, needle):
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "command line" in err and needle in err, err


def test_a_port_in_use_is_a_clear_error_naming_it(capsys):
    from pipeline.core import transport as tr
    listening = tr.loopback_settings()
    taken = tr.open_session(listening)
    try:
        capsys.readouterr()
        rc = main(["pipeline", "--config", DEMO_SITE, "--listen", listening.listen[0],
                   "--timeout", "1"])
        err = capsys.readouterr().err
    finally:
        taken.close()
    assert rc == 2 and listening.listen[0] in err and "already in use" in err, err
    assert "Traceback" not in err and err.count("\n") == 1


def test_replay_to_an_endpoint_nobody_listens_on_is_refused(capsys):
    from pipeline.core import transport as tr
    capsys.readouterr()
    rc = main(["replay", GOLDEN, "--to", f"tcp/127.0.0.1:{tr.free_port()}", "--max",
               "--wait", "0.5"])
    err = capsys.readouterr().err
    assert rc == 2 and "no pipeline subscribed" in err and "nothing was sent" in err, err


def test_identify_a_log_refuses_options_for_csv_records(capsys, tmp_path):
    capsys.readouterr()
    rc = main(["identify", GOLDEN, "--report", str(tmp_path / "r"), "--window", "0", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "--window, --report apply to a CSV record" in err, err
    assert not (tmp_path / "r").exists()


def test_a_log_whose_results_do_not_reproduce_is_not_exit_0(capsys, tmp_path):
    """The golden log replayed with another bridge (EI_design and stiffness changed in its site
    file): passages are identified, but not as logged: exit 1, and it says so."""
    from replay.reader import open_log

    with open_log(GOLDEN) as log:
        text = log.metadata.site_config_text
    other = tmp_path / "other.toml"
    assert "mass_per_length" in text
    other.write_text(re.sub(r"mass_per_length\s*=\s*([0-9.e+]+)",
                            lambda m: f"mass_per_length = {float(m[1]) * 1.5!r}", text, count=1))
    capsys.readouterr()  # (as recorded it reproduces, exit 0: tests/test_e2e.py)
    rc = main(["identify", GOLDEN, "--config", str(other)])
    captured = capsys.readouterr()
    assert "reproduced: no" in captured.out and "not reproduced" in captured.err
    assert rc == 1


def test_identify_and_replay_a_log_without_the_loop_compare_the_identifications(capsys):
    """--no-diagnose on a log: the passages are identified (no loop: seconds less each) and
    compared with the logged identifications only, which they reproduce: exit 0."""
    for argv in (["identify", GOLDEN, "--no-diagnose"], ["replay", GOLDEN, "--no-diagnose"]):
        capsys.readouterr()
        assert main(argv) == 0, argv
        out = capsys.readouterr().out
        assert "reproduced: yes" in out and "loop closed" not in out, out
        assert out.count(": ok  EI = ") == 3, out
