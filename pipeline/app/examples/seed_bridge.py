"""The seed's bridge as a worked example (the seed paper's §6).

Five spans 39 + 3 × 46.8 + 39 m, m = 4300 kg/m, design EI = 20 214 328 317 N m², sensor at the
middle of span 4 (x = 156 m). Two 409 kN trucks (152 kN front, 257 kN rear axle, 4.5 m apart) at
5, 20 and 40 km/h, one behind the other (33 m apart) and side by side. Each case is simulated
(modal superposition, 2 % damping) and identified with the exact static substitute (influence
line) and with the seed's modal series (eq. 18) cut after N eigenfunctions.

Run: ``bridgeid example seed`` (prints a Markdown table).
"""

from __future__ import annotations

from dataclasses import replace

from pipeline.app.demo import seed_site_text
from pipeline.core.site.config import Axle, Vehicle, parse_site
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site

TERMS = (1, 2, 4, 6, 10, 20, 50)


def trucks(speed_kmh: float, arrangement: str) -> list[Vehicle]:
    v = speed_kmh / 3.6
    axles = lambda p: (Axle(id=f"{p}a1", load=152000.0, offset=0.0),
                       Axle(id=f"{p}a2", load=257000.0, offset=4.5))
    second_entry = 5.0 + (33.0 / v if arrangement == "one behind the other" else 0.0)
    return [Vehicle(id="T1", speed=v, entry_time=5.0, lateral_factor=1.0, axles=axles("T1")),
            Vehicle(id="T2", speed=v, entry_time=second_entry, lateral_factor=1.0,
                    axles=axles("T2"))]


def run(noise_std: float = 0.0, seed: int = 0) -> list[dict]:
    base = parse_site(seed_site_text(), "<embedded a2_span4.toml>")
    rows = []
    for arrangement in ("one behind the other", "side by side"):
        for kmh in (5.0, 20.0, 40.0):
            site = replace(base, vehicles=tuple(trucks(kmh, arrangement)))
            rec = simulate_site(site, SimulationOptions(rate_hz=100.0, noise_std=noise_std,
                                                        seed=seed))
            res = identify_passage(site, rec.t, rec.channels, modal_terms=TERMS)
            rows.append({"arrangement": arrangement, "kmh": kmh, "true": rec.EI,
                         "exact": res.EI, "std": res.EI_std, "modal": res.modal_series})
    return rows


def markdown(rows: list[dict]) -> str:
    head = "| trucks | km/h | exact EI [N m²] | error | " + " | ".join(
        f"N = {n}" for n in TERMS) + " |"
    sep = "|---|---:|---:|---:|" + "---:|" * len(TERMS)
    out = [head, sep]
    for r in rows:
        cells = [f"{r['modal'][n] / r['true'] - 1:+.1%}" for n in TERMS]
        out.append(f"| {r['arrangement']} | {r['kmh']:.0f} | {r['exact']:.5e} | "
                   f"{r['exact'] / r['true'] - 1:+.1e} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    rows = run()
    print("Seed bridge, sensor at the middle of span 4, noise-free simulation, 2 % damping.")
    print("Modal-series columns: error of EI from eq. (18) cut after N eigenfunctions.\n")
    print(markdown(rows))
    return 0
