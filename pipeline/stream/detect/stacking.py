"""Frames in, stacked float64 arrays out, for the decay detector (:mod:`pipeline.stream.detect.detector`):
the per-block work that only moves data, kept out of the detector's logic."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.core.errors import ConfigError, DataError
from pipeline.stream.detect.types import DetectParams


def stack_rows(frame: Mapping[str, np.ndarray], names: Sequence[str], n: int | None) -> np.ndarray:
    """The rows ``names`` of a frame as one (len(names), n) float64 array (finiteness is checked
    by the caller, on the block's extremes); n None: the length of the first row."""
    try:  # the common case: 1-D arrays of one length, joined in one call
        rows = [frame[name] for name in names]
        shape = rows[0].shape
        if len(shape) == 1 and (n is None or shape[0] == n) and all(r.shape == shape
                                                                    for r in rows):
            out = np.concatenate(rows).reshape(len(rows), shape[0])
            return out if out.dtype == np.float64 else out.astype(np.float64)
    except (KeyError, IndexError, AttributeError, TypeError, ValueError):
        pass  # not that case: the checks below name what is wrong
    return _stack_checked(frame, names, n)


def _stack_checked(frame: Mapping[str, np.ndarray], names: Sequence[str],
                   n: int | None) -> np.ndarray:
    rows = []
    for name in names:
        if name not in frame:
            raise DataError(f"channel {name!r} missing from the frame (has {sorted(frame)})")
        row = np.asarray(frame[name], dtype=np.float64)
        if row.ndim != 1 or (n is not None and row.shape[0] != n):
            raise DataError(f"channel {name!r}: expected 1-D array of {n} samples, got shape "
                            f"{row.shape}")
        n = row.shape[0]
        rows.append(row)
    if not rows:
        return np.zeros((0, n or 0))
    return rows[0][np.newaxis, :] if len(rows) == 1 else np.concatenate(rows).reshape(len(rows), n)


def nonfinite(names: Sequence[str], rows: np.ndarray) -> list[str]:
    """Names of the rows holding a NaN or an infinity."""
    return [nm for nm, r in zip(names, rows) if not np.all(np.isfinite(r))]


def row_selector(rows: list[int]) -> slice | list[int]:
    """A slice when ``rows`` are consecutive (a view instead of a fancy-indexing copy)."""
    if rows and rows == list(range(rows[0], rows[0] + len(rows))):
        return slice(rows[0], rows[0] + len(rows))
    return rows


def split_channels(names: Sequence[str], params: DetectParams) -> tuple[list[str], list[str]]:
    """(response channels, force channels) among ``names``, in the given order."""
    response = [c for c in names if c.startswith(params.response_prefixes)]
    force = ([c for c in names if c.startswith(params.force_prefixes)]
             if params.force_threshold is not None else [])
    if not response:
        raise ConfigError(f"no response channel (prefixes {params.response_prefixes}) among "
                          f"{list(names)}")
    return response, force
