"""Records that cannot be a passage, refused before any estimate: values beyond what a sensor of
that quantity can read, and a load the response does not show (zero, noise only, opposite sign,
an EI no structure has, or far from the design). docs/method.md §3.7."""

from __future__ import annotations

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
#: How far the identified EI may lie from the design value: a factor 30 either way is beyond
#: any repair, damage or modelling error; the unit slips (1e-3, 1e-6, 1e3) are far beyond it.
DESIGN_FACTOR = 30.0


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


def check_load_is_seen(names: list[str], W: np.ndarray, W_std: np.ndarray, A: np.ndarray,
                       EI_design: float | None = None) -> None:
    """The response integrals must show the load: Wᵢ = Aᵢ·c with the flexibility c = 1/EI
    significantly > 0 (weighted least squares, σ_Wᵢ), and 1/c a stiffness a bridge can have
    (:data:`PLAUSIBLE_EI`, within :data:`DESIGN_FACTOR` of the design value when one is given).
    Raises IdentifiabilityError when the channels are flat, carry only noise, respond with the
    opposite sign of the model's, or by orders of magnitude more or less than any bridge."""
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
    if EI_design and not 1.0 / DESIGN_FACTOR <= EI / EI_design <= DESIGN_FACTOR:
        raise IdentifiabilityError(
            f"the responses ({listing}) would make EI = {EI:.3g} N m², {EI / EI_design:.3g} × "
            f"the design value {EI_design:.3g}: no repair or damage does that; a unit or scale "
            "error (mm read as m gives 1e-3, µm 1e-6; set scale/units in the site file or a "
            "units row in the CSV), or loads in the wrong unit. If the design value is only a "
            "guess, leave EI_design out")
