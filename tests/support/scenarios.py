"""Small simulated scenarios with an undeclared effect, shared by the tests, the before/after
table and the benchmark.

Each scenario builds the site the engineer *declares* (a plain pinned beam at its design EI,
declared trucks) and a *true* site/simulation that carries one effect the declared site does not
mention. ``simulate(name, seed)`` returns both plus the record. Kept cheap: one or two spans,
three or four sensors, 100 Hz, the modes the simulator keeps below 20 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline.core.site.config import SiteConfig, Vehicle, parse_site
from pipeline.sim.scenario import Recording, SensorErrors, SimulationOptions, simulate_site
from pipeline.sim.tracks import braking_position

EI_TRUE = 1.2e10  # N m²
SPAN = 24.0  # m
MASS = 6000.0  # kg/m
NOISE = 5.0e-5  # m, displacement noise std
RATE = 100.0  # Hz


def _value(v) -> str:
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def site_toml(spans=(SPAN,), sensors=(6.0, 12.0, 18.0), vehicles=None, EI=EI_TRUE,
              elements_per_span=16, supports=None, segments=()) -> str:
    """A site TOML text: pinned supports unless given; vehicles as (id, speed, entry, eta,
    [(load, offset), ...])."""
    if vehicles is None:
        vehicles = [("T", 15.0, 1.0, 1.0, [(1.5e5, 0.0), (2.5e5, 4.5)])]
    out = ['[site]', 'name = "loop-test"', '[structure]',
           f"spans = {_value([float(s) for s in spans])}", f"mass_per_length = {MASS!r}",
           f"EI_design = {float(EI)!r}", "damping_ratio = 0.02",
           f"elements_per_span = {elements_per_span}"]
    for s in supports or ():
        out += ["[[structure.supports]]"] + [f"{k} = {_value(v)}" for k, v in s.items()]
    for a, b, e in segments:
        out += ["[[structure.segments]]", f"x_start = {a!r}", f"x_end = {b!r}", f"EI = {e!r}"]
    for i, x in enumerate(sensors):
        out += ["[[sensors]]", f'id = "s{i + 1}"', f"x = {float(x)!r}"]
    for vid, speed, entry, eta, axles in vehicles:
        out += ["[[vehicles]]", f'id = "{vid}"', f"speed = {float(speed)!r}",
                f"entry_time = {float(entry)!r}", f"lateral_factor = {float(eta)!r}"]
        for j, (load, off) in enumerate(axles):
            out += ["[[vehicles.axles]]", f'id = "{vid}a{j + 1}"', f"load = {float(load)!r}",
                    f"offset = {float(off)!r}"]
    return "\n".join(out) + "\n"


@dataclass(frozen=True)
class Scenario:
    """A declared site, the record simulated from the true site, and what was injected."""

    name: str
    declared: SiteConfig
    record: Recording
    EI_true: float
    injected: str  # the library effect name expected, "" for clean, "out-of-library"


def _opts(seed: int, **kw) -> SimulationOptions:
    kw.setdefault("noise_std", NOISE)
    return SimulationOptions(EI=EI_TRUE, rate_hz=RATE, pre=5.0, seed=seed, **kw)


def simulate(name: str, seed: int) -> Scenario:
    """One scenario by name (see :data:`SCENARIOS`), reproducible from the seed."""
    rng = np.random.default_rng(10_000 + seed)
    declared = parse_site(site_toml(), f"<{name} declared>")
    true = declared
    opts = _opts(seed)
    kw: dict = {}
    injected = name
    if name == "clean":
        injected = ""
    elif name == "baseline_drift":
        errs = {f"s{i + 1}": SensorErrors(drift=float(rng.choice([-1, 1]) * rng.uniform(1.5e-5,
                                                                                   3e-5)))
                for i in range(3)}
        opts = _opts(seed, sensor_errors={k: replace(e, noise_std=NOISE) for k, e in
                                          errs.items()})
    elif name == "support_springs":
        k = float(rng.uniform(0.8, 1.5) * 48 * EI_TRUE / SPAN**3 * 2.0)
        true = parse_site(site_toml(supports=[
            {"x": 0.0, "kind": "spring", "k_v": k}, {"x": SPAN, "kind": "spring", "k_v": k}]),
            "<true>")
    elif name == "rotational_restraint":
        kr = float(rng.uniform(0.5, 1.0) * EI_TRUE / SPAN)
        true = parse_site(site_toml(supports=[
            {"x": 0.0, "kind": "pin", "k_r": kr}, {"x": SPAN, "kind": "pin", "k_r": kr}]),
            "<true>")
    elif name == "clamped_ends":
        # Built into the abutments: k_r far beyond what the data resolve (k_r·L/EI ≫ 100),
        # so a fitted k_r runs to where σ ≫ k_r and the clamped-end model must take over.
        kr = float(rng.uniform(2e3, 2e4) * EI_TRUE / SPAN)
        true = parse_site(site_toml(supports=[
            {"x": 0.0, "kind": "pin", "k_r": kr}, {"x": SPAN, "kind": "pin", "k_r": kr}]),
            "<true>")
    elif name == "load_distribution":
        # A gauge line of three sensors across the deck at midspan (and one at 6 m): each
        # line sensor carries its own share of the lorry (mean 1 over the line).
        declared = parse_site(site_toml(sensors=(6.0, 12.0, 12.0, 12.0)), "<declared>")
        true = declared
        d = rng.uniform(0.7, 1.3, 3)
        d /= np.exp(np.mean(np.log(d)))
        opts = _opts(seed, sensor_errors={f"s{i + 2}": SensorErrors(noise_std=NOISE,
                                                                    gain=float(d[i]))
                                          for i in range(3)})
    elif name == "stiffness_loss":
        xc = float(rng.uniform(8.0, 16.0))
        true = parse_site(site_toml(segments=[(xc - 1.0, xc + 1.0, 0.4 * EI_TRUE)]), "<true>")
    elif name == "speed_profile":
        v = declared.vehicles[0]
        decel = float(rng.uniform(1.5, 2.5))
        kw["positions"] = {v.id: lambda t, v=v, d=decel: braking_position(
            t, v, v.entry_time, d, 2.0)}
    elif name == "lateral_factor":
        vehs = [("T", 15.0, 1.0, 1.0, [(1.5e5, 0.0), (2.5e5, 4.5)]),
                ("U", 15.0, 5.0, 1.0, [(1.5e5, 0.0), (2.5e5, 4.5)])]
        declared = parse_site(site_toml(vehicles=vehs), "<declared>")
        eta = float(rng.uniform(0.55, 0.75))
        true = declared
        kw["vehicles"] = [declared.vehicles[0], replace(declared.vehicles[1],
                                                        lateral_factor=eta)]
    elif name == "time_lag":
        lag = float(rng.choice([-1, 1]) * rng.uniform(0.04, 0.08))
        opts = _opts(seed, sensor_errors={"s2": SensorErrors(noise_std=NOISE, lag=lag)})
    elif name == "other_traffic":
        v = declared.vehicles[0]
        speed = float(rng.uniform(10.0, 20.0))  # drawn in this order: the scenarios' seeds
        entry = float(v.entry_time + rng.uniform(0.8, 2.5))
        load = float(rng.uniform(0.8e5, 1.2e5))
        extra = Vehicle(id="X", speed=speed, entry_time=entry, lateral_factor=1.0,
                        axles=(replace(v.axles[0], id="Xa1", load=load),))
        kw["vehicles"] = [v, extra]
    else:
        raise KeyError(f"unknown scenario {name!r}")
    rec = simulate_site(true, opts, **kw)
    return Scenario(name, declared, rec, EI_TRUE, injected)


SCENARIOS = ("baseline_drift", "support_springs", "rotational_restraint", "stiffness_loss",
             "speed_profile", "lateral_factor", "time_lag", "other_traffic")

__all__ = ["EI_TRUE", "SCENARIOS", "Scenario", "simulate", "site_toml"]


def simulate_gain_step(seed: int, step: float = 0.12, sensor: str = "s2") -> Scenario:
    """Out of the library: the gain of one sensor jumps by ``step`` (relative) when the truck
    is at midspan — a loose clamp, a sensor that slipped. Built from the simulator's true
    response plus white noise added here, so the step sits exactly where it is said to."""
    declared = parse_site(site_toml(), "<gain-step declared>")
    rec = simulate_site(declared, _opts(seed, noise_std=0.0))
    rng = np.random.default_rng(20_000 + seed)
    v = declared.vehicles[0]
    t_mid = v.entry_time + 0.5 * SPAN / v.speed
    channels = {}
    for s in declared.sensors:
        r = rec.response.values[s.id]
        if s.id == sensor:
            r = r * np.where(rec.t >= t_mid, 1.0 + step, 1.0)
        channels[f"w:{s.id}"] = r + NOISE * rng.standard_normal(len(rec.t))
    return Scenario("gain_step", declared, replace(rec, channels=channels), EI_TRUE,
                    "out-of-library")


def simulate_weight_series(seed: int, weights=(0.5, 0.75, 1.0, 1.25, 1.5),
                           stiffening: float = 0.0) -> list[tuple[float, Scenario]]:
    """Passages of trucks of different weights (× the standard truck). With stiffening > 0 the
    bearings are elastic with k_v = k₀ (1 + stiffening · weight): the bridge is then non-linear
    across passages (out of any linear library). Returns (weight, scenario) pairs."""
    out = []
    for j, wgt in enumerate(weights):
        axles = [(1.5e5 * wgt, 0.0), (2.5e5 * wgt, 4.5)]
        veh = [("T", 15.0, 1.0, 1.0, axles)]
        declared = parse_site(site_toml(vehicles=veh), "<weight declared>")
        true = declared
        if stiffening:
            k = 2.0 * 48 * EI_TRUE / SPAN**3 * (1.0 + stiffening * wgt)
            true = parse_site(site_toml(vehicles=veh, supports=[
                {"x": 0.0, "kind": "spring", "k_v": k},
                {"x": SPAN, "kind": "spring", "k_v": k}]), "<weight true>")
        rec = simulate_site(true, _opts(100 * seed + j))
        out.append((wgt, Scenario("weight", declared, rec, EI_TRUE, "")))
    return out


def simulate_temperature_series(n: int, seed: int, alpha: float = -0.004,
                                T_ref: float = 20.0) -> list[tuple[float, float, Scenario]]:
    """n passages spread over one day; air temperature follows a daily cycle
    T = 15 + 8 sin(2π (h − 9)/24) °C and EI = EI_TRUE (1 + alpha (T − T_ref)).
    Returns (hour, temperature, scenario) triples; each scenario's EI_true is its own EI."""
    rng = np.random.default_rng(30_000 + seed)
    hours = np.sort(rng.uniform(0.0, 24.0, n))
    declared = parse_site(site_toml(), "<temperature declared>")
    out = []
    for j, h in enumerate(hours):
        T = 15.0 + 8.0 * np.sin(2 * np.pi * (h - 9.0) / 24.0) + 0.3 * rng.standard_normal()
        EI = EI_TRUE * (1.0 + alpha * (T - T_ref))
        rec = simulate_site(declared, replace(_opts(1000 * seed + j), EI=EI))
        out.append((float(h), float(T), Scenario("temperature", declared, rec, EI, "")))
    return out
