"""Every file a bridge DAQ writes (issue #29): one simulated passage, written by each format's
own library (npTDMS, asammdf, pyarrow, h5py; TOA5 by hand, it is text) with displacement in mm,
strain in µm/m and an absolute start, identifies to the plain CSV's EI within 1e-6 with its
channels, units and start taken from the file. Then: time stamps (ISO-8601 with and without a
zone, Excel serial days), several files on several rates merged on their time stamps, and the
small ones (an unknown prefix, ``#`` comments, a quoted decimal comma)."""

from __future__ import annotations

import json
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from pipeline.app.cli import main
from pipeline.app.library import read_record
from pipeline.core.csvdata import read_csv, write_csv
from pipeline.core.daqfiles import read_record as read_any
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.site.config import parse_site
from pipeline.core.site.imports import ImportSettings, parse_import
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.sim.streams import axle_hit_flags
from tests.support.campaign import campaign_site_toml
from tests.support.sites import one_span_site

SITE = one_span_site("formats")
RATE = 200.0
START = datetime(2026, 12, 25, 9, 30, 0, 125000, tzinfo=UTC)  # the passage's first sample
BERLIN = "Europe/Berlin"  # UTC+1 in December


@pytest.fixture(scope="module")
def passage(tmp_path_factory):
    """(site, t s, channels SI, the plain CSV's EI, a directory)."""
    d = tmp_path_factory.mktemp("formats")
    site = parse_site(SITE, "<formats>")
    rec = simulate_site(site, SimulationOptions(rate_hz=RATE, pre=3.0, noise_std=1e-5, seed=5))
    # Time stamps make t = 0 the first sample, so the plain file's t starts there too (and the
    # vehicle enters 3 s later on that clock).
    site = parse_site(SITE.replace("entry_time = 2.0", f"entry_time = {float(2.0 - rec.t[0])!r}"),
                      "<formats>")
    plain = d / "plain.csv"
    # On a clean grid k/200 s: the simulator's t (−3 s + k·5 ms, summed) differs from it in the
    # last bits, which moves the found window's end by a rounding and EI by 8e-6.
    t = np.arange(len(rec.t)) / RATE
    write_csv(plain, t, {"w:s1": rec.channels["w:s1"], "e:g2": rec.channels["e:g2"]})
    back = read_csv(plain)
    return site, back.t, back.channels, identify_passage(site, back.t, back.channels).EI, d


def _check(passage, rec, start=START, units=("mm", "µm/m")):
    site, t, ch, ei, _ = passage
    assert sorted(rec.channels) == ["e:g2", "w:s1"]
    assert rec.start == start
    assert np.allclose(rec.t, t, rtol=0, atol=1e-9)
    for name in ch:
        assert np.allclose(rec.channels[name], ch[name], rtol=1e-12, atol=0), name
    text = "\n".join(rec.notes)
    for unit in units:
        assert unit in text, text
    got = identify_passage(site, rec.t, rec.channels).EI
    print(f"\n{Path(rec.path).suffix or rec.path}: EI {got:.9e} vs CSV {ei:.9e} "
          f"(rel {abs(got / ei - 1):.1e})")
    assert abs(got / ei - 1) < 1e-6
    return text


def test_tdms_written_by_nptdms(passage):
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    _, t, ch, _, d = passage
    path = d / "passage.tdms"
    props = {"wf_increment": 1 / RATE, "wf_start_offset": 0.0,
             "wf_start_time": np.datetime64(START.replace(tzinfo=None), "us")}
    with TdmsWriter(path) as w:
        w.write_segment([RootObject({"name": "passage"}), GroupObject("bridge"),
                         ChannelObject("bridge", "w:s1", ch["w:s1"] * 1e3,
                                       properties={**props, "unit_string": "mm"}),
                         ChannelObject("bridge", "e:g2", ch["e:g2"] * 1e6,
                                       properties={**props, "unit_string": "µm/m"}),
                         ChannelObject("bridge", "Accel_1", np.zeros(len(t)), properties=props)])
    assert path.read_bytes()[:4] == b"TDSm"
    text = _check(passage, read_record(path))
    assert "wf_increment" in text and "wf_start_time" in text and "unit_string" in text
    assert "'Accel_1'" in text  # an extra channel, ignored with a note


def test_mdf4_written_by_asammdf(passage):
    from asammdf import MDF, Signal

    _, t, ch, _, d = passage
    mdf = MDF(version="4.10")
    mdf.header.start_time = START
    mdf.append([Signal(ch["w:s1"] * 1e3, t, name="w:s1", unit="mm"),
                Signal(ch["e:g2"] * 1e6, t, name="e:g2", unit="µm/m")])
    path = d / "passage.mf4"
    mdf.save(path, overwrite=True)
    mdf.close()
    text = _check(passage, read_record(path))
    assert "master channel" in text and "header's start time" in text


@pytest.mark.parametrize("fmt", ["parquet", "feather"])
def test_parquet_and_feather_written_by_pyarrow(passage, fmt):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from pyarrow import feather

    _, t, ch, _, d = passage
    stamps = np.datetime64(START.replace(tzinfo=None), "ns") + np.round(t * 1e9).astype(
        "timedelta64[ns]")
    schema = pa.schema([pa.field("time", pa.timestamp("ns", tz="UTC")),
                        pa.field("w:s1", pa.float64(), metadata={"unit": "mm"}),
                        pa.field("e:g2", pa.float64(), metadata={"units": "µm/m"})])
    table = pa.table([pa.array(stamps, pa.timestamp("ns", tz="UTC")), ch["w:s1"] * 1e3,
                      ch["e:g2"] * 1e6], schema=schema)
    path = d / f"passage.{fmt}"
    (pq.write_table if fmt == "parquet" else feather.write_feather)(table, path)
    text = _check(passage, read_record(path))
    assert "field metadata" in text and "time stamps" in text
    # the magic bytes decide, not the name
    disguised = d / f"{fmt}-named.csv"
    disguised.write_bytes(path.read_bytes())
    assert read_any(disguised).channels.keys() == {"w:s1", "e:g2"}


def test_hdf5_written_by_h5py(passage):
    import h5py

    _, _t, ch, _, d = passage
    path = d / "passage.h5"
    with h5py.File(path, "w") as f:
        f.attrs["dt"] = 1 / RATE
        f.attrs["start_time"] = START.isoformat()
        f.create_dataset("w:s1", data=ch["w:s1"] * 1e3).attrs["unit"] = "mm"
        f.create_dataset("e:g2", data=ch["e:g2"] * 1e6).attrs["units"] = "µm/m"
    text = _check(passage, read_record(path))
    assert "attribute dt" in text and "attribute start_time" in text


def test_import_columns_map_a_binary_file_as_a_csv(passage):
    import h5py

    _, _t, ch, _, d = passage
    path = d / "daq_names.h5"
    with h5py.File(path, "w") as f:
        f.attrs["sample_rate"] = RATE
        f.attrs["start_time"] = START.isoformat()
        f.create_dataset("Weg_1", data=ch["w:s1"] * 1e3).attrs["unit"] = "mm"
        f.create_dataset("DMS_3", data=ch["e:g2"] / 2e-5)  # volts; the site gives the scale
    table = {"columns": {"Weg_1": {"channel": "w:s1", "unit": "mm"},
                         "DMS_3": {"channel": "e:g2", "unit": "V", "scale": 2e-5}}}
    _check(passage, read_any(path, parse_import(table, "site.toml")), units=("sample_rate",))
    table["columns"]["Weg_1"]["unit"] = "m"
    with pytest.raises(DataError, match=r"daq_names\.h5 \(HDF5 /\): column 'Weg_1': the file's "
                                        r"metadata says 'mm' but the site's \[import\] says 'm'"):
        read_any(path, parse_import(table, "site.toml"))
    table["columns"]["Wegg"] = table["columns"].pop("Weg_1")
    with pytest.raises(DataError, match=r"import\.columns\.'Wegg': no column 'Wegg' in the file"):
        read_any(path, parse_import(table, "site.toml"))


def _toa5(t, ch, start_local: datetime) -> str:
    lines = ['"TOA5","bridge","CR1000X","1234","CR1000X.Std.07","CPU:bridge.CR1X","1","Fast"',
             '"TIMESTAMP","RECORD","w:s1","e:g2","Batt_V"', '"TS","RN","mm","µm/m","V"',
             '"","","Smp","Smp","Smp"']
    for i in range(len(t)):
        stamp = (start_local + timedelta(microseconds=round(t[i] * 1e6))).strftime(
            "%Y-%m-%d %H:%M:%S.%f")
        lines.append(f'"{stamp}",{i},{ch["w:s1"][i] * 1e3:.17g},{ch["e:g2"][i] * 1e6:.17g},12.6')
    return "\r\n".join(lines) + "\r\n"


def test_toa5_with_its_timestamp_and_record_columns(passage):
    _site, t, ch, _, d = passage
    path = d / "passage.dat"
    local = START.astimezone(ZoneInfo(BERLIN)).replace(tzinfo=None)
    path.write_text(_toa5(t, ch, local), encoding="utf-8")
    with pytest.raises(DataError, match=r"passage\.dat: column 'TIMESTAMP': time stamps "
                                        r"without a zone .*import\.timezone"):
        read_any(path)
    imports = parse_import({"timezone": BERLIN}, "site.toml")
    text = _check(passage, read_any(path, imports))
    assert "TOA5" in text and "'RECORD'" in text and "Europe/Berlin" in text


def test_tob1_binary_records_under_a_text_header(passage):
    # No library writes TOB1; numpy writes its records as the logger does (little-endian,
    # FP2 big-endian), under the five quoted header lines.
    from pipeline.core.daqfiles.binary import fp2

    _, t, ch, _, d = passage
    local = START.astimezone(ZoneInfo(BERLIN)).replace(tzinfo=None)
    ns = (np.datetime64(local, "ns") - np.datetime64("1990-01-01", "ns")).astype(np.int64) \
        + np.round(t * 1e9).astype(np.int64)
    rec = np.zeros(len(t), dtype=[("s", "<u4"), ("n", "<u4"), ("r", "<u4"), ("w", "<f8"),
                                  ("e", "<f8"), ("v", ">u2")])
    rec["s"], rec["n"], rec["r"] = ns // 10**9, ns % 10**9, np.arange(len(t))
    rec["w"], rec["e"], rec["v"] = ch["w:s1"] * 1e3, ch["e:g2"] * 1e6, (1 << 13) | 126  # 12.6
    head = ['"TOB1","bridge","CR1000X","1234","OS","CPU:b.CR1X","1","Fast"',
            '"SECONDS","NANOSECONDS","RECORD","w:s1","e:g2","Batt_V"',
            '"SECONDS","NANOSECONDS","RN","mm","µm/m","V"', '"","","","Smp","Smp","Smp"',
            '"ULONG","ULONG","ULONG","IEEE8","IEEE8","FP2"']
    path = d / "passage_tob1.dat"
    path.write_bytes("\r\n".join(head).encode("utf-8") + b"\r\n" + rec.tobytes())
    text = _check(passage, read_any(path, ImportSettings(timezone=BERLIN)))
    assert "TOB1" in text and "'RECORD'" in text and "'Batt_V'" in text
    raw = np.array([(1 << 13) | 126, 0x8000 | (3 << 13) | 5, 8191, 0x8000 | 8191, 8190],
                   dtype=np.uint16)
    got = fp2(raw)
    assert got[0] == 12.6 and got[1] == -0.005 and got[2] == np.inf and got[3] == -np.inf
    assert np.isnan(got[4])


def test_iso_time_stamps_with_and_without_a_zone(passage):
    _, t, ch, _, d = passage
    for zone, settings in (("+01:00", None), ("", ImportSettings(timezone=BERLIN))):
        local = START.astimezone(ZoneInfo(BERLIN)).replace(tzinfo=None)
        rows = ["time,w:s1,e:g2"] + [
            f"{(local + timedelta(microseconds=round(t[i] * 1e6))).isoformat()}{zone},"
            f"{float(ch['w:s1'][i])!r},{float(ch['e:g2'][i])!r}" for i in range(len(t))]
        path = d / f"iso{len(zone)}.csv"
        path.write_text("\n".join(rows) + "\n")
        _check(passage, read_any(path, settings), units=("ISO-8601",))
    lines = path.read_text().splitlines()
    lines[7] = lines[7].replace("T10:30:00", "T10:3x:00")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"iso0\.csv: column 'time': row 8: not an ISO-8601"):
        read_any(path, ImportSettings(timezone=BERLIN))


def test_excel_serial_days(passage):
    site, t, ch, ei, d = passage
    local = START.astimezone(ZoneInfo("UTC")).replace(tzinfo=None)
    day0 = (local - datetime(1899, 12, 30)) / timedelta(days=1)
    rows = ["Date,w:s1,e:g2"] + [f"{day0 + t[i] / 86400:.17g},{float(ch['w:s1'][i])!r},"
                                 f"{float(ch['e:g2'][i])!r}" for i in range(len(t))]
    path = d / "excel.csv"
    path.write_text("\n".join(rows) + "\n")
    settings = parse_import({"time": "Date", "time_format": "excel_days", "timezone": "UTC"},
                            "site.toml")
    rec = read_any(path, settings)
    assert abs((rec.start - START).total_seconds()) < 1e-6
    # float64 days resolve ≈ 0.6 µs; rounded to whole µs, the 5 ms grid comes back exactly
    assert np.abs(rec.t - t).max() < 1e-9
    got = identify_passage(site, rec.t, rec.channels).EI
    assert abs(got / ei - 1) < 1e-6, got / ei - 1
    with pytest.raises(DataError, match=r"excel\.csv: column 'Date': .*looks like Excel serial "
                                        r"days read as seconds: set import\.time_format"):
        read_any(path, ImportSettings(time="Date"))
    with pytest.raises(ConfigError, match=r"site\.toml: import\.time_format: unknown "
                       r"time_format 'days' \(expected one of 'seconds', 'excel_days'\)"):
        parse_import({"time_format": "days"}, "site.toml")
    with pytest.raises(ConfigError, match=r"site\.toml: import\.timezone: not a time zone"):
        parse_import({"timezone": "Mars/Olympus"}, "site.toml")


def test_binary_format_errors_name_the_file_and_the_package(passage, tmp_path, monkeypatch):
    bad = tmp_path / "cut.tdms"
    bad.write_bytes(b"TDSm" + b"\x00" * 20)
    with pytest.raises(DataError, match=r"cut\.tdms: (not a readable TDMS file|a TDMS file "
                                        r"without channels)"):
        read_any(bad)
    fake = tmp_path / "fake.parquet"
    fake.write_bytes(b"\x00\x01garbage\x00")
    with pytest.raises(DataError, match=r"fake\.parquet: named like Apache Parquet but does "
                                        r"not start with its magic bytes"):
        read_any(fake)
    monkeypatch.setitem(sys.modules, "h5py", None)  # as if h5py were not installed
    h5 = tmp_path / "x.h5"
    h5.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 16)
    with pytest.raises(DataError, match=r"x\.h5: a HDF5 file needs the Python package 'h5py', "
                                        r"which is not installed"):
        read_any(h5)


def test_small_ones_unknown_prefix_comments_quoted_decimal_comma(passage, tmp_path):
    _, t, ch, _, _ = passage
    rows = ["t,w:s1,a:acc1,e:g2"] + [
        f"{float(t[i])!r},{float(ch['w:s1'][i])!r},0.5,{float(ch['e:g2'][i])!r}"
        for i in range(len(t))]
    rows.insert(40, "# operator: lorry stopped on the shoulder")
    rows.insert(41, "   # another")
    rows.append("# end of export")
    path = tmp_path / "small.csv"
    path.write_text("\n".join(rows) + "\n")
    rec = read_csv(path)
    assert np.array_equal(rec.channels["w:s1"], ch["w:s1"]) and "a:acc1" not in rec.channels
    text = "\n".join(rec.notes)
    assert "'a:acc1'" in text and "prefix bridgeid does not read" in text
    assert "skipped 3 comment line(s)" in text
    quoted = tmp_path / "quoted.csv"
    quoted.write_text('"t","w:s1"\n"0,0","-5,0"\n"0,005","6,9e-06"\n"0,01","7,5"\n')
    rec = read_csv(quoted)
    assert np.array_equal(rec.channels["w:s1"], [-5.0, 6.9e-06, 7.5])
    assert np.array_equal(rec.t, [0.0, 0.005, 0.01])


# ---- several files, several rates -------------------------------------------------------

DETECTORS = (("1", -30.0), ("2", -5.0))


@pytest.fixture(scope="module")
def two_rates(tmp_path_factory):
    """One passage simulated at 1 kHz: displacement at 200 Hz in a CSV with ISO time stamps,
    axle hits at 1 kHz in a TDMS starting 0.3 s earlier."""
    d = tmp_path_factory.mktemp("two")
    site_text = campaign_site_toml(DETECTORS)
    site = parse_site(site_text, "<two>")
    rec = simulate_site(site, SimulationOptions(rate_hz=1000.0, pre=3.0, noise_std=1e-5,
                                                seed=11))
    site_path = d / "site.toml"
    site_path.write_text(site_text)
    return site, site_path, rec, d


def _write_pair(two, lead=0.3, stamps=True):
    """disp.csv (w: at 200 Hz from t ≥ lead) and hits.tdms (h: at 1 kHz from t = 0)."""
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    _site, _, rec, d = two
    t = rec.t
    sub = slice(round(lead * 1000), None, 5)
    ws = sorted(k for k in rec.channels if k.startswith("w:"))
    header = ("time" if stamps else "t") + "," + ",".join(ws)
    rows = [header]
    for i in range(len(t))[sub]:
        when = ((START + timedelta(microseconds=round((t[i] - t[0]) * 1e6))).isoformat()
                .replace("+00:00", "Z") if stamps else repr(float(t[i] - t[0] - lead)))
        rows.append(when + "," + ",".join(repr(float(rec.channels[k][i])) for k in ws))
    disp = d / "disp.csv"
    disp.write_text("\n".join(rows) + "\n")
    props = {"wf_increment": 0.001}
    if stamps:
        props["wf_start_time"] = np.datetime64(START.replace(tzinfo=None), "us")
    hits = d / "hits.tdms"
    with TdmsWriter(hits) as wr:
        wr.write_segment([RootObject(), GroupObject("axles")] + [
            ChannelObject("axles", f"h:{i}", axle_hit_flags(t, rec.tracks, x), properties=props)
            for i, x in DETECTORS])
    return disp, hits


def test_two_files_two_rates_merge_on_their_time_stamps(two_rates, capsys):
    site, site_path, rec, d = two_rates
    disp, hits = _write_pair(two_rates)
    merged = read_any([disp, hits])
    assert sorted(merged.channels) == ["h:1", "h:2", "w:s1", "w:s2", "w:s3"]
    text = "\n".join(merged.notes)
    print("\n" + text)
    assert "time 0 at -0.300000 s" in text  # the TDMS starts 0.3 s before the CSV: said
    assert "at their own edge times (resolution 0.001 s" in text
    assert merged.start == START + timedelta(seconds=0.3)
    # each hit keeps its 1 kHz arrival estimate, and its flag rises on the first 200 Hz sample
    # at or after it
    fine = axle_hit_flags(rec.t, rec.tracks, DETECTORS[0][1])
    rise = (rec.t - rec.t[0])[np.flatnonzero(np.diff(fine) > 0) + 1] - 0.0005 - 0.3
    times, dt = merged.hits["h:1"]
    assert dt == pytest.approx(0.001) and np.allclose(times, rise, rtol=0, atol=1e-9)
    got = merged.t[np.flatnonzero(np.diff(merged.channels["h:1"]) > 0) + 1]
    assert len(got) == len(rise) and np.all((got >= rise) & (got < rise + 0.005 + 1e-9))
    # and the passage identifies from the pair as from the 1 kHz record alone
    out = d / "two.json"
    assert main(["identify", str(disp), str(hits), "--config", str(site_path), "--json",
                 str(out), "--no-diagnose"]) == 0
    js = json.loads(out.read_text())
    assert js["time"] == "2026-12-25T09:30:00.425000Z"
    alone = identify_passage(site, rec.t, rec.channels)
    assert abs(js["EI"] / alone.EI - 1) < 0.02, js["EI"] / alone.EI
    hit = js["axle_hits"][0]
    speed = hit["speed"]
    assert abs(speed / site.vehicles[0].speed - 1) < 0.002
    # measured at the detectors' 1 kHz, as from the 1 kHz record alone (not at 200 Hz)
    from pipeline.identification.axle_hits import measure_vehicles

    fine_hits = {f"h:{i}": axle_hit_flags(rec.t, rec.tracks, x) for i, x in DETECTORS}
    alone_hits = measure_vehicles(site, rec.t, {**rec.channels, **fine_hits})
    assert speed == pytest.approx(alone_hits.vehicles[0].fit.speed, rel=1e-12)
    assert hit["speed_std"] == pytest.approx(alone_hits.vehicles[0].fit.speed_std, rel=1e-9)
    assert hit["sample_interval"] == pytest.approx(0.001)
    print(f"\nmerged 200 Hz + 1 kHz: EI {js['EI']:.6e}, 1 kHz alone {alone.EI:.6e}, "
          f"speed {speed:.4f} m/s")
    assert "record start: 2026-12-25T09:30:00.425000Z" in capsys.readouterr().out


def test_files_without_absolute_times_need_start_together(two_rates, tmp_path, capsys):
    _, site_path, _, d = two_rates
    disp, hits = _write_pair(two_rates, lead=0.0, stamps=False)
    with pytest.raises(DataError, match=r"no absolute start time .*import\.start_together"):
        read_any([disp, hits])
    merged = read_any([disp, hits], ImportSettings(start_together=True))
    assert "import.start_together" in "\n".join(merged.notes)
    site = tmp_path / "site.toml"
    site.write_text(site_path.read_text() + f'\n[import]\nfiles = ["{disp}", "{hits}"]\n'
                    "start_together = true\n")
    assert main(["identify", "--config", str(site), "--no-diagnose"]) == 0
    capsys.readouterr()
    assert main(["identify", str(disp), "--config", str(site), "--no-diagnose"]) == 2
    assert "import.files names the records, and so does" in capsys.readouterr().err
    assert main(["identify", "--config", str(site_path)]) == 2
    assert "identify needs a record: DATA on the command line, or import.files" in (
        capsys.readouterr().err)
    assert main(["identify", str(disp), str(d / "x.mcap"), "--config", str(site)]) == 2
    assert "an MCAP log is identified alone" in capsys.readouterr().err


def test_a_continuous_channel_at_another_rate_is_resampled_with_an_anti_alias_filter(
        two_rates, tmp_path):
    _, _, rec, _ = two_rates
    t = rec.t
    slow = np.sin(2 * np.pi * 1.5 * t)  # 1.5 Hz, well inside 200 Hz's band
    fast = 0.5 * np.sin(2 * np.pi * 230.0 * t)  # above 200 Hz's Nyquist: must not alias
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_csv(a, t[::5], {"w:s1": rec.channels["w:s1"][::5]})
    write_csv(b, t, {"F:a1": slow + fast})
    merged = read_any([a, b], ImportSettings(start_together=True))
    inner = slice(50, -50)  # away from the FIR's edges
    err = np.abs(merged.channels["F:a1"] - slow[::5])[inner].max()
    assert err < 0.02, err  # the 230 Hz part is filtered out, not folded to 30 Hz
    assert "resample_poly (up 1, down 5" in "\n".join(merged.notes)



def test_truncated_binary_files_are_errors_naming_the_file(passage, tmp_path, capsys):
    """Each format's file cut short at a few places: a DataError naming it, never a short
    record read in silence nor a traceback from the format's library (npTDMS reads what it can
    of a cut file and only logs it; asammdf's half-built reader complains from __del__)."""
    _, _, _, _, d = passage
    names = ("passage.tdms", "passage.mf4", "passage.parquet", "passage.feather", "passage.h5",
             "passage_tob1.dat")
    if not all((d / n).exists() for n in names):  # run alone: write them as the tests above do
        for write in (test_tdms_written_by_nptdms, test_mdf4_written_by_asammdf,
                      lambda p: test_parquet_and_feather_written_by_pyarrow(p, "parquet"),
                      lambda p: test_parquet_and_feather_written_by_pyarrow(p, "feather"),
                      test_hdf5_written_by_h5py, test_tob1_binary_records_under_a_text_header):
            write(passage)
    files = [d / n for n in names]
    for src in files:
        raw = src.read_bytes()
        for frac in (0.02, 0.3, 0.7, 0.97):
            cut = tmp_path / f"cut_{src.name}"
            cut.write_bytes(raw[:max(16, int(len(raw) * frac))])
            with pytest.raises(DataError) as info:  # never read short in silence
                read_any(cut, ImportSettings(timezone=BERLIN))
            assert str(cut) in str(info.value), (src.name, frac, info.value)
    # on the command line: one line, no library's log or traceback around it
    site = tmp_path / "site.toml"
    site.write_text(SITE)
    capsys.readouterr()
    assert main(["identify", str(tmp_path / "cut_passage.tdms"), "--config", str(site)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bridgeid: error: ") and err.count("\n") == 1, err


def test_same_rate_files_on_one_grid_are_copied_and_a_late_file_cuts_the_span(passage,
                                                                              tmp_path):
    _, t, ch, _, _ = passage
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_csv(a, t, {"w:s1": ch["w:s1"]})
    write_csv(b, t[100:] - t[100], {"e:g2": ch["e:g2"][100:]})  # starts 100 samples = 0.5 s later
    merged = read_any([a, b], ImportSettings(start_together=True))
    # start_together puts b's t = 0 at a's t = 0: b ends 0.5 s before a, which is cut there;
    # both are copied (same rate, on one grid), not resampled
    n = len(t) - 100
    assert np.array_equal(merged.channels["w:s1"], ch["w:s1"][:n])
    assert np.array_equal(merged.channels["e:g2"], ch["e:g2"][100:])
    text = "\n".join(merged.notes)
    assert "cut to the span every record covers" in text and "dropped" in text, text
    # with absolute times b is placed 0.5 s later, and a's first 0.5 s are cut: said
    def stamped(path, tt, name, values, lead):
        rows = ["time," + name] + [
            (START + timedelta(seconds=float(x) + lead)).isoformat().replace("+00:00", "Z")
            + f",{float(v)!r}" for x, v in zip(tt, values)]
        path.write_text("\n".join(rows) + "\n")
    stamped(a, t, "w:s1", ch["w:s1"], 0.0)
    stamped(b, t[100:] - t[100], "e:g2", ch["e:g2"][100:], 0.5)
    merged = read_any([a, b])
    assert merged.t[0] == pytest.approx(0.5) and merged.start == START
    assert np.array_equal(merged.channels["w:s1"], ch["w:s1"][100:])
    assert np.array_equal(merged.channels["e:g2"], ch["e:g2"][100:])
    text = "\n".join(merged.notes)
    assert "time 0 at +0.500000 s" in text and "(dropped 0 … 0.5 s)" in text, text


def test_a_campaign_row_may_be_any_format(tmp_path, capsys):
    """bridgeid series reads a manifest's files as identify does: the same passages as Parquet
    and TDMS give the CSVs' EI to the last bit."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    from tests.support.campaign import write_campaign

    site, manifest, truth = write_campaign(tmp_path, 3, seed=4)
    rows = manifest.read_text().splitlines()
    for k, (p, fmt) in enumerate(zip(truth, ("parquet", "tdms"))):
        rec = read_csv(tmp_path / p.file)
        path = tmp_path / f"{Path(p.file).stem}.{fmt}"
        names = list(rec.channels)
        if fmt == "parquet":
            fields = [pa.field("t", pa.float64(), metadata={"unit": "s"})] + [
                pa.field(n, pa.float64()) for n in names]
            pq.write_table(pa.table([rec.t] + [rec.channels[n] for n in names],
                                    schema=pa.schema(fields)), path)
        else:  # with its own start: the manifest's start column is left empty
            dt = float(rec.t[1] - rec.t[0])
            start = datetime.fromisoformat(rows[k + 1].split(",")[1]).replace(tzinfo=None)
            props = {"wf_increment": dt, "wf_start_offset": float(rec.t[0]),
                     "wf_start_time": np.datetime64(start, "us")}
            rows[k + 1] = ",".join(c if j != 1 else "" for j, c in
                                   enumerate(rows[k + 1].split(",")))
            with TdmsWriter(path) as w:
                w.write_segment([RootObject(), GroupObject("g")] + [
                    ChannelObject("g", n, rec.channels[n], properties=props) for n in names])
        rows[k + 1] = rows[k + 1].replace(p.file, path.name)
    converted = tmp_path / "converted.csv"
    converted.write_text("\n".join(rows) + "\n")
    out_csv, out_any = tmp_path / "csv.json", tmp_path / "any.json"
    for m, out in ((manifest, out_csv), (converted, out_any)):
        assert main(["series", str(m), "--config", str(site), "--json", str(out),
                     "--workers", "1", "--no-diagnose"]) == 0
    a = json.loads(out_csv.read_text())["passages"]
    b = json.loads(out_any.read_text())["passages"]
    assert [p["file"] for p in b][:2] == ["p000.parquet", "p001.tdms"]
    assert all(p["status"] == "ok" for p in a + b)
    for pa_, pb in zip(a, b):
        assert abs(pb["EI"] / pa_["EI"] - 1) < 1e-6, (pa_["file"], pb["file"])
        assert pb["time"] == pa_["time"] and pb["start"] == pa_["start"]  # TDMS: its own
    # a record without a start of its own and an empty start column: that row fails, saying so
    rows[1] = ",".join(c if j != 1 else "" for j, c in enumerate(rows[1].split(",")))
    converted.write_text("\n".join(rows) + "\n")
    assert main(["series", str(converted), "--config", str(site), "--json", str(out_any),
                 "--workers", "1", "--no-diagnose"]) == 0
    first = json.loads(out_any.read_text())["passages"][0]
    assert first["status"] == "failed" and "manifest's start column" in first["reason"]
