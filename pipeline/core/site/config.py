"""Site configuration: one validated place (TOML read with tomllib).

Unknown keys, missing keys, wrong types and impossible values are errors that name the file, the
key path (``vehicles[0].axles[1].load``) and the reason. Units are SI throughout: m, N, kg/m, N m²,
N/m, N m/rad, s, m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.core.errors import ConfigError
from pipeline.core.event_limits import MAX_SPEED_MS
from pipeline.core.site.devices import DeviceSpec, parse_devices
from pipeline.core.site.identify import IdentifyOptions, parse_identify
from pipeline.core.site.imports import ImportSettings, parse_import
from pipeline.core.site.live_view import LiveViewSettings, parse_live_view
from pipeline.core.site.logs import LoggingSettings, parse_logging
from pipeline.core.site.schema import NUM, Key, collect_notes, declare
from pipeline.core.site.simulation import SimulationOptions, parse_simulation
from pipeline.core.site.table import (  # noqa: F401 - the limits are part of this face
    MAX_KEY_PARTS,
    MAX_SITE_BYTES,
    Table,
    numbers,
    read_text,
    read_toml,
)
from pipeline.core.site.transport import ZenohSettings, parse_zenoh
from pipeline.core.text import id_error

DETECTOR_FIRES = ("at_or_after", "nearest")
SPACING_STD = 0.05  # m: a tape or a weighing sheet's axle spacing, tyres not points


@dataclass(frozen=True)
class Axle:
    """One axle of a vehicle: its static load (N) and its offset behind the front axle (m)."""

    id: str
    load: float  # N, static axle load
    offset: float  # m behind the front axle


@dataclass(frozen=True)
class Vehicle:
    """A vehicle crossing the structure, front axle at x = 0 at ``entry_time``.

    Units: speed m/s, entry_time s, acceleration m/s², y and spacing_std m; lateral_factor η
    (dimensionless) is the share of the load carried by the modelled girder.
    """

    id: str
    speed: float  # m/s, declared
    entry_time: float  # s, front axle at x = 0
    lateral_factor: float  # η, share of the load carried by the modelled girder
    axles: tuple[Axle, ...]
    y: float | None = None  # m across the deck: the lane the vehicle used
    spacing_std: float = SPACING_STD  # m, standard uncertainty of each declared axle offset
    acceleration: float = 0.0  # m/s², a linear speed change (measured by axle hits, never declared)

    @property
    def total_load(self) -> float:
        """The sum of the axles' static loads, N."""
        return sum(a.load for a in self.axles)

    @property
    def length(self) -> float:
        """The rear axle's offset behind the front axle, m."""
        return max(a.offset for a in self.axles)

    def position(self, t):
        """The front axle's position: x = v (t − t₀) + ½ a (t − t₀)², held where a
        deceleration would stop the vehicle (it does not reverse).

        Parameters
        ----------
        t : float or numpy.ndarray
            Times, s.

        Returns
        -------
        float or numpy.ndarray
            x, m (negative before the entry).
        """
        tau = t - self.entry_time
        if self.acceleration == 0.0:
            return self.speed * tau
        a = self.acceleration
        if a < 0:
            tau = np.minimum(tau, self.speed / -a)
        return self.speed * tau + 0.5 * a * tau**2

    def time_at(self, x: float) -> float:
        """The time the front axle reaches a position.

        Parameters
        ----------
        x : float
            Position, m.

        Returns
        -------
        float
            Time, s; ``math.inf`` if a deceleration stops the vehicle before x.
        """
        if self.acceleration == 0.0:
            return self.entry_time + x / self.speed
        disc = self.speed**2 + 2.0 * self.acceleration * x
        if disc < 0:
            return math.inf
        return self.entry_time + 2.0 * x / (self.speed + math.sqrt(disc))


@dataclass(frozen=True)
class Pulse:
    """A force pulse (hammer, drop weight) at x (m), measured on the force channel
    ``channel`` (``F:<name>``, N)."""

    id: str
    x: float  # m
    channel: str  # e.g. "F:hammer"


@dataclass(frozen=True)
class AxleDetector:
    """An axle detector (pressure tube, piezo strip) at x (m; negative = before the bridge).

    id: the detector number as the axle events carry it (``data["detector"]``)."""

    id: str
    x: float
    fires: str = "at_or_after"  # "at_or_after" (a threshold trigger) | "nearest" sample


@dataclass(frozen=True)
class Segment:
    """A segment with its own EI (haunch, repair, known damage): x_start..x_end (m), EI (N m²)."""

    x_start: float
    x_end: float
    EI: float


@dataclass(frozen=True)
class Structure:
    """The beam model of the structure.

    Units: spans m, mass_per_length kg/m, EI_design N·m² (None: not given), width m (None:
    not given); damping_ratio ζ (dimensionless); elements_per_span is the FE mesh's density.
    """

    spans: tuple[float, ...]
    mass_per_length: float
    EI_design: float | None
    supports: tuple[Support, ...]
    damping_ratio: float = 0.02
    elements_per_span: int = 20
    segments: tuple[Segment, ...] = ()
    width: float | None = None  # m, the deck's width (for gauge lines across it)

    @property
    def length(self) -> float:
        """The total length, m."""
        return float(sum(self.spans))

    @property
    def span_ends(self) -> list[float]:
        """The supports' x along the spans, m: 0, then each span's end."""
        out = [0.0]
        for s in self.spans:
            out.append(out[-1] + s)
        return out


@dataclass(frozen=True)
class Support:
    """A support at x (m).

    k_v: vertical stiffness, N/m; ``None`` means rigid (deflection fixed to zero).
    k_r: rotational stiffness, N m/rad; ``None`` means free to rotate (a pin).
    """

    x: float
    k_v: float | None = None
    k_r: float | None = None


@dataclass(frozen=True)
class SensorSpec:
    """A sensor on the structure.

    quantity: ``"displacement"`` (m, positive downward) or ``"strain"`` (1, tension positive).
    z: for strain, distance below the neutral axis, m (bottom-flange gauges have z > 0).
    y: across the deck, m from one edge (0 ≤ y ≤ structure.width); None: not given.
    gain_std: relative standard uncertainty of the sensor's calibration (a gauge factor's
    tolerance, a laser's scale), 1; the same in every passage (pipeline/identification/calibration.py).
    """

    id: str
    x: float
    quantity: str = "displacement"
    z: float = 0.0
    y: float | None = None
    gain_std: float = 0.0

    @property
    def channel(self) -> str:
        """The sensor's channel name: ``w:<id>`` (displacement) or ``e:<id>`` (strain)."""
        return ("w:" if self.quantity == "displacement" else "e:") + self.id


@dataclass(frozen=True, kw_only=True)
class SiteConfig:
    """A validated site file (:func:`load_site`, :func:`parse_site`), SI units throughout.

    ``path`` is the file the text stands for (errors name it); ``text`` is that text as read;
    every other field is one section of the file.
    """

    path: str
    name: str
    structure: Structure
    sensors: tuple[SensorSpec, ...]
    vehicles: tuple[Vehicle, ...]
    pulses: tuple[Pulse, ...]
    identify: IdentifyOptions
    devices: tuple[DeviceSpec, ...] = ()
    axle_detectors: tuple[AxleDetector, ...] = ()
    zenoh: ZenohSettings | None = None  # None: no [zenoh] table (each command has its default)
    logging: LoggingSettings = field(default_factory=LoggingSettings)
    simulation: SimulationOptions = field(default_factory=SimulationOptions)
    text: str = ""
    imports: ImportSettings = field(default_factory=ImportSettings)  # [import]: CSV columns
    live_view: LiveViewSettings | None = None  # [live_view]: the Foxglove view (None: not given)
    #: what the reader tells the user: quantities written with a unit, read in SI
    notes: tuple[str, ...] = field(default=(), compare=False)

    def sensor(self, sensor_id: str) -> SensorSpec:
        """The sensor with this id.

        Raises
        ------
        ConfigError
            No sensor has this id.
        """
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise ConfigError(f"{self.path}: no sensor {sensor_id!r}")


def load_site(path: str | Path, where: str | None = None) -> SiteConfig:
    """Read and validate a site TOML file.

    Parameters
    ----------
    path : str or Path
        The file to read.
    where : str, optional
        The site file the text stands for (default ``path``): errors name it and the paths in it
        (dbc, eds, TLS files) resolve against its folder, so a copy of the user's file (``live``
        hands its child one in a temporary folder) reads like the file itself.

    Returns
    -------
    SiteConfig

    Raises
    ------
    ConfigError
        The file cannot be read, or a key is unknown, missing, of the wrong type or out of range.
    """
    return parse_site(read_text(path), where or str(path))


# Limits on a site file, checked before any work (a hostile or mistyped file must not take the
# machine): its size and the dots in one key (table.py), and physical ranges (SI).
MAX_SPANS = 200
SPAN_RANGE_M = (0.5, 2000.0)
MAX_ELEMENTS_PER_SPAN = 500
MAX_ELEMENTS = 5000
MASS_RANGE = (1.0, 1.0e7)  # kg/m
EI_RANGE = (1.0e3, 1.0e16)  # N m²
AXLE_LOAD_RANGE = (1.0, 1.0e7)  # N: a hand cart to 1000 t on one axle
SPEED_RANGE = (0.01, MAX_SPEED_MS)  # m/s; the upper bound is a measured vehicle event's
TIME_RANGE_S = 1.0e6  # |entry_time| (s from the record start): 11 days
LATERAL_RANGE = (1e-3, 10.0)  # η
#: A road vehicle faster than this (m/s, 180 km/h) is a speed written in km/h, unless the site
#: file says so with the unit ("72 m/s").
ROAD_SPEED_MS = 50.0
WIDTH_RANGE_M = (0.1, 200.0)
# Counts of tables: 100 000 sensors fit in 3.4 MB of site file and made `simulate` run out of
# 2 GiB (one response array per sensor); a monitored bridge has tens of sensors, a few hundred
# at most.
MAX_SENSORS = 1000  # sensors, and pulses
MAX_VEHICLES = 1000
MAX_AXLES = 64  # per vehicle

# ---- the schema of the tables read here ------------------------------------------------------

TOP = declare(
    "", "The site file's top-level tables; `[site]`, `[structure]` and at least one "
    "`[[sensors]]` are required, the rest optional.",
    Key("site", dict, doc="the site's name"),
    Key("structure", dict, doc="the beam model: spans, mass, supports"),
    Key("sensors", list, doc="the sensors on the structure ([[sensors]]), at most 1000"),
    Key("vehicles", list, [], doc="declared vehicle passages ([[vehicles]]), at most 1000"),
    Key("pulses", list, [], doc="force pulses: hammer, drop weight ([[pulses]]), at most 1000"),
    Key("axle_detectors", list, [], doc="pressure tubes, piezo strips ([[axle_detectors]])"),
    Key("identify", dict, {}, doc="what to identify and the window rules"),
    Key("devices", list, [], doc="acquisition devices ([[devices]])"),
    Key("zenoh", dict, None, doc="the Zenoh transport (none: each command's default)"),
    Key("logging", dict, {}, doc="the MCAP logs"),
    Key("simulation", dict, {}, doc="how the simulator runs a test on the site"),
    Key("import", dict, {}, doc="how a DAQ export's columns map to channels"),
    Key("live_view", dict, None, doc="the Foxglove live view (none: the command's default)"),
)
SITE = declare(
    "site", "The site.",
    Key("name", str, doc="key-safe name (printable, no / * $ ? # or spaces), used in topics "
        "and log names"),
)
STRUCTURE = declare(
    "structure", "The beam model of the bridge (one girder): a continuous beam over its spans.",
    Key("spans", list, unit="m", range=SPAN_RANGE_M, positive=True,
        doc=f"span lengths, 1 to {MAX_SPANS}"),
    Key("mass_per_length", NUM, unit="kg/m", range=MASS_RANGE, positive=True,
        doc="mass per unit length"),
    Key("EI_design", NUM, None, "N*m^2", range=EI_RANGE, positive=True,
        doc="design flexural stiffness (the reference of warnings and the model's ratios)"),
    Key("damping_ratio", NUM, 0.02, nonneg=True, doc="modal damping ratio, < 1"),
    Key("elements_per_span", int, 20, positive=True,
        doc=f"finite elements per span (≤ {MAX_ELEMENTS_PER_SPAN}, ≤ {MAX_ELEMENTS} in all)"),
    Key("width", NUM, None, "m", range=WIDTH_RANGE_M, positive=True,
        doc="deck width (needed by any position y across the deck)"),
    Key("supports", list, [], default_doc="a pin at every span end",
        doc="one support per span end ([[structure.supports]])"),
    Key("segments", list, [], doc="segments with their own EI ([[structure.segments]])"),
)
SUPPORT = declare(
    "structure.supports", "A support at a span end; all or none of the span ends are given.",
    Key("x", NUM, unit="m", doc="position; must be the span end's"),
    Key("kind", str, "pin", choices=("pin", "spring"),
        doc="`pin`: rigid vertically; `spring`: vertical spring k_v"),
    Key("k_v", NUM, None, "N/m", positive=True, doc="vertical stiffness (kind = 'spring' only)"),
    Key("k_r", NUM, None, "N*m/rad", positive=True,
        doc="rotational stiffness (none: free to rotate)"),
    array=True,
)
SEGMENT = declare(
    "structure.segments", "A segment with its own EI (haunch, repair, known damage).",
    Key("x_start", NUM, unit="m", doc="start, 0 ≤ x_start < x_end"),
    Key("x_end", NUM, unit="m", doc="end, ≤ the structure's length"),
    Key("EI", NUM, unit="N*m^2", range=EI_RANGE, positive=True, doc="flexural stiffness"),
    array=True,
)
SENSOR = declare(
    "sensors", "A sensor on the structure; its channel is `w:<id>` (displacement) or "
    "`e:<id>` (strain).",
    Key("id", str, doc="unique id (shared name space with vehicles, axles, pulses)"),
    Key("x", NUM, unit="m", doc="position along the structure, 0 … length"),
    Key("quantity", str, "displacement", choices=("displacement", "strain"),
        doc="displacement (m, positive downward) or strain (1, tension positive)"),
    Key("z", NUM, None, "m", default_doc="0 (a strain gauge needs z ≠ 0)",
        doc="strain: distance below the neutral axis"),
    Key("y", NUM, None, "m", doc="across the deck, 0 … structure.width"),
    Key("gain_std", NUM, 0.0, nonneg=True,
        doc="relative standard uncertainty of the calibration, < 0.5 (0.01 = 1 %)"),
    array=True,
)
VEHICLE = declare(
    "vehicles", "A declared vehicle passage (the loads the identification integrates).",
    Key("id", str, doc="unique id"),
    Key("speed", NUM, unit="m/s", range=SPEED_RANGE, positive=True,
        doc=f"declared speed; above {ROAD_SPEED_MS:g} m/s only written with its unit "
        "(\"72 m/s\")"),
    Key("entry_time", NUM, unit="s", range=(-TIME_RANGE_S, TIME_RANGE_S),
        doc="time the front axle is at x = 0, from the record start"),
    Key("lateral_factor", NUM, 1.0, range=LATERAL_RANGE, positive=True,
        doc="η, the share of the load carried by the modelled girder"),
    Key("y", NUM, None, "m", doc="the lane: position across the deck"),
    Key("axles", list, doc="the axles ([[vehicles.axles]]), 1 to 64"),
    Key("spacing_std", NUM, SPACING_STD, "m", range=(0.0, 5.0), nonneg=True,
        doc="standard uncertainty of each declared axle offset (a tape, a weighing sheet); "
        "axle hits within it win"),
    array=True,
)
AXLE = declare(
    "vehicles.axles", "An axle of a vehicle.",
    Key("id", str, doc="unique id"),
    Key("load", NUM, unit="N", range=AXLE_LOAD_RANGE, positive=True, doc="static axle load"),
    Key("offset", NUM, 0.0, "m", range=(0.0, SPAN_RANGE_M[1]), nonneg=True,
        doc="distance behind the front axle"),
    array=True,
)
PULSE = declare(
    "pulses", "A force pulse (hammer, drop weight) measured on a force channel.",
    Key("id", str, doc="unique id"),
    Key("x", NUM, unit="m", doc="where it acts, 0 … length"),
    Key("channel", str, None, default_doc="`F:<id>`", doc="its force channel, `F:<name>`"),
    array=True,
)
AXLE_DETECTOR = declare(
    "axle_detectors", "An axle detector (pressure tube, piezo strip).",
    Key("id", (str, int), doc="the detector number as the axle events carry it"),
    Key("x", NUM, unit="m", doc="position (negative: before the bridge), ≤ the bridge end"),
    Key("fires", str, DETECTOR_FIRES[0], choices=DETECTOR_FIRES,
        doc="the sample a hit is stamped on: the first at or after the axle (a threshold "
        "trigger), or the nearest"),
    array=True,
)


def parse_site(text: str, where: str = "<site config>", *, check_files: bool = True) -> SiteConfig:
    """Validate a site TOML text, every section of it.

    Parameters
    ----------
    text : str
        The TOML text.
    where : str
        The file the text stands for: errors name it, and ``SiteConfig.path`` holds it.
    check_files : bool
        Require the files the site names (DBC, TLS, passwords) to exist; off for a site file
        stored in a log, which is read back on machines that do not hold them.

    Returns
    -------
    SiteConfig
        With ``notes``: the quantities written with a unit and read in SI.

    Raises
    ------
    ConfigError
        The text is not TOML, or a key is unknown, missing, of the wrong type or out of range.
    """
    raw = read_toml(text, where)
    with collect_notes() as notes:
        site = _parse(raw, text, where, check_files)
    return replace(site, notes=tuple(notes))


def _parse(raw: dict, text: str, where: str, check_files: bool) -> SiteConfig:
    top = Table(raw, where, "")
    name = _site_name(top, where)
    structure = _structure(top, where)
    ends = structure.span_ends
    ids = _Ids()
    sensors = _sensors(top, ends, ids, structure.width)
    vehicles = _vehicles(top, ids, structure.width)
    pulses = _pulses(top, ends, ids)
    ident = parse_identify(raw, top, where, len(ends))
    detectors = _axle_detectors(top, ends)
    # Every other section, validated now whichever command reads the file (a typo in [zenoh]
    # is reported by `identify` too), into typed settings.
    devices = tuple(parse_devices(top.get("devices", list, []), where, check_files=check_files))
    zenoh = (parse_zenoh(top.get("zenoh", dict), where, check_files=check_files,
                         endpoints_required=False) if "zenoh" in raw else None)
    logging = parse_logging(top.get("logging", dict, {}), where)
    simulation = parse_simulation(top.get("simulation", dict, {}), where)
    imports = parse_import(top.get("import", dict, {}), where)
    live_view = (parse_live_view(top.get("live_view", dict), where)
                 if "live_view" in raw else None)
    top.done()
    return SiteConfig(path=where, name=name, structure=structure, sensors=sensors,
                      vehicles=vehicles, pulses=pulses, identify=ident, devices=devices,
                      axle_detectors=detectors, zenoh=zenoh, logging=logging,
                      simulation=simulation, text=text, imports=imports, live_view=live_view)


class _Ids:
    """Ids of sensors, vehicles, axles and pulses share one name space: each is unique and key-safe."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def claim(self, t: Table, ident: str) -> None:
        if ident in self.seen:
            t.fail(t.key("id"), f"duplicate id {ident!r}")
        if not ident or any(c in ident for c in ":/*$?# "):
            t.fail(t.key("id"), f"must be non-empty without : / * $ ? # or spaces, got {ident!r}")
        if why := id_error(ident):
            t.fail(t.key("id"), why)
        self.seen.add(ident)


def _at_most(t: Table, name: str, limit: int, required: bool = False) -> list[Table]:
    """The array of tables ``name``, refused (naming the key) when it has more than ``limit``."""
    tables = t.list_of_tables(name, required=required)
    if len(tables) > limit:
        t.fail(t.key(name), f"{len(tables)} tables; at most {limit}")
    return tables


def _site_name(top: Table, where: str) -> str:
    site = Table(top.get("site", dict), where, "site")
    name = site.get("name")
    if not name or any(c in name for c in "/*$?# ") or not name.isprintable():
        site.fail("site.name", f"must be a non-empty key-safe name (printable, no / * $ ? # or "
                  f"spaces), got {name!r}")
    if why := id_error(name):
        site.fail("site.name", why)
    site.done()
    return name


def _structure(top: Table, where: str) -> Structure:
    st = Table(top.get("structure", dict), where, "structure")
    spans = numbers(st, "spans", positive=True)
    if not spans:
        st.fail("structure.spans", "needs at least one span")
    if len(spans) > MAX_SPANS:
        st.fail("structure.spans", f"{len(spans)} spans; at most {MAX_SPANS}")
    mass = st.get("mass_per_length")
    EI_design = st.get("EI_design")
    damping = st.get("damping_ratio")
    if damping >= 1:
        st.fail("structure.damping_ratio", f"must be < 1 (a fraction of critical), got {damping}")
    eps = st.get("elements_per_span")
    if eps > MAX_ELEMENTS_PER_SPAN or eps * len(spans) > MAX_ELEMENTS:
        st.fail("structure.elements_per_span", f"{eps} per span × {len(spans)} spans; at most "
                f"{MAX_ELEMENTS_PER_SPAN} per span and {MAX_ELEMENTS} in all")
    ends = [0.0]
    for s in spans:
        ends.append(ends[-1] + s)
    supports = []
    sup_tables = st.list_of_tables("supports")
    if sup_tables and len(sup_tables) != len(ends):
        st.fail("structure.supports", f"{len(spans)} spans need {len(ends)} supports (one per "
                f"span end), got {len(sup_tables)}")
    for i, t in enumerate(sup_tables):
        x = t.get("x")
        if abs(x - ends[i]) > 1e-6 * max(1.0, ends[-1]):
            if any(abs(x - e) < 1e-9 for j, e in enumerate(ends) if j != i) or (
                    i > 0 and abs(x - supports[-1].x) < 1e-9):
                t.fail(t.key("x"), f"two supports at x = {x} m")
            t.fail(t.key("x"), f"support {i} must sit at span end x = {ends[i]} m, got {x} m")
        kind = t.get("kind")
        k_v = t.get("k_v")
        if kind == "spring" and k_v is None:
            t.fail(t.key("k_v"), "a 'spring' support needs k_v (N/m)")
        if kind == "pin" and k_v is not None:
            t.fail(t.key("k_v"), "a 'pin' support is rigid; use kind = 'spring' to give k_v")
        k_r = t.get("k_r")
        t.done()
        supports.append(Support(x=float(ends[i]), k_v=k_v, k_r=k_r))
    if not supports:
        supports = [Support(x=float(x)) for x in ends]
    width = st.get("width")
    segments = []
    for t in st.list_of_tables("segments"):
        a = t.get("x_start")
        b = t.get("x_end")
        if not (0 <= a < b <= ends[-1]):
            t.fail(t.key("x_end"), f"segment must satisfy 0 ≤ x_start < x_end ≤ {ends[-1]} m, "
                   f"got [{a}, {b}]")
        seg_EI = t.get("EI")
        segments.append(Segment(x_start=a, x_end=b, EI=seg_EI))
        t.done()
    st.done()
    return Structure(spans=spans, mass_per_length=mass, EI_design=EI_design,
                     supports=tuple(supports), damping_ratio=damping, elements_per_span=eps,
                     segments=tuple(segments), width=width)


def _sensors(top: Table, ends: list[float], ids: _Ids,
             width: float | None) -> tuple[SensorSpec, ...]:
    sensors = []
    for t in _at_most(top, "sensors", MAX_SENSORS, required=True):
        sid = t.get("id")
        ids.claim(t, sid)
        x = t.get("x")
        if not 0 <= x <= ends[-1]:
            t.fail(t.key("x"), f"sensor outside the structure [0, {ends[-1]}] m: x = {x} m")
        q = t.get("quantity")
        z = t.get("z")
        if q == "strain" and (z is None or z == 0):
            t.fail(t.key("z"), "a strain gauge needs z ≠ 0 (m below the neutral axis)")
        y = _across(t, width)
        gain_std = t.get("gain_std")
        if gain_std >= 0.5:
            t.fail(t.key("gain_std"), f"a relative calibration uncertainty below 0.5 (e.g. 0.01 "
                                      f"for 1 %), got {gain_std}")
        t.done()
        sensors.append(SensorSpec(id=sid, x=x, quantity=q, z=z or 0.0, y=y, gain_std=gain_std))
    return tuple(sensors)


def _across(t: Table, width: float | None) -> float | None:
    """The optional ``y`` of a table: its position across the deck (m, 0 … width)."""
    y = t.get("y")
    if y is not None and width is None:
        t.fail(t.key("y"), "a position across the deck needs structure.width (m)")
    if y is not None and not 0 <= y <= width:
        t.fail(t.key("y"), f"outside the deck's width [0, {width}] m: y = {y} m")
    return y


def _vehicles(top: Table, ids: _Ids, width: float | None) -> tuple[Vehicle, ...]:
    vehicles = []
    for t in _at_most(top, "vehicles", MAX_VEHICLES):
        vid = t.get("id")
        ids.claim(t, vid)
        _plain_speed(t)
        speed = t.get("speed")
        entry = t.get("entry_time")
        eta = t.get("lateral_factor")
        y = _across(t, width)
        spacing_std = t.get("spacing_std")
        axles = []
        for a in _at_most(t, "axles", MAX_AXLES, required=True):
            aid = a.get("id")
            ids.claim(a, aid)
            load = a.get("load")
            off = a.get("offset")
            a.done()
            axles.append(Axle(id=aid, load=load, offset=off))
        if not axles:
            t.fail(t.key("axles"), "a vehicle needs at least one axle")
        t.done()
        vehicles.append(Vehicle(id=vid, speed=speed, entry_time=entry, lateral_factor=eta,
                                axles=tuple(axles), y=y, spacing_std=spacing_std))
    return tuple(vehicles)


def _plain_speed(t: Table) -> None:
    """A plain number above :data:`ROAD_SPEED_MS` is a speed in km/h: say how to write it."""
    speed = t.raw.get("speed")
    if isinstance(speed, NUM) and not isinstance(speed, bool) and ROAD_SPEED_MS < speed < 1e4:
        t.fail(t.key("speed"), f"{speed:g} m/s ({speed * 3.6:.0f} km/h) is implausible for a "
               f"road vehicle; that looks like km/h: write \"{speed:g} km/h\" or "
               f"{speed / 3.6:.1f} (m/s); a vehicle truly that fast is written with its unit, "
               f"\"{speed:g} m/s\"")


def _pulses(top: Table, ends: list[float], ids: _Ids) -> tuple[Pulse, ...]:
    pulses = []
    for t in _at_most(top, "pulses", MAX_SENSORS):
        pid = t.get("id")
        ids.claim(t, pid)
        x = t.get("x")
        if not 0 <= x <= ends[-1]:
            t.fail(t.key("x"), f"pulse outside the structure [0, {ends[-1]}] m: x = {x} m")
        ch = t.get("channel", str, f"F:{pid}")
        if not ch.startswith("F:"):
            t.fail(t.key("channel"), f"a pulse's channel is a force channel 'F:<id>', got {ch!r}")
        if why := id_error(ch):
            t.fail(t.key("channel"), why)
        t.done()
        pulses.append(Pulse(id=pid, x=x, channel=ch))
    return tuple(pulses)


def _axle_detectors(top: Table, ends: list[float]) -> tuple[AxleDetector, ...]:
    detectors = []
    for t in top.list_of_tables("axle_detectors"):
        det_id = t.get("id")
        if why := id_error(str(det_id)):
            t.fail(t.key("id"), why)
        x = t.get("x")
        if x > ends[-1]:
            t.fail(t.key("x"), f"an axle detector must lie before the bridge end ({ends[-1]} m)")
        fires = t.get("fires")
        t.done()
        detectors.append(AxleDetector(id=str(det_id), x=x, fires=fires))
    if len({d.id for d in detectors}) != len(detectors):
        top.fail("axle_detectors", "duplicate detector id")
    return tuple(detectors)
