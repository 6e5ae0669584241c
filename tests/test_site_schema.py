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
