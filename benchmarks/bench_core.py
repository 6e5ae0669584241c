"""Figures for the science core, printed, never asserted: ``make bench BENCH=core``
(``python -m benchmarks.bench_core``).

1. Influence lines of 8 sensors on a 5-span, 2000-element beam (one banded solve per sensor).
2. One passage of 8 sensors × 60 s × 1 kHz identified end to end (window search, baselines,
   integrals, R₀, least squares), as a real-time factor = passage duration / compute time.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.structure.beam import StaticSolver, build_beam
from pipeline.structure.influence import SensorSpec, influence_lines

SPANS = [39.0, 46.8, 46.8, 46.8, 39.0]


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_influence() -> None:
    xs = np.linspace(20.0, 200.0, 8)
    beam = build_beam(SPANS, 2.0e10, 4300.0, elements_per_span=400, points=xs)
    sensors = [SensorSpec(f"s{i}", float(x)) for i, x in enumerate(xs)]
    n_el = len(beam.nodes) - 1

    def run():
        influence_lines(beam, sensors, StaticSolver.of(beam))

    dt = _best(run, 5)
    print(f"influence lines: 8 sensors, {len(SPANS)} spans, {n_el} elements, "
          f"{beam.n_dof} dofs: {dt * 1e3:.2f} ms (factorisation + 8 banded solves, best of 5)")


def _site_text() -> str:
    sensors = "\n".join(
        f'[[sensors]]\nid = "s{i}"\nx = {x:.3f}\nquantity = "displacement"\n'
        for i, x in enumerate(np.linspace(20.0, 200.0, 8)))
    supports = "\n".join(f"[[structure.supports]]\nx = {x}\nkind = \"pin\"\n"
                         for x in np.concatenate([[0.0], np.cumsum(SPANS)]))
    return f"""
[site]
name = "bench"
[structure]
spans = {SPANS}
mass_per_length = 4300.0
EI_design = 2.0214328317e10
elements_per_span = 12
{supports}
{sensors}
[[vehicles]]
id = "T1"
speed = 5.2
entry_time = 5.0
[[vehicles.axles]]
id = "T1a1"
load = 152000.0
[[vehicles.axles]]
id = "T1a2"
load = 257000.0
offset = 4.5
[identify]
max_duration = 600.0
"""


def bench_identify() -> None:
    site = parse_site(_site_text(), "<bench site>")
    rec = simulate_site(site, SimulationOptions(rate_hz=1000.0, pre=5.0, tail=8.0,
                                                noise_std=2e-5, seed=3))
    # Keep 60 s of the record: 8 channels × 60 000 samples.
    n = 60_000
    t = rec.t[:n]
    channels = {k: v[:n] for k, v in rec.channels.items()}
    duration = t[-1] - t[0]

    def run():
        identify_passage(site, t, channels, modal_terms=())

    dt = _best(run, 3)
    res = identify_passage(site, t, channels, modal_terms=())
    print(f"identify one passage: 8 sensors × {duration:.0f} s × 1 kHz "
          f"({8 * n / 1e6:.2f} M samples): {dt * 1e3:.1f} ms, real-time factor "
          f"{duration / dt:.0f}× (EI error {res.EI / rec.EI - 1:+.4%}, "
          f"{(res.EI - rec.EI) / res.EI_std:+.2f} σ)")

    def run_modal():
        identify_passage(site, t, channels)

    dt2 = _best(run_modal, 3)
    print(f"  with the modal series N ≤ 50 as well: {dt2 * 1e3:.1f} ms, real-time factor "
          f"{duration / dt2:.0f}×")


def main(argv: list[str] | None = None) -> int:
    """Both benchmarks at their fixed sizes (no options; ``argv`` for the runner)."""
    bench_influence()
    bench_identify()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
