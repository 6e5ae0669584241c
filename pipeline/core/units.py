"""Units of measured quantities, converted to the SI units bridgeid computes in.

Every channel family has one internal unit (see :data:`KINDS`): time in s, displacement and
position in m, strain as a plain ratio (1), force in N, temperature in °C, acceleration in m/s².
A unit written by a DAQ or declared in a site file (``"mm"``, ``"µm/m"``, ``"µε"``, ``"kN"``,
``"t (ms)"``'s ``ms``, ``"°F"``) is parsed by pint and turned into the affine map

    value_internal = scale · value_written + offset

(``offset`` is non-zero only for temperatures on another zero, °F or K). A unit of another
dimension than the family's is an error naming the unit and what was expected — except where the
caller gives a calibration ``scale`` (a raw quantity such as volts, × scale = the family's SI
unit), and except a mass written for a force, which is read as the weight of that mass under
standard gravity (``t`` as tonne-force) only when ``mass_as_force`` says so, because a mass is
not a force and guessing it silently would hide a wrong column.

pint's registry takes about a second to build, so it is built on first use only: a record or a
site file without units never pays for it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from pipeline.core.errors import ConfigError

# Family → (pint dimensionality of the internal unit, the internal unit as pint writes it).
KINDS: dict[str, tuple[str, str]] = {
    "time": ("[time]", "s"),
    "length": ("[length]", "m"),
    "strain": ("", "dimensionless"),
    "force": ("[mass] * [length] / [time] ** 2", "N"),
    "temperature": ("[temperature]", "degC"),
    "acceleration": ("[length] / [time] ** 2", "m/s**2"),
    "dimensionless": ("", "dimensionless"),
}

# Channel prefix (csvdata, site file) → family.
PREFIX_KIND = {"t": "time", "w": "length", "x": "length", "e": "strain", "F": "force",
               "T": "temperature", "a": "acceleration", "h": "dimensionless"}

STANDARD_GRAVITY = 9.80665  # m/s², the conventional value that defines kgf and tonne-force

# Spellings a DAQ writes that pint does not know, in their pint form. µ and μ are two code
# points (MICRO SIGN and GREEK SMALL LETTER MU); both occur in exports.
_ALIASES = {
    "µε": "microstrain", "με": "microstrain", "ue": "microstrain", "uε": "microstrain",
    "µstrain": "microstrain", "μstrain": "microstrain", "ustrain": "microstrain",
    "microstrain": "microstrain", "strain": "strain", "ε": "strain", "µm/m": "µm/m",
    "°c": "degC", "°f": "degF", "℃": "degC", "deg c": "degC", "degc": "degC",
    "grad c": "degC", "°": None,  # a bare degree sign is an angle or a temperature: refuse
    "-": "dimensionless", "1": "dimensionless", "": None,
    "t": "tonne", "to": "tonne",
}


@dataclass(frozen=True)
class LinearUnit:
    """``internal = scale · written + offset``; ``unit`` as written, for messages."""

    unit: str
    scale: float
    offset: float = 0.0

    def apply(self, values):
        """The values in the internal unit (numpy arrays or floats)."""
        if self.offset == 0.0:
            return values * self.scale if self.scale != 1.0 else values
        return values * self.scale + self.offset


IDENTITY = LinearUnit("", 1.0)


@functools.cache
def _registry():
    import pint

    # pint knows strain and microstrain (dimensionless); the DAQ spellings go through _ALIASES.
    return pint.UnitRegistry(autoconvert_offset_to_baseunit=True)


def _pint_name(unit: str) -> str | None:
    key = unit.strip()
    alias = _ALIASES.get(key.lower(), key) if key.lower() in _ALIASES else key
    if alias is None:
        return None
    # "um" is µm in every DAQ; pint already reads u as micro. A leading µ/μ is fine too.
    return alias.replace("μ", "µ")


def convert(unit: str, kind: str, *, what: str, scale: float | None = None,
            mass_as_force: bool = False) -> LinearUnit:
    """The map from values written in ``unit`` to the internal unit of ``kind``.

    ``what`` names the column, channel or key for the error message. ``scale`` is a
    calibration factor the user gave: with a unit of the family's dimension it must agree with
    the unit's own factor (1e-9 relative), else the declaration contradicts itself and is
    refused; with a unit of another dimension (``V`` for a strain) the unit is the raw
    quantity's label and ``scale`` is the conversion. Raises :class:`ConfigError`.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown quantity kind {kind!r}")
    _, internal = KINDS[kind]
    if len(unit) > 40:
        raise ConfigError(f"{what}: unit {unit[:40]!r}… is longer than 40 characters")
    name = _pint_name(unit)
    if kind == "acceleration" and unit.strip() in ("g", "g0", "gn"):
        name = "g_0"  # an accelerometer's g is standard gravity, never a gram
    if name is None:
        raise ConfigError(f"{what}: unit {unit!r} is ambiguous (write e.g. "
                          f"{_example(kind)!r})")
    ureg = _registry()
    try:
        q = ureg.Quantity(1.0, name)
    except Exception as exc:  # noqa: BLE001 - pint raises many types (undefined, syntax, …)
        raise ConfigError(f"{what}: {unit!r} is not a unit pint knows ({type(exc).__name__}); "
                          f"expected a unit of {kind} such as {_example(kind)!r}") from None
    is_mass = q.dimensionality == ureg.Quantity(1.0, "kg").dimensionality
    if kind == "force" and mass_as_force and is_mass:
        q = q * ureg.Quantity(STANDARD_GRAVITY, "m/s**2")
    if q.dimensionality != ureg.Quantity(1.0, internal).dimensionality:
        if scale is not None:
            return _checked_scale(unit, scale, what)
        hint = (" (a mass: it is read as its weight only where declared as a force in tonnes)"
                if kind == "force" and is_mass else "")
        raise ConfigError(f"{what}: {unit!r} is not a unit of {kind}{hint}; give the unit of "
                          f"the quantity (e.g. {_example(kind)!r}), or a calibration 'scale' "
                          f"({internal} per {unit})")
    a = float(q.to(internal).magnitude)
    zero = float(ureg.Quantity(0.0, name).to(internal).magnitude) if kind == "temperature" else 0.0
    factor = a - zero
    if scale is not None and not math.isclose(scale, factor, rel_tol=1e-9):
        raise ConfigError(f"{what}: unit {unit!r} means × {factor:.9g} to {internal}, but "
                          f"scale = {scale!r} says otherwise (give one of the two)")
    return LinearUnit(unit, factor, zero)


def _checked_scale(unit: str, scale: float, what: str) -> LinearUnit:
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale != 0):
        raise ConfigError(f"{what}: scale must be a finite non-zero number, got {scale!r}")
    return LinearUnit(unit, float(scale))


def _example(kind: str) -> str:
    return {"time": "ms", "length": "mm", "strain": "µm/m", "force": "kN",
            "temperature": "°C", "acceleration": "m/s²"}.get(kind, "1")


def kind_of(channel: str) -> str | None:
    """The quantity family of a channel name ``<prefix>:<id>`` (or ``t``), None if unknown."""
    if channel == "t":
        return "time"
    prefix, sep, _ = channel.partition(":")
    return PREFIX_KIND.get(prefix) if sep else None
