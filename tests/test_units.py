"""Units written by DAQs and site files, to the internal SI units (pipeline.core.units)."""

import math

import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.units import convert, kind_of


@pytest.mark.parametrize("unit, kind, scale, offset", [
    ("mm", "length", 1e-3, 0.0), ("um", "length", 1e-6, 0.0), ("µm", "length", 1e-6, 0.0),
    ("µm/m", "strain", 1e-6, 0.0), ("µε", "strain", 1e-6, 0.0), ("με", "strain", 1e-6, 0.0),
    ("mm/m", "strain", 1e-3, 0.0), ("-", "strain", 1.0, 0.0),
    ("kN", "force", 1e3, 0.0), ("kgf", "force", 9.80665, 0.0),
    ("ms", "time", 1e-3, 0.0), ("min", "time", 60.0, 0.0),
    ("°C", "temperature", 1.0, 0.0), ("K", "temperature", 1.0, -273.15),
    ("°F", "temperature", 5 / 9, -160 / 9), ("g", "acceleration", 9.80665, 0.0),
])
def test_units_of_each_family_convert_to_the_internal_unit(unit, kind, scale, offset):
    lu = convert(unit, kind, what="col")
    assert math.isclose(lu.scale, scale, rel_tol=1e-12)
    assert math.isclose(lu.offset, offset, rel_tol=1e-12, abs_tol=1e-12)


def test_tonne_is_a_force_only_where_declared():
    assert convert("t", "force", what="F:a1", mass_as_force=True).scale == pytest.approx(9806.65)
    with pytest.raises(ConfigError, match="F:a1: 't' is not a unit of force"):
        convert("t", "force", what="F:a1")


def test_a_raw_unit_needs_a_calibration_scale_and_a_contradiction_is_refused():
    assert convert("V", "strain", what="c", scale=2e-5).scale == 2e-5
    with pytest.raises(ConfigError, match="'V' is not a unit of strain"):
        convert("V", "strain", what="c")
    with pytest.raises(ConfigError, match="c: unit 'mm' means × 0.001 to m, but scale = 1.0"):
        convert("mm", "length", what="c", scale=1.0)
    assert convert("mm", "length", what="c", scale=1e-3).scale == 1e-3


@pytest.mark.parametrize("unit, match", [
    ("foo", "not a unit pint knows"), ("°", "ambiguous"), ("s", "not a unit of length"),
    ("1/0", "not a unit pint knows"), ("m" * 50, "longer than 40"),
])
def test_bad_units_name_the_column(unit, match):
    with pytest.raises(ConfigError, match=f"w:s1: .*{match}"):
        convert(unit, "length", what="w:s1")


def test_channel_families():
    assert [kind_of(c) for c in ("t", "w:s1", "e:g", "F:1", "T:air", "h:d1", "q:z", "w")] == [
        "time", "length", "strain", "force", "temperature", "dimensionless", None, None]
