"""The ``[simulation]`` table: how the simulator runs a test on the site (SI units)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table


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


SIMULATION = declare(
    "simulation", "How the simulator (`bridgeid simulate`, `demo`, `soak`) runs a test on the "
    "site.",
    Key("EI", NUM, None, "N*m^2", positive=True, default_doc="structure.EI_design",
        doc="true flexural stiffness"),
    Key("rate_hz", NUM, 200.0, "Hz", positive=True, doc="sample rate"),
    Key("pre", NUM, 5.0, "s", positive=True, doc="quiet data before the first load"),
    Key("tail", NUM, None, "s", positive=True, default_doc="12 fundamental periods",
        doc="data after the last load leaves"),
    Key("damping_ratio", NUM, None, nonneg=True, default_doc="structure.damping_ratio",
        doc="modal damping ratio"),
    Key("noise_std", NUM, 0.0, "m", nonneg=True, doc="displacement noise, standard deviation"),
    Key("strain_noise_std", NUM, 0.0, nonneg=True, doc="strain noise, standard deviation (1)"),
    Key("force_noise_std", NUM, 0.0, "N", nonneg=True, doc="force noise, standard deviation"),
    Key("load_rel_std", NUM, 0.0, nonneg=True, doc="random dynamic axle load, relative std"),
    Key("measure_axle_loads", bool, False,
        doc="write F:<axle> channels (instrumented truck, WIM)"),
    Key("measure_positions", bool, False, doc="write x:<vehicle> channels"),
    Key("pulse_peak", NUM, 20000.0, "N", positive=True, doc="half-sine pulse peak"),
    Key("pulse_duration", NUM, 0.02, "s", positive=True, doc="pulse duration"),
    Key("pulse_time", NUM, 1.0, "s", nonneg=True, doc="pulse time after `pre`"),
    Key("seed", int, 0, doc="random seed"),
    Key("passages", int, 1, positive=True, doc="repeat the site's vehicles this many times"),
    Key("interval", NUM, 60.0, "s", positive=True, doc="time between repeated passages"),
    Key("pace", NUM, None, positive=True, default_doc="as fast as possible",
        doc="simulated devices: × real time"),
)


def parse_simulation(table: dict, where: str) -> SimulationOptions:
    """Validate a ``[simulation]`` table."""
    t = Table(table, where, "simulation")
    opts = SimulationOptions(**{k.name: t.get(k.name) for k in SIMULATION.keys})
    t.done()
    return opts
