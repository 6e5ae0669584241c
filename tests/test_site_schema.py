"""The site file's schema: one declaration per key gives the parser's checks, its defaults, its
errors (the allowed keys and the closest one, the unit of a number, a quantity written with its
unit) and the reference page docs/site-file.md."""

from __future__ import annotations

import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site

SITE = """
[site]
name = "b1"
[structure]
spans = [20.0]
mass_per_length = 5000.0
EI_design = 1.0e9
[[sensors]]
id = "s1"
x = 10.0
[[vehicles]]
id = "T1"
speed = {speed}
entry_time = 1.0
[[vehicles.axles]]
id = "a1"
load = {load}
"""


def _site(speed="10.0", load="100000.0", extra=""):
    return parse_site(SITE.format(speed=speed, load=load) + extra, "site.toml")


def test_a_misspelt_key_names_the_closest_and_the_allowed_keys():
    with pytest.raises(ConfigError) as exc:
        parse_site(SITE.format(speed="10.0", load="1e5").replace("speed", "spead"), "site.toml")
    msg = str(exc.value)
    assert msg.startswith("site.toml: vehicles[0].spead: unknown key; did you mean 'speed'?")
    assert "allowed in [[vehicles]]: id, speed, entry_time, lateral_factor, y, axles" in msg


def test_a_key_far_from_any_lists_the_allowed_keys_without_a_guess():
    with pytest.raises(ConfigError, match=r"structure\.colour: unknown key \(allowed in "
                                          r"\[structure\]: spans, mass_per_length"):
        parse_site(SITE.format(speed="10.0", load="1e5").replace(
            "EI_design", 'colour = "red"\nEI_design'), "site.toml")


@pytest.mark.parametrize("speed, load, v, f", [
    ('"20 km/h"', "152000.0", 20 / 3.6, 152000.0),
    ("5.5", '"152 kN"', 5.5, 152000.0),
    ('"72 m/s"', '"15.5 t_force"', 72.0, 15.5 * 9806.65),
])
def test_a_quantity_with_its_unit_is_read_in_si_and_echoed(speed, load, v, f):
    site = _site(speed, load)
    assert site.vehicles[0].speed == pytest.approx(v, rel=1e-12)
    assert site.vehicles[0].axles[0].load == pytest.approx(f, rel=1e-12)
    written = [x for x in (speed, load) if x.startswith('"')]
    assert len(site.notes) == len(written)
    for note, text in zip(site.notes, written):
        assert note.startswith("site.toml: vehicles[0].") and text.strip('"') in note
    assert any(" m/s" in n or " N" in n for n in site.notes)


def test_a_quantity_of_another_dimension_is_refused_with_the_conversion():
    with pytest.raises(ConfigError) as exc:
        _site('"20 kN"')
    msg = str(exc.value)
    assert "vehicles[0].speed: expected a number in m/s, got str '20 kN'" in msg
    assert "20000 kg·m/s²" in msg and "not convertible to m/s" in msg


def test_a_number_error_names_the_unit():
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.axles\[0\]\.load: must be > 0 N, "
                                          r"got -5"):
        _site(load="-5")
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.speed: expected a number in m/s, "
                                          r"got a boolean"):
        _site("true")


@pytest.mark.parametrize("speed, advice", [("72", '"72 km/h" or 20.0'),
                                           ("90", '"90 km/h" or 25.0')])
def test_a_plain_speed_above_a_road_vehicle_s_is_read_as_km_h(speed, advice):
    with pytest.raises(ConfigError) as exc:
        _site(speed)
    msg = str(exc.value)
    assert "vehicles[0].speed:" in msg and "looks like km/h" in msg and advice in msg


def test_a_site_without_units_has_no_notes_and_its_values_are_unchanged():
    site = _site("50", "1e5")
    assert site.notes == ()
    assert site.vehicles[0].speed == 50.0 and isinstance(site.vehicles[0].speed, float)
    assert site.structure.supports[0].x == 0.0 and site.structure.damping_ratio == 0.02


# ---- the schema itself and the reference page -----------------------------------------------

def test_the_committed_reference_page_is_the_schema_s():
    from pathlib import Path

    from pipeline.core.site.reference import render

    page = Path(__file__).resolve().parents[1] / "docs" / "site-file.md"
    assert page.read_text(encoding="utf-8") == render(), (
        "docs/site-file.md is stale: python -m pipeline.core.site.reference > docs/site-file.md")


def test_the_reference_command_writes_the_page(capsys):
    from pipeline.core.site.reference import main, render

    assert main() == 0
    out = capsys.readouterr().out
    assert out == render()
    for header in ("## Top level", "## `[[vehicles.axles]]`", "## `[[devices]]`",
                   "## `[zenoh.tls]`", "## `[import.columns.<column>]`", "## `[simulation]`"):
        assert header in out
    assert "| `speed` | number | m/s | **required** | [0.01, 100]; > 0 |" in out


def test_every_declared_unit_is_one_pint_reads():
    from pipeline.core.site.schema import SCHEMA, quantity

    for spec in SCHEMA.values():
        for k in spec.keys:
            if k.unit:
                assert quantity(f"1 {k.unit}", k.unit) == pytest.approx(1.0), (spec.name, k)


@pytest.mark.parametrize("table, settings", [
    ("logging", "pipeline.core.site.logs:LoggingSettings"),
    ("simulation", "pipeline.core.site.simulation:SimulationOptions"),
    ("identify", "pipeline.core.site.identify:IdentifyOptions"),
    ("live_view", "pipeline.core.site.live_view:LiveViewSettings"),
    ("import", "pipeline.core.site.imports:ImportSettings"),
    ("zenoh", "pipeline.core.site.transport:ZenohSettings"),
    ("structure", "pipeline.core.site.config:Structure"),
    ("sensors", "pipeline.core.site.config:SensorSpec"),
    ("devices", "pipeline.core.site.devices:DeviceSpec"),
    ("devices.frame.fields", "pipeline.core.site.serial_formats:FrameField"),
])
def test_declared_defaults_are_the_settings_defaults(table, settings):
    import dataclasses
    import importlib

    from pipeline.core.site.schema import REQUIRED, SCHEMA

    module, name = settings.split(":")
    cls = getattr(importlib.import_module(module), name)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    defaults = {n: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
                for n, f in fields.items() if f.default is not dataclasses.MISSING
                or f.default_factory is not dataclasses.MISSING}
    compared = 0
    for k in SCHEMA[table].keys:
        if k.name in defaults and k.default is not REQUIRED and k.default is not None:
            want = defaults[k.name]
            got = tuple(k.default) if isinstance(want, tuple) else k.default
            assert got == want, (table, k.name)
            compared += 1
    assert compared >= 1


def test_a_key_read_but_not_declared_is_a_programming_error():
    from pipeline.core.site.schema import SchemaError
    from pipeline.core.site.table import Table

    with pytest.raises(SchemaError, match="'no_such_key' of \\[import\\] is read but not declared"):
        Table({}, "site.toml", "import").get("no_such_key", str, None)


def test_identify_echoes_a_quantity_written_with_its_unit(tmp_path, capsys):
    from pipeline.app.cli import main
    from pipeline.core.csvdata import write_csv
    from pipeline.sim.scenario import SimulationOptions, simulate_site

    rec = simulate_site(_site("10.0", "100000.0"),
                        SimulationOptions(rate_hz=100.0, pre=3.0, noise_std=1e-6, seed=3))
    write_csv(tmp_path / "rec.csv", rec.t, dict(rec.channels))
    cfg = tmp_path / "site.toml"
    cfg.write_text(SITE.format(speed='"36 km/h"', load='"100 kN"'))
    capsys.readouterr()
    assert main(["identify", str(tmp_path / "rec.csv"), "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert f"note: {cfg}: vehicles[0].speed = '36 km/h' read as 10 m/s" in out
    assert f"note: {cfg}: vehicles[0].axles[0].load = '100 kN' read as 100000 N" in out
    cfg.write_text(SITE.format(speed='"36 kN"', load="1e5"))
    assert main(["identify", str(tmp_path / "rec.csv"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"bridgeid: error: {cfg}: vehicles[0].speed: expected a number in m/s")
    assert "Traceback" not in err


def test_an_integer_key_takes_a_whole_quantity():
    site = _site(extra='[logging]\nrotate_bytes = "1 GiB"\nchunk_size = "64 KiB"\n')
    assert site.logging.rotate_bytes == 2**30 and isinstance(site.logging.rotate_bytes, int)
    assert site.logging.chunk_size == 65536
    with pytest.raises(ConfigError, match=r"logging\.chunk_size: expected an integer, got float"):
        _site(extra='[logging]\nchunk_size = "2.0005 kB"\n')
