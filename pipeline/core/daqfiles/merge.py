"""One passage from several records on different grids (files, or a file's time bases).

The response grid is that of the first record with a response channel (``w:``/``e:``). Records
are placed on it by their absolute start (:attr:`Record.start`); where a record has none, only
``[import] start_together = true`` places it (at the same instant), else it is an error naming
that key. The merged record covers the span every continuous record covers, and a record
starting later or ending earlier than the response cuts it, said in a note.

Continuous channels of another rate are resampled to the response rate by
:func:`scipy.signal.resample_poly` (a polyphase FIR with a Kaiser-window anti-alias filter, the
rate ratio as a fraction), then shifted to the response grid by linear interpolation over the
fraction of a sample between the grids; a channel on the response grid itself is copied.
Axle hits (``h:``) are events, not signals: each run of non-zero samples keeps its own edge
time (the leading edge's arrival t[i] − Δt/2 on its own grid, as
:mod:`pipeline.identification.axle_hits` estimates it), carried in :attr:`Record.hits` with its
Δt so the speed is measured at the detector's resolution; the ``h:`` flags are drawn on the
response grid, high from the first sample at or after the arrival until the trailing edge and at
least one sample. A hit outside the merged span is an error.
Every offset, cut and resampling is stated in the notes.
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
from scipy.signal import resample_poly

from pipeline.core.csvimport.record import Record
from pipeline.core.errors import DataError
from pipeline.core.site.imports import ImportSettings

HIT = "h:"
RESPONSE = ("w:", "e:")
_ON_GRID = 1e-6  # of a sample: a record this close to the response grid is on it


def _offsets(records: list[Record], ref: int, settings: ImportSettings) -> tuple[list[float], str]:
    """Each record's t = 0 on the reference record's time axis (s), and how that was found."""
    if all(r.start is not None for r in records):
        s0 = records[ref].start
        return [(r.start - s0).total_seconds() for r in records], "their absolute start times"
    if settings.start_together:
        return [0.0] * len(records), "import.start_together (their own time 0 taken as one)"
    missing = ", ".join(r.path for r in records if r.start is None)
    raise DataError(f"{missing}: no absolute start time to place it beside the other records "
                    "of the passage: give time stamps, or set import.start_together = true if "
                    "the files start at the same instant")


def merge(records: list[Record], settings: ImportSettings) -> Record:
    """Several records of one passage → one on the response grid (module doc).

    Raises
    ------
    DataError
        A channel in two records, no absolute start without ``import.start_together``, records
        that do not overlap, a rate ratio that is not a small fraction, an axle hit outside the
        merged span.
    """
    seen: dict[str, str] = {}
    for r in records:
        for ch in r.channels:
            if ch in seen:
                raise DataError(f"channel {ch}: in {seen[ch]} and in {r.path}: give it once")
            seen[ch] = r.path
    ref = next((i for i, r in enumerate(records)
                if any(ch.startswith(RESPONSE) for ch in r.channels)), 0)
    offs, how = _offsets(records, ref, settings)
    base = records[ref]
    dt = float(np.median(np.diff(base.t)))
    notes = [n for r in records for n in r.notes]
    notes.append(f"{len(records)} records merged on the grid of {base.path} ({1 / dt:g} Hz), "
                 f"placed by {how}")
    lo, hi = float(base.t[0]), float(base.t[-1])
    for r, off in zip(records, offs):
        if r is base:
            continue
        notes.append(f"{r.path}: {1 / float(np.median(np.diff(r.t))):g} Hz, time 0 at "
                     f"{off:+.6f} s on {base.path}'s time")
        if any(not ch.startswith(HIT) for ch in r.channels):
            lo, hi = max(lo, off + float(r.t[0])), min(hi, off + float(r.t[-1]))
    keep = (base.t >= lo - _ON_GRID * dt) & (base.t <= hi + _ON_GRID * dt)
    if keep.sum() < 2:
        raise DataError(f"{', '.join(r.path for r in records)}: the records do not overlap in "
                        "time (check their start times or import.start_together)")
    t = base.t[keep]
    if not keep.all():
        cut = [f"{float(base.t[0]):.6g} … {float(t[0]):.6g} s"] if not keep[0] else []
        cut += [f"{float(t[-1]):.6g} … {float(base.t[-1]):.6g} s"] if not keep[-1] else []
        notes.append(f"{base.path}: cut to the span every record covers, {float(t[0]):.6g} … "
                     f"{float(t[-1]):.6g} s (dropped {' and '.join(cut)})")
    channels, hits = {}, {}
    for r, off in zip(records, offs):
        for ch, values in r.channels.items():
            if r is base:
                channels[ch] = values[keep]
            elif ch.startswith(HIT):
                channels[ch], hits[ch] = _place_hits(r, ch, values, off, t, notes)
            else:
                channels[ch] = _resample(r, ch, values, off, t, notes)
    return Record(" + ".join(r.path for r in records), t, channels, notes, base.start, hits)


def _resample(rec: Record, ch: str, values: np.ndarray, off: float, t: np.ndarray,
              notes: list[str]) -> np.ndarray:
    dt = float(t[1] - t[0])
    src_dt = float(np.median(np.diff(rec.t)))
    ratio = Fraction(src_dt / dt).limit_denominator(1000)
    if abs(float(ratio) - src_dt / dt) > 1e-9 * src_dt / dt:
        raise DataError(f"{rec.path}: channel {ch}: its rate {1 / src_dt:g} Hz is not a ratio "
                        f"of small whole numbers to the response's {1 / dt:g} Hz")
    up, down = ratio.numerator, ratio.denominator
    pos = (t - off - float(rec.t[0])) / dt  # where the response samples fall, in output samples
    if up == down == 1 and np.allclose(pos, np.round(pos), atol=_ON_GRID, rtol=0):
        return values[np.round(pos).astype(int)]
    y = values if up == down == 1 else resample_poly(values, up, down)
    grid = np.arange(len(y), dtype=np.float64)
    # resample_poly's last output samples lean on zeros past the end: keep one sample of room
    if pos[0] < -_ON_GRID or pos[-1] > grid[-1] + _ON_GRID:
        raise DataError(f"{rec.path}: channel {ch}: covers {float(rec.t[0]) + off:.6g} … "
                        f"{float(rec.t[-1]) + off:.6g} s, not the merged span")
    notes.append(f"{rec.path}: channel {ch}: {1 / src_dt:g} Hz → {1 / dt:g} Hz by resample_poly "
                 f"(up {up}, down {down}, anti-alias FIR)"
                 + (f", shifted {float(pos[0] - np.round(pos[0])) * dt:+.6g} s onto the grid"
                    if abs(pos[0] - np.round(pos[0])) > _ON_GRID else ""))
    return np.interp(pos, grid, y)


def _place_hits(rec: Record, ch: str, values: np.ndarray, off: float, t: np.ndarray,
                notes: list[str]) -> np.ndarray:
    on = np.asarray(values) != 0
    src_dt = float(np.median(np.diff(rec.t)))
    rises = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    falls = np.flatnonzero(~on[1:] & on[:-1]) + 1
    if on[0]:
        raise DataError(f"{rec.path}: channel {ch}: a hit is on at the record's first sample: "
                        "its arrival is not in the record")
    if len(falls) < len(rises):
        falls = np.append(falls, len(on))
    src_t = np.append(rec.t, rec.t[-1] + src_dt) + off - 0.5 * src_dt
    arrive, leave = src_t[rises], src_t[falls]
    dt = float(t[1] - t[0])
    out = np.zeros(len(t))
    for a, b in zip(arrive, leave):
        i = int(np.searchsorted(t, a - _ON_GRID * dt))
        if i == 0 or i >= len(t):
            raise DataError(f"{rec.path}: channel {ch}: an axle hit at {a:.6g} s is outside the "
                            f"merged record ({float(t[0]):.6g} … {float(t[-1]):.6g} s)")
        j = max(i + 1, int(np.searchsorted(t, b - _ON_GRID * dt)))
        out[i:j] = 1.0
    notes.append(f"{rec.path}: channel {ch}: {len(arrive)} axle hit(s) at their own edge "
                 f"times (resolution {src_dt:g} s, measured so), shown on the {1 / dt:g} Hz "
                 "grid from the first sample at or after each (not resampled)")
    return out, (arrive, src_dt)


def subset(settings: ImportSettings, names: list[str] | None) -> ImportSettings:
    """``settings`` with only the ``[import.columns]`` keys (and ``time``) a file's names hold,
    for one of several files (a headerless file takes them all)."""
    if names is None:
        return settings
    from pipeline.core.csvimport.columns import _split_name

    have = {n for c in names for n in (c, _split_name(c).base)}
    time = settings.time if settings.time is None or str(settings.time) in have else None
    return replace(settings, time=time,
                   columns={k: v for k, v in settings.columns.items() if k in have})
