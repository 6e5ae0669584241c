"""The ``[simulation]`` table: how the simulator runs a test on the site (SI units)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.core.site.table import NUM, Table


@dataclass(frozen=True)
class SensorErrors:
    """Sensor model: reading = gain·r(t − lag) + offset + drift·t + noise.

    noise_std in the channel's unit; offset in the unit; drift in unit/s; lag in s.
    noise_corr_time (s) > 0 makes the noise coloured (AR(1) with that correlation time).
    """

    noise_std: float = 0.0
    offset: float = 0.0
    drift: float = 0.0
    gain: float = 1.0
    lag: float = 0.0
    noise_corr_time: float = 0.0


@dataclass(frozen=True)
class SimulationOptions:
    """How to simulate a test (the ``[simulation]`` table of a site file; SI units)."""

    EI: float | None = None  # true EI, N m²; default the design EI
    rate_hz: float = 200.0
    pre: float = 5.0  # s of quiet data before the first load
    tail: float | None = None  # s after the last load leaves; default 12 fundamental periods
    damping_ratio: float | None = None  # default the structure's
    noise_std: float = 0.0  # m (displacement), also used for strain scaled by strain_noise_std
    strain_noise_std: float = 0.0  # strain (1)
    force_noise_std: float = 0.0  # N
    load_rel_std: float = 0.0  # random dynamic axle load, relative std
    measure_axle_loads: bool = False  # write F:<axle> channels (instrumented truck, WIM)
    measure_positions: bool = False  # write x:<vehicle> channels
    pulse_peak: float = 20000.0  # N, half-sine hammer/drop-weight pulse
    pulse_duration: float = 0.02  # s
    pulse_time: float = 1.0  # s after `pre`
    seed: int = 0
    passages: int = 1  # repeat the site's vehicles this many times ...
    interval: float = 60.0  # ... this many s apart (streaming demo and simulate)
    pace: float | None = None  # simulated devices: × real time (None: as fast as possible)
    sensor_errors: dict = field(default_factory=dict)  # sensor id -> SensorErrors


def parse_simulation(table: dict, where: str) -> SimulationOptions:
    """Validate a ``[simulation]`` table."""
    t = Table(table, where, "simulation")
    opts = SimulationOptions(
        EI=t.get("EI", NUM, None, positive=True),
        rate_hz=t.get("rate_hz", NUM, 200.0, positive=True),
        pre=t.get("pre", NUM, 5.0, positive=True),
        tail=t.get("tail", NUM, None, positive=True),
        damping_ratio=t.get("damping_ratio", NUM, None, nonneg=True),
        noise_std=t.get("noise_std", NUM, 0.0, nonneg=True),
        strain_noise_std=t.get("strain_noise_std", NUM, 0.0, nonneg=True),
        force_noise_std=t.get("force_noise_std", NUM, 0.0, nonneg=True),
        load_rel_std=t.get("load_rel_std", NUM, 0.0, nonneg=True),
        measure_axle_loads=t.get("measure_axle_loads", bool, False),
        measure_positions=t.get("measure_positions", bool, False),
        pulse_peak=t.get("pulse_peak", NUM, 20000.0, positive=True),
        pulse_duration=t.get("pulse_duration", NUM, 0.02, positive=True),
        pulse_time=t.get("pulse_time", NUM, 1.0, nonneg=True),
        seed=t.get("seed", int, 0),
        passages=t.get("passages", int, 1, positive=True),
        interval=t.get("interval", NUM, 60.0, positive=True),
        pace=t.get("pace", NUM, None, positive=True),
    )
    t.done()
    return opts
