"""The site file's schema: every table and key declared once, with its type, unit, default,
allowed values and a one-line doc.

The parser (:class:`~pipeline.core.site.table.Table`) takes its key checks, its defaults and its
error messages from these declarations, and :mod:`pipeline.core.site.reference` renders them as
``docs/site-file.md``, so the reference page cannot drift from the code.

Adding a key is one line in the table's declaration (in the module that parses that table)::

    Key("spacing_std", NUM, 0.0, "m", "spread of the axle spacings", nonneg=True),

and reading it where the settings object is built (``t.get("spacing_std")``: the type, default,
sign, range and unit come from the declaration). A key read but not declared is a programming
error (:class:`SchemaError`), caught by the table's tests.
"""

from __future__ import annotations

import contextvars
import difflib
import re
from dataclasses import dataclass, field
from typing import Any

#: A TOML number: integer or float (booleans are refused separately)
NUM = (int, float)
#: The default of a required key
REQUIRED: Any = ...


class SchemaError(RuntimeError):
    """A parser read a key its table does not declare (a programming error, not a user's)."""


@dataclass(frozen=True)
class Key:
    """One key of a site-file table.

    Parameters
    ----------
    name : str
        The TOML key.
    kind : type or tuple of types
        The TOML types accepted (``int``, ``float`` via :data:`NUM`, ``str``, ``bool``,
        ``list``, ``dict``).
    default : object
        The value when the key is absent; :data:`REQUIRED` when it must be given; ``None`` for
        an optional key without a value of its own.
    unit : str
        The SI unit of a number (pint spelling: ``"m/s"``, ``"N*m^2"``); a value written as a
        string with a unit (``"20 km/h"``) is converted to it. ``""``: no unit.
    doc : str
        One line for the reference page.
    choices : tuple
        The values allowed (empty: any of the type).
    range : (float, float) or None
        Inclusive physical range, in ``unit``.
    positive, nonneg : bool
        The number must be > 0, or ≥ 0.
    when : tuple of str
        The variants of the table that take the key (device kinds, channel families); empty:
        all.
    requires : (str, str) or None
        ``(key, value)``: the key is allowed only where that other key has that value (a
        serial protocol's own keys).
    default_doc : str
        How a default computed when the file is read is described (the reference page).
    """

    name: str
    kind: type | tuple[type, ...]
    default: Any = REQUIRED
    unit: str = ""
    doc: str = ""
    choices: tuple = ()
    range: tuple[float, float] | None = None
    positive: bool = False
    nonneg: bool = False
    when: tuple[str, ...] = ()
    requires: tuple[str, str] | None = None
    default_doc: str = ""

    @property
    def kinds(self) -> tuple[type, ...]:
        return self.kind if isinstance(self.kind, tuple) else (self.kind,)

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def is_number(self) -> bool:
        return float in self.kinds or int in self.kinds and str not in self.kinds

    def unit_text(self) -> str:
        """The unit as written in messages and the reference (``N m²``)."""
        return unit_text(self.unit)


@dataclass(frozen=True)
class TableSpec:
    """One table of the site file.

    Parameters
    ----------
    name : str
        Its dotted TOML name (``"vehicles.axles"``; ``""`` for the top level).
    doc : str
        A paragraph for the reference page.
    keys : tuple of Key
        Its keys, in the order the reference lists them.
    array : bool
        An array of tables (``[[vehicles]]``).
    open : str
        Not empty: the table's keys are free names (``[import.columns]``, ``bus_options``);
        the text says what they name.
    variant : str
        The key whose value selects the variant (``kind`` of a device), for the listing of
        allowed keys.
    """

    name: str
    doc: str
    keys: tuple[Key, ...] = ()
    array: bool = False
    open: str = ""
    variant: str = ""
    _by_name: dict[str, Key] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for k in self.keys:
            if k.name in self._by_name:
                raise SchemaError(f"[{self.name}] declares {k.name!r} twice")
            self._by_name[k.name] = k

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def key(self, name: str) -> Key:
        """The declaration of ``name`` (:class:`SchemaError` when the table has none)."""
        try:
            return self._by_name[name]
        except KeyError:
            raise SchemaError(f"key {name!r} of [{self.name}] is read but not declared in its "
                              "schema (pipeline/core/site/schema.py)") from None

    def allowed(self, variant: str | None = None, raw: dict | None = None) -> list[str]:
        """The keys a table of this variant takes (every key when ``variant`` is None); with
        ``raw``, only those whose ``requires`` it meets (a serial protocol's own keys)."""
        return [k.name for k in self.keys
                if (variant is None or not k.when or variant in k.when)
                and (raw is None or k.requires is None or raw.get(k.requires[0]) == k.requires[1])]

    @property
    def header(self) -> str:
        """How TOML writes the table's header: ``[[vehicles.axles]]``, ``[zenoh]``."""
        if not self.name:
            return "top level"
        return f"[[{self.name}]]" if self.array else f"[{self.name}]"


#: Every table of the site file, by dotted name, in declaration order
SCHEMA: dict[str, TableSpec] = {}


def declare(name: str, doc: str, *keys: Key, array: bool = False, open: str = "",
            variant: str = "") -> TableSpec:
    """Declare (register) a table of the site file and return its :class:`TableSpec`."""
    spec = TableSpec(name, doc, tuple(keys), array, open, variant)
    if name in SCHEMA:
        raise SchemaError(f"table [{name}] declared twice")
    SCHEMA[name] = spec
    return spec


_INDEX = re.compile(r"\[\d+\]")


def spec_for(path: str) -> TableSpec | None:
    """The declaration of the table at a key path (``vehicles[0].axles[1]`` →
    ``vehicles.axles``), None for a table without one."""
    return SCHEMA.get(_INDEX.sub("", path))


# ---- messages -------------------------------------------------------------------------------

_KIND_NAMES = {int: "an integer", float: "a number", str: "a string", list: "an array",
               dict: "a table", bool: "a boolean"}
_SUPERSCRIPTS = {"^2": "²", "^3": "³", "^-1": "⁻¹", "**2": "²", "**3": "³"}


def kind_name(kinds: tuple[type, ...]) -> str:
    """``(int, float)`` → ``"a number"`` (an int where a float is allowed is a number)."""
    if float in kinds:
        kinds = tuple(k for k in kinds if k is not int)
    return " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)


def unit_text(unit: str) -> str:
    """A pint unit spelling as people write it: ``N*m^2`` → ``N m²``."""
    for a, b in _SUPERSCRIPTS.items():
        unit = unit.replace(a, b)
    return unit.replace("*", " ")


def unknown_key(name: str, allowed: list[str], header: str) -> str:
    """The reason for an unknown key: the closest allowed key and the table's keys."""
    close = difflib.get_close_matches(name, allowed, n=1, cutoff=0.7)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    listing = ", ".join(allowed) if allowed else "none"
    return f"unknown key{hint} (allowed in {header}: {listing})"


def unknown_choice(name: str, value: Any, choices: tuple) -> str:
    """The reason for a value not allowed: the closest allowed one and the allowed values."""
    listing = ", ".join(map(repr, choices))
    if not isinstance(value, str):
        return f"expected one of {listing}, got {value!r}"
    close = difflib.get_close_matches(value, [str(c) for c in choices], n=1, cutoff=0.7)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown {name} {value!r}{hint} (expected one of {listing})"


# ---- quantities written with their unit -----------------------------------------------------

#: Notes for the user collected while a site file is read (a quantity converted to SI)
_NOTES: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("site_notes",
                                                                         default=None)


class collect_notes:
    """``with collect_notes() as notes:`` -- the notes of the site file read inside."""

    def __enter__(self) -> list[str]:
        self._notes: list[str] = []
        self._token = _NOTES.set(self._notes)
        return self._notes

    def __exit__(self, *exc: object) -> None:
        _NOTES.reset(self._token)


def note(text: str) -> None:
    """Record a note for the user (dropped when nobody collects them)."""
    notes = _NOTES.get()
    if notes is not None:
        notes.append(text)


def quantity(text: str, unit: str) -> float | str:
    """``text`` (``"20 km/h"``) in ``unit`` (``"m/s"``), or the reason it is not one.

    Returns
    -------
    float or str
        The magnitude in ``unit``; a ``str`` is the reason the text is refused (not a
        quantity pint reads, or of another dimension: the conversion shown).
    """
    from pipeline.core.units import _registry  # pint is built only when a unit is written

    ureg = _registry()
    want = ureg.Quantity(1.0, unit)
    try:
        q = ureg.Quantity(text.strip())
    except Exception as exc:  # noqa: BLE001 - pint raises many types (undefined, syntax, ...)
        return f"not a quantity pint reads: {type(exc).__name__}"
    if not hasattr(q, "dimensionality") or isinstance(q.magnitude, str):
        return "not a quantity"
    if q.dimensionality != want.dimensionality:
        if q.dimensionless:
            return "no unit given"
        base = q.to_base_units()
        return (f"= {base.magnitude:.6g} {base.units:~P}, which is not convertible to "
                f"{unit_text(unit)} ({q.dimensionality} is not {want.dimensionality})")
    return float(q.to(unit).magnitude)
