"""Records that cannot be a passage, refused before any estimate: values beyond what a sensor of
that quantity can read, and a load the response does not show (zero, noise only, opposite sign,
an EI no structure has). And results that are possible but implausible — an EI more than
:data:`WARN_FACTOR` from the design, a sensor whose W₀ the declared loads cannot produce within
that factor — which are identified but carry a loud warning naming units and scale as the first
suspects (``bridgeid identify --strict`` makes a warning exit 3). docs/method.md §3.7."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pipeline.core.errors import DataError, IdentifiabilityError

#: Largest magnitude a measured channel can have, by name prefix, in SI units: beyond it the
#: values are not a measurement of a bridge (a unit or scale error, a corrupt file), and the
#: integrals would overflow. Displacement 10 m; strain 0.1 (10 %); force 1e8 N (10 000 t);
#: position 1e5 m.
PHYSICAL_LIMITS = {"w:": (10.0, "m"), "e:": (0.1, ""), "F:": (1e8, "N"), "x:": (1e5, "m")}


#: EI (N m²) of any structure this tool can be used on: a footbridge plank to the stiffest
#: box girder, with orders of magnitude to spare either side.
PLAUSIBLE_EI = (1e2, 1e20)
#: How far an identified EI may lie from the design value (or one sensor's EI from the combined
#: one) before the result is warned about: a factor 10 either way is beyond any repair, damage
#: or modelling error; the unit slips (1e-3 for mm read as m, 1e-6 for µm or µm/m, 1e3 for kN
#: read as N) are far beyond it.
WARN_FACTOR = 10.0
_SUSPECTS = ("first suspects: units and scale — displacement in mm read as m gives 1e-3 × EI, "
             "µm or strain in µm/m read as 1 gives 1e-6, loads in kN or t read as N give 1e3 "
             "or 1e4; give the units (a units row or '[mm]' in the CSV's names, or unit/scale in "
             "the site's [import.columns]) and check the declared loads")


def check_physical_range(t: np.ndarray, channels: dict[str, np.ndarray]) -> None:
    """Refuse a channel with a value beyond :data:`PHYSICAL_LIMITS` (DataError naming the
    channel, the sample and its time)."""
    for name, y in channels.items():
        limit = PHYSICAL_LIMITS.get(name[:2])
        if limit is None:
            continue
        y = np.asarray(y, dtype=float)
        bad = np.flatnonzero(~(np.abs(y) <= limit[0]))
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"channel {name!r}: sample {i} (t = {float(t[i]):.6g} s) is {float(y[i]):.6g}"
                f"{' ' + limit[1] if limit[1] else ''}, beyond the physical limit "
                f"±{limit[0]:g}{' ' + limit[1] if limit[1] else ''} ({bad.size} such samples): "
                "a unit or scale error (scale/units in the site file, a units row in the CSV)?")


def check_load_is_seen(names: list[str], W: np.ndarray, W_std: np.ndarray,
                       A: np.ndarray,
                       reversed_records: Callable[[], Sequence[bool]] | None = None) -> None:
    """The response integrals must show the load: Wᵢ = Aᵢ·c with the flexibility c = 1/EI
    significantly > 0 (weighted least squares, σ_Wᵢ), and 1/c a stiffness a bridge can have
    (:data:`PLAUSIBLE_EI`; the design value is :func:`plausibility_warnings`' concern).
    Raises IdentifiabilityError when the channels are flat, carry only noise, respond with the
    opposite sign of the model's, or by orders of magnitude more or less than any bridge.
    reversed_records: called only for responses of the wrong sign: per channel, whether the
    record itself points against the model (only then is a reversed channel, a negative scale,
    the advice; else the declared passage)."""
    listing = ", ".join(f"{n}: W0 = {w:.4g} ± {s:.2g}" for n, w, s in zip(names, W, W_std))
    if not np.any(W):
        raise IdentifiabilityError(f"every response channel is zero over the window ({listing}): "
                                   "no sensor saw the load (a channel not connected?)")
    # In units of the largest |W| (responses of 1e-300 or 1e+300 must not under/overflow).
    scale = float(np.max(np.abs(W)))
    var = np.maximum((W_std / scale) ** 2, 1e-30)
    norm = float(np.sum(A * A / var))
    if not (np.isfinite(norm) and norm > 0):
        return  # a model with no response at the sensors is refused elsewhere
    c = float(np.sum(A * (W / scale) / var)) / norm * scale
    c_std = scale / np.sqrt(norm)
    if abs(c) < 3.0 * c_std:
        raise IdentifiabilityError(
            f"the response integrals are not distinguishable from their noise ({listing}; "
            f"1/EI = {c:.3g} ± {c_std:.2g}): the load is not seen in this window")
    if c < 0 and reversed_records is not None and not any(reversed_records()):
        raise IdentifiabilityError(
            f"the measured response integrals have the opposite sign of the model's for this "
            f"load ({listing}), yet every record moves in the model's direction: the window "
            "placed by the declared passage misses the load -- check the vehicles' speed (m/s; "
            "a speed in km/h is written with its unit, speed = \"20 km/h\") and entry_time")
    if c < 0:
        raise IdentifiabilityError(
            f"the measured response has the opposite sign of the model's for this load "
            f"({listing}): displacement is positive downward (in the direction of the load) "
            "and strain positive in tension; a reversed channel needs a negative scale in the "
            "site file")
    lo, hi = PLAUSIBLE_EI
    with np.errstate(over="ignore", divide="ignore"):
        EI = 1.0 / c
    if not lo <= EI <= hi:
        raise IdentifiabilityError(
            f"the responses ({listing}) would make EI = {EI:.3g} N m², outside anything a "
            f"bridge can be ({lo:g} … {hi:g} N m²): a unit or scale error in the channels, "
            "or loads declared in the wrong unit?")


def plausibility_warnings(EI: float, EI_design: float | None,
                          sensors: Sequence[tuple[str, float]]) -> list[str]:
    """Warnings (stable text, one per finding) for an identified EI (N m²) more than
    :data:`WARN_FACTOR` from ``EI_design``, and, with several sensors, for every sensor
    ``(channel, EI_i)`` whose own EI_i = A_i / W0_i lies more than that factor from the design
    value (without one: from the sensors' median) — its W₀ cannot come from the declared loads
    (a channel in another unit, or with a wrong scale)."""
    out = []
    lo, hi = 1.0 / WARN_FACTOR, WARN_FACTOR
    if EI_design and np.isfinite(EI) and not lo <= EI / EI_design <= hi:
        out.append(f"implausible EI: {EI:.3g} N m² is {EI / EI_design:.3g} × the design value "
                   f"{EI_design:.3g} N m² (more than {WARN_FACTOR:g}× away); {_SUSPECTS}")
    own = [(c, ei) for c, ei in sensors if np.isfinite(ei) and ei > 0]
    if len(own) > 1:
        ref, what = ((EI_design, "the design value") if EI_design else
                     (float(np.median([ei for _, ei in own])), "the sensors' median"))
        for channel, ei in own:
            if not lo <= ei / ref <= hi:
                out.append(f"implausible W0 on {channel}: its own EI {ei:.3g} N m² is "
                           f"{ei / ref:.3g} × {what} {ref:.3g} N m², so its W0 is {ref / ei:.3g}"
                           f" × what the declared loads give there; {_SUSPECTS}")
    return out
