"""DAQ exports read as bridgeid's own CSV: one simulated passage written plain, then in each
export style a user meets (catman-like, Dewesoft-like, BOM, units row, units in brackets,
headerless with [import], Windows-1252, UTF-16, extra columns, CR / CRLF, t not first, a
trailing delimiter, whitespace columns); each identifies to the plain file's EI within 1e-9.
Values written in mm, µm/m, ms or volts are written with 17 significant digits so the
conversion back is exact to rounding. Then: mm without a unit → the plausibility warning (and
``--strict`` → 3); contradictions and mistakes in [import] → an error naming the column.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.app.cli import main as cli_main
from pipeline.core.csvdata import read_csv, write_csv
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site
from tests.support.sites import one_span_site

SITE = one_span_site("import")

V_PER_STRAIN = 2.0e-5  # the headerless file's strain column in volts: strain = V × 2e-5


def _g(x: float) -> str:
    return f"{x:.17g}"


def _passage(directory: Path):
    """The site, the simulated record (t, channels as read back) and the plain CSV's EI."""
    site = parse_site(SITE, "<import>")
    rec = simulate_site(site, SimulationOptions(rate_hz=200.0, pre=3.0, noise_std=1e-5, seed=5))
    plain = directory / "plain.csv"
    write_csv(plain, rec.t, {"w:s1": rec.channels["w:s1"], "e:g2": rec.channels["e:g2"]})
    back = read_csv(plain)
    assert back.notes == []  # bridgeid's own format needs no note
    return site, rec.t, back.channels, identify_passage(site, back.t, back.channels).EI


@pytest.fixture(scope="module")
def passage(tmp_path_factory):
    return _passage(tmp_path_factory.mktemp("plain"))


def _table(t, ch, header, cols, sep=",", dec=".", end="\n", trail="") -> str:
    """A text table: header lines, then one row per sample of the given column functions."""
    rows = [header] if isinstance(header, str) else list(header)
    fmt = [lambda i, f=f: f(i) for f in cols]
    for i in range(len(t)):
        cells = [c(i) for c in fmt]
        rows.append(sep.join(cells).replace(".", dec) if dec != "." else sep.join(cells))
    return end.join(r + trail for r in rows) + end


def _exports(t, ch) -> dict[str, tuple[bytes, str | None]]:
    """Each export style: (file bytes, [import] TOML or None)."""
    w, e = ch["w:s1"], ch["e:g2"]
    si = [lambda i: _g(t[i]), lambda i: _g(w[i]), lambda i: _g(e[i])]
    mm = [lambda i: _g(t[i]), lambda i: _g(w[i] * 1e3), lambda i: _g(e[i] * 1e6)]
    plain = _table(t, ch, "t,w:s1,e:g2", si)
    out = {
        "catman (preamble, tab, units row)": (_table(
            t, ch, ["catman Easy ASCII export", "File: passage.bin", "Sample rate: 200 Hz", "",
                    "Time\tw:s1\te:g2\tTemperature", "s\tmm\tµm/m\t°C"],
            [*mm, lambda i: "21.5"], sep="\t").encode("utf-8"), None),
        "Dewesoft (';', decimal comma, CRLF)": (_table(
            t, ch, ["Time [s];w:s1 [mm];e:g2 [µε];Accel_1 [g]"],
            [*mm, lambda i: "0.01"], sep=";", dec=",", end="\r\n").encode("utf-8"), None),
        "UTF-8 BOM": ("\ufeff".encode() + plain.encode(), None),
        "units row": (_table(t, ch, ["t,w:s1,e:g2", "s,mm,µm/m"], mm).encode(), None),
        "units in brackets (ms, mm)": (_table(
            t, ch, "t [ms],w:s1 (mm),e:g2 [µm/m]",
            [lambda i: _g(t[i] * 1e3), mm[1], mm[2]]).encode(), None),
        "time_ms, t not first": (_table(
            t, ch, "w:s1,e:g2,time_ms", [si[1], si[2], lambda i: _g(t[i] * 1e3)]).encode(), None),
        "headerless with [import]": (_table(
            t, ch, [], [lambda i: _g(t[i] * 1e3), mm[1], lambda i: _g(e[i] / V_PER_STRAIN)],
            sep="\t").encode(), ('time = 1\ntime_unit = "ms"\n[import.columns]\n'
                                  '"2" = { channel = "w:s1", unit = "mm" }\n'
                                  f'"3" = {{ channel = "e:g2", unit = "V", scale = {V_PER_STRAIN} }}\n')),
        "DAQ names with [import]": (_table(
            t, ch, ["Zeit;Weg_1;DMS_3", "ms;;"], [lambda i: _g(t[i] * 1e3), mm[1], si[2]],
            sep=";", dec=",").encode("cp1252"),
            ('time = "Zeit"\n[import.columns]\n"Weg_1" = { channel = "w:s1", unit = "mm" }\n'
             '"DMS_3" = { channel = "e:g2" }\n')),
        "Windows-1252 (°C in a comment and the units row)": (_table(
            t, ch, ["; Temperatur in °C, Dehnung in µm/m", "Zeit [s];w:s1;e:g2;T:air",
                    "s;mm;µm/m;°C"],
            [*mm, lambda i: "12,5"], sep=";", dec=",").replace("Zeit [s]", "time [s]")
            .encode("cp1252"), None),
        "UTF-16 (BOM)": (plain.encode("utf-16"), None),
        "extra columns": (_table(
            t, ch, "Temperature,t,w:s1,Status,e:g2,Accel_1",
            [lambda i: "20.0", si[0], si[1], lambda i: "OK", si[2], lambda i: "0.1"]).encode(),
            None),
        "CR line ends": (plain.replace("\n", "\r").encode(), None),
        "CRLF line ends": (plain.replace("\n", "\r\n").encode(), None),
        "trailing delimiter": (_table(t, ch, "t,w:s1,e:g2", si, trail=",").encode(), None),
        "whitespace columns": (_table(t, ch, "   t   w:s1   e:g2", si, sep="   ").encode(), None),
    }
    return out


def _import_site(toml: str | None):
    return parse_site(SITE + ("\n[import]\n" + toml if toml else ""), "<import>")


def export_differences(passage, tmp_path) -> dict[str, float]:
    """Export style → |EI / EI_plain − 1| (also used by the README table's script)."""
    site, t, ch, ei_plain = passage
    out = {}
    for k, (name, (raw, toml)) in enumerate(_exports(t, ch).items()):
        path = tmp_path / f"export{k}.csv"
        path.write_bytes(raw)
        rec = read_csv(path, _import_site(toml).imports)
        assert set(rec.channels) >= {"w:s1", "e:g2"}, name
        np.testing.assert_allclose(rec.t, t, rtol=1e-12, atol=1e-12, err_msg=name)
        for c in ("w:s1", "e:g2"):
            np.testing.assert_allclose(rec.channels[c], ch[c], rtol=1e-12, err_msg=name)
        out[name] = abs(identify_passage(site, rec.t, rec.channels).EI / ei_plain - 1.0)
    return out


def test_every_export_style_identifies_to_the_plain_csvs_EI(passage, tmp_path):
    diffs = export_differences(passage, tmp_path)
    assert len(diffs) == 15
    assert max(diffs.values()) <= 1e-9, diffs


def test_ignored_columns_and_the_reading_are_noted(passage, tmp_path, capsys):
    _, t, ch, _ = passage
    raw, _ = _exports(t, ch)["extra columns"]
    path = tmp_path / "extra.csv"
    path.write_bytes(raw)
    rec = read_csv(path)
    assert set(rec.channels) == {"w:s1", "e:g2"}
    assert any("'Temperature', 'Status', 'Accel_1'" in n for n in rec.notes), rec.notes
    cfg = tmp_path / "site.toml"
    cfg.write_text(SITE)
    assert cli_main(["identify", str(path), "--config", str(cfg), "--no-diagnose"]) == 0
    assert "note: " in capsys.readouterr().out and "'Status'" in rec.notes[0]
    raw, _ = _exports(t, ch)["catman (preamble, tab, units row)"]
    path.write_bytes(raw)
    note = read_csv(path).notes[0]
    assert "tab-separated" in note and "3 preamble line(s)" in note and "units row" in note


def test_displacement_in_mm_without_a_unit_is_a_loud_warning_and_strict_exit_3(passage,
                                                                                tmp_path,
                                                                                capsys):
    site, t, ch, _ = passage
    path = tmp_path / "mm.csv"
    path.write_text(_table(t, ch, "t,w:s1", [lambda i: _g(t[i]),
                                             lambda i: _g(ch["w:s1"][i] * 1e3)]))
    cfg = tmp_path / "site.toml"
    cfg.write_text(SITE)
    out_json = tmp_path / "r.json"
    for extra, status in (([], 0), (["--strict"], 3)):
        capsys.readouterr()
        assert cli_main(["identify", str(path), "--config", str(cfg), "--no-diagnose",
                         "--json", str(out_json), *extra]) == status
        out = capsys.readouterr()
        assert "WARNING: implausible EI" in out.out and "0.001 ×" in out.out
        assert "units and scale" in out.err
    import json

    warnings = json.loads(out_json.read_text())["warnings"]
    assert len(warnings) == 1 and warnings[0].startswith("implausible EI: ")
    # one channel in mm among correct ones: that sensor's W0 is named
    mixed = tmp_path / "mixed.csv"
    mixed.write_text(_table(t, ch, "t,w:s1,e:g2", [lambda i: _g(t[i]),
                                                   lambda i: _g(ch["w:s1"][i] * 1e3),
                                                   lambda i: _g(ch["e:g2"][i])]))
    rec = read_csv(mixed)
    res = identify_passage(site, rec.t, rec.channels)
    assert any(w.startswith("implausible W0 on w:s1") for w in res.warnings), res.warnings


@pytest.mark.parametrize("head, toml, needle", [
    # a units row saying mm and [import] saying m
    ("Zeit,Weg_1\ns,mm", 'time = "Zeit"\n[import.columns]\n"Weg_1" = { channel = "w:s1", unit = "m" }',
     r"column 'Weg_1': the units row says 'mm' but the site's \[import\] says 'm'"),
    ("t [ms],w:s1 [mm]\ns,mm", None, r"column 't \[ms\]': the units row says 's' but its name says 'ms'"),
    ("Zeit,Weg_1", 'time = "Zeit"\n[import.columns]\n"Weg_2" = { channel = "w:s1" }',
     r"import.columns.'Weg_2': no column 'Weg_2' in the file"),
    ("t,w:s1,Weg [mm]", '[import.columns]\n"Weg" = { channel = "w:s1" }',
     r"column 'Weg \[mm\]': channel 'w:s1' is already read from column 'w:s1'"),
    ("t,w:s1,Weg,Weg [mm]", '[import.columns]\n"Weg" = { channel = "w:s2" }',
     r"2 columns are named 'Weg'"),
    ("t,w:s1", '[import.columns]\n"t" = { channel = "w:s2" }', r"column 't': claimed twice"),
    ("t,w:s1", 'time = "Zeit"', r"import.time: no column 'Zeit' in the file"),
    ("t,w:s1\ns,furlong/fortnight", None, r"column 'w:s1': 'furlong/fortnight' is not a unit of"),
    ("t,F:a1\ns,t", None, r"column 'F:a1': 't' is not a unit of force \(a mass"),
    ("t,Weg\ns,V", '[import.columns]\n"Weg" = { channel = "w:s1", unit = "V" }',
     r"column 'Weg': 'V' is not a unit of length"),
])
def test_a_contradiction_or_a_missing_column_is_an_error_naming_the_column(tmp_path, head, toml,
                                                                          needle):
    path = tmp_path / "c.csv"
    ncol = head.split("\n")[0].count(",") + 1
    rows = [",".join([f"{0.01 * i:.2f}"] + ["1"] * (ncol - 1)) for i in range(50)]
    path.write_text(head + "\n" + "\n".join(rows) + "\n")
    with pytest.raises((DataError, ConfigError), match=needle) as err:
        read_csv(path, _import_site(toml).imports)
    assert str(path) in str(err.value)


def test_tonnes_are_a_force_where_declared(tmp_path):
    path = tmp_path / "f.csv"
    path.write_text("t,Last\ns,t\n" + "".join(f"{0.01 * i:.2f},10\n" for i in range(5)))
    rec = read_csv(path, _import_site('[import.columns]\n"Last" = { channel = "F:a1", '
                                      'mass_as_force = true }').imports)
    assert rec.channels["F:a1"][0] == pytest.approx(10 * 1000 * 9.80665, rel=1e-12)
    path.write_text("t,F:a1 [tf]\n" + "".join(f"{0.01 * i:.2f},10\n" for i in range(5)))
    assert read_csv(path).channels["F:a1"][0] == pytest.approx(98066.5, rel=1e-12)


@pytest.mark.parametrize("toml, needle", [
    ('[import.columns]\n"W" = { channel = "w:s1", chanel = "x" }',
     r"import.columns.W.chanel: unknown key"),
    ('[import.columns]\n"W" = { channel = "s1" }', r"import.columns.W.channel: expected a channel"),
    ('[import.columns]\n"A" = { channel = "w:s1" }\n"B" = { channel = "w:s1" }',
     r"import.columns.B.channel: channel 'w:s1' is already given to column 'A'"),
    ('time = 0', r"import.time: a column index is 1-based"),
    ('time = "Z"\n[import.columns]\n"Z" = { channel = "w:s1" }',
     r"import.time: column 'Z' is also mapped"),
    ('[import.columns]\n"W" = { channel = "w:s1", scale = 0 }', r"import.columns.W.scale"),
    ('[import.columns]\n"W" = { channel = "w:s1", mass_as_force = true }',
     r"import.columns.W.mass_as_force: only a force channel"),
    ('delimiter = ";"', r"import.delimiter: unknown key"),
])
def test_import_table_errors_name_the_key(toml, needle):
    with pytest.raises(ConfigError, match=needle) as err:
        _import_site(toml)
    assert str(err.value).startswith("<import>: import.")


@pytest.mark.parametrize("cell", ["1_0", "0x1p-3", "1e", "nan", "inf", "infinity", "", " ",
                                  "abc", "1.5.3", "١", "1,5", "--1"])
@pytest.mark.parametrize("style", ["comma", "semicolon decimal comma"])
def test_every_cell_is_still_a_plain_decimal(tmp_path, cell, style):
    sep, dec = ("," , ".") if style == "comma" else (";", ",")
    rows = [f"{0.01 * i:.2f}{sep}{i}.5".replace(".", dec) for i in range(30)]
    if dec == "," and cell == "1,5":
        cell = "1.5"  # a decimal point in a decimal-comma file
    rows[17] = f"0{dec}17{sep}{cell}"
    path = tmp_path / "cell.csv"
    path.write_text(f"t{sep}w:s1\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataError, match=r"row 19(, column 'w:s1'|: 3 values)") as err:
        read_csv(path)
    assert str(path) in str(err.value)


def test_a_huge_field_and_a_nul_are_clear_errors(tmp_path):
    path = tmp_path / "h.csv"
    body = "".join(f"{0.01 * i:.2f},1\n" for i in range(20))
    path.write_text("t,w:s1\n" + body + "0.20,0" + "0" * 200_000 + "1\n")
    with pytest.raises(DataError, match=r"row 22: field larger than field limit \(131072\)"):
        read_csv(path)
    path.write_bytes(("t,w:s1\n" + body).encode("utf-16-le"))  # UTF-16 without its BOM
    with pytest.raises(DataError, match=r"row 1: a NUL character"):
        read_csv(path)


@pytest.mark.parametrize("rows, needle", [
    (["0,1,9", "0.5,2", "1,3"], r"row 2: 3 values, header has 2"),  # a wider first row
    (["0,1", "0.5,2,9", "1,3"], r"row 3: 3 values, header has 2"),
    (["0,1", "0.5", "1,3"], r"row 3: 1 values, header has 2"),
    (["0,1", "0.5,2,", "1,3", ""], None),  # one trailing delimiter and a blank line: fine
])
def test_every_row_has_the_headers_width(tmp_path, rows, needle):
    path = tmp_path / "w.csv"
    path.write_text("t,w:s1\n" + "\n".join(rows) + "\n")
    if needle is None:
        assert read_csv(path).channels["w:s1"].tolist() == [1.0, 2.0, 3.0]
        return
    with pytest.raises(DataError, match=needle):
        read_csv(path)


if __name__ == "__main__":
    # The README's table: python tests/test_csv_import.py
    sys.path.insert(0, str(Path(__file__).parent))
    with tempfile.TemporaryDirectory() as tmp:
        p = _passage(Path(tmp))
        print(f"plain CSV: EI = {p[3]:.9e} N m²\n")
        print("| export style | EI relative difference to the plain CSV |")
        print("|---|---|")
        for name, d in export_differences(p, Path(tmp)).items():
            print(f"| {name} | {d:.1e} |")
