"""The before/after table over the effect library: ``python -m benchmarks.loop_table``.

For every effect, simulated passages carry the effect while the declared site does not mention
it (:mod:`tests.support.scenarios`); the loop runs on each. Printed as Markdown: how often the
right effect was chosen, the mean |EI error| before (core identification) and after (closed
loop), and the normalised RMS residual before and after. ``--seeds N`` (default 10).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from tests.support.scenarios import SCENARIOS, simulate


@dataclass(frozen=True)
class Outcome:
    """One scenario run: chosen effects, EI errors before/after (relative), σ_after (relative),
    normalised RMS before/after and the unexplained flag."""

    chosen: tuple[str, ...]
    err_before: float
    err_after: float
    std_after: float
    nrms_before: float
    nrms_after: float
    unexplained: bool


def run(name: str, seed: int) -> Outcome:
    """Simulate one scenario and run the loop on it."""
    sc = simulate(name, seed)
    rec = sc.record
    ident = identify_passage(sc.declared, rec.t, rec.channels)
    d = diagnose(sc.declared, rec.t, rec.channels, ident)
    return Outcome(d.effect_names, d.EI_before / sc.EI_true - 1, d.EI_after / sc.EI_true - 1,
                   d.EI_std / sc.EI_true, d.base.residuals.nrms, d.final.residuals.nrms,
                   d.unexplained)


#: Scenarios beside the library's one-effect-each set: the clamped-end limit of a rotational
#: restraint and a gauge line across the deck with its load shares.
EXTRA = ("clamped_ends", "load_distribution")


def table(seeds: int = 10, names=("clean",) + SCENARIOS + EXTRA) -> str:
    rows = [("| injected effect | seeds | right effect chosen | mean abs EI error before | "
             "mean abs EI error after | mean σ after | residual before → after (nRMS) | "
             "unexplained |"), "| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    for name in names:
        out = [run(name, s) for s in range(seeds)]
        want = () if name == "clean" else (name,)
        hit = sum(o.chosen == want for o in out)
        eb = np.mean([abs(o.err_before) for o in out])
        ea = np.mean([abs(o.err_after) for o in out])
        sa = np.mean([o.std_after for o in out])
        nb = np.mean([o.nrms_before for o in out])
        na = np.mean([o.nrms_after for o in out])
        un = sum(o.unexplained for o in out)
        label = "none (clean)" if name == "clean" else name
        rows.append(f"| {label} | {seeds} | {hit}/{seeds} | {eb:.2%} | {ea:.2%} | {sa:.2%} | "
                    f"{nb:.2f} → {na:.2f} | {un}/{seeds} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop_table", description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args(argv)
    print(table(args.seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
