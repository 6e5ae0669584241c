"""Benchmark: closed-loop diagnosis time for one passage with 8 sensors (aim ≤ 2 s).

``python -m benchmarks.bench_loop`` prints the figures: a three-span bridge (20 + 24 + 20 m),
eight displacement sensors, one two-axle truck at 15 m/s, 100 Hz, clean data (the full first
round over the library runs, nothing is added) and data with an undeclared rotational restraint
(one effect added, a second round runs); then field-like short records
(tests/support/field.py: six strain gauges across a slab at 512 Hz, about 2 s, where the loop
adds the load distribution and the end fixity); the demo's passage, timed by its axle
detectors, and placed from the response (the entry time a parameter of the base model); and
with ``--long`` one long record (8 sensors × 60 s × 1 kHz). Times are wall-clock medians of
``repeats`` runs.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.loop.forward import ForwardModel
from pipeline.sim.scenario import simulate_site
from tests.support.field import field_passage
from tests.support.scenarios import EI_TRUE, _opts, site_toml

SPANS = (20.0, 24.0, 20.0)
SENSORS = (5.0, 10.0, 15.0, 26.0, 32.0, 38.0, 49.0, 59.0)


def _case(restrained: bool, seed: int):
    declared = parse_site(site_toml(spans=SPANS, sensors=SENSORS), "<bench>")
    true = declared
    if restrained:
        kr = 0.8 * EI_TRUE / SPANS[0]
        sup = [{"x": 0.0, "kind": "pin", "k_r": kr}, {"x": 20.0, "kind": "pin"},
               {"x": 44.0, "kind": "pin"}, {"x": 64.0, "kind": "pin", "k_r": kr}]
        true = parse_site(site_toml(spans=SPANS, sensors=SENSORS, supports=sup), "<bench>")
    rec = simulate_site(true, _opts(seed))
    return declared, rec


def _long_record():
    """benchmarks.bench_core's passage: 8 displacement sensors, 60 s at 1 kHz."""
    from benchmarks.bench_core import _site_text
    from pipeline.sim.scenario import SimulationOptions

    site = parse_site(_site_text(), "<bench site>")
    rec = simulate_site(site, SimulationOptions(rate_hz=1000.0, pre=5.0, tail=8.0,
                                                noise_std=2e-5, seed=3))
    n = 60_000
    return site, rec.t[:n], {k: v[:n] for k, v in rec.channels.items()}, rec.EI


def _demo_passage():
    """The passage ``bridgeid demo --offline`` simulates (the seed's bridge, its embedded
    simulation settings)."""
    from pipeline.app.demo import seed_site_text

    site = parse_site(seed_site_text(), "<embedded a2_span4.toml>")
    rec = simulate_site(site, site.simulation)
    return site, rec.t, rec.channels, rec.EI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_loop", description=__doc__)
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per case (median)")
    ap.add_argument("--long", action="store_true",
                    help="also the 8 sensors × 60 s × 1 kHz record (minutes per diagnosis)")
    args = ap.parse_args(argv)
    repeats = args.repeats
    print("closed-loop diagnosis, one passage, 8 displacement sensors, 3 spans, 100 Hz")
    for restrained in (False, True):
        declared, rec = _case(restrained, 1)
        ident = identify_passage(declared, rec.t, rec.channels)
        times, builds, evals = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            p = ForwardModel.build(declared, rec.t, rec.channels, ident)
            st = p.base_state(ident.EI)
            p.residual_vector(st)  # the first evaluation makes the readout: part of the build
            t1 = time.perf_counter()
            for k in range(20):  # each at another EI: a new structure, not a cached one
                p.residual_vector(p.base_state(ident.EI * (1.0 + 1e-6 * (k + 1))))
            t2 = time.perf_counter()
            d = diagnose(declared, rec.t, rec.channels, ident, passage=p)
            t3 = time.perf_counter()
            builds.append(t1 - t0)
            evals.append((t2 - t1) / 20)
            times.append(t3 - t2)
        label = "undeclared rotational restraint" if restrained else "clean"
        print(f"  {label:<32} samples {len(rec.t)}, residuals {len(d.base.residuals.vector)}: "
              f"diagnosis {np.median(times):.3f} s (build and readout {np.median(builds) * 1e3:.1f} ms, "
              f"one model evaluation {np.median(evals) * 1e3:.2f} ms); effects "
              f"{list(d.effect_names)}, EI {d.EI_before / EI_TRUE - 1:+.2%} → "
              f"{d.EI_after / EI_TRUE - 1:+.2%}")
    cases = [("the demo's passage", _demo_passage, False),
             ("the demo's passage placed from the response", _demo_passage, True)]
    if args.long:
        cases.insert(0, ("8 sensors × 60 s × 1 kHz", _long_record, False))
    for label, make, entry_free in cases:
        site, t, channels, EI_true = make()
        ident = identify_passage(site, t, channels)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            d = diagnose(site, t, channels, ident, entry_free=entry_free)
            times.append(time.perf_counter() - t0)
        print(f"{label} ({len(t)} samples): diagnosis {np.median(times):.3f} s; effects "
              f"{list(d.effect_names)}, EI {d.EI_before / EI_true - 1:+.3%} → "
              f"{d.EI_after / EI_true - 1:+.3%}")
    print("field-like short records: 6 strain gauges across the width, 512 Hz, cut to ±10 m")
    for seed in (0, 3, 9):
        fp = field_passage(seed)
        ident = identify_passage(fp.declared, fp.t, fp.channels)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            d = diagnose(fp.declared, fp.t, fp.channels, ident)
            times.append(time.perf_counter() - t0)
        deck = d.deck_after()
        err = deck[0]["EI"] / fp.EI_true - 1 if deck else float("nan")
        print(f"  passage {seed} ({len(fp.t)} samples): diagnosis {np.median(times):.3f} s; "
              f"effects {list(d.effect_names)}, deck EI after the loop {err:+.2%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
