"""Reference implementations the optimised product code is tested (and benchmarked) against."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.core.block import SampleBlock
from pipeline.core.errors import DataError
from pipeline.core.wire import BlockMessage
from pipeline.stream._grid import index_at_or_after, sample_time_ns
from pipeline.stream.align import ChannelAligner
from pipeline.stream.detect.detector import reference_stats, split_channels
from pipeline.stream.detect.types import (
    CLIP,
    QMAX,
    SCALE,
    AxleEvent,
    DetectParams,
    PassageWindow,
    SampleCounts,
)


class FullScanAligner(ChannelAligner):
    """The aligner without its waiting-channels shortcut: every block scans every channel (the
    reference the shortcut is measured against here and tested against in the suite)."""

    @property
    def _waiting(self):
        return None

    @_waiting.setter
    def _waiting(self, value) -> None:
        pass

class BlockByBlockAligner(ChannelAligner):
    """The aligner that places every block on its own channel: no round is gathered in
    lockstep (the reference the rounds are tested against)."""

    def _gather(self, block) -> bool:
        return False


def detect_passages_reference(
    t0_ns: int,
    rate_hz: float,
    channels: Mapping[str, np.ndarray],
    params: DetectParams,
    *,
    axles: Sequence[AxleEvent] = (),
) -> list[PassageWindow]:
    """Plain-Python, sample-by-sample twin of :func:`detect_passages` (slow; for tests).

    Follows the module docstring literally, with exact Python integers for the envelope sums.
    """
    response, force = split_channels(list(channels), params)
    n_ = SampleCounts.of(params, rate_hz)
    y = np.stack([np.asarray(channels[c], dtype=np.float64) for c in response])
    rows = y.tolist()
    frows = [np.asarray(channels[c], dtype=np.float64).tolist() for c in force]
    total = y.shape[1]
    time = [sample_time_ns(t0_ns, rate_hz, i) for i in range(total)]
    thr = math.ceil(params.k_off**2 * n_.env * SCALE)
    k_on2 = params.k_on * params.k_on
    events = sorted(
        (index_at_or_after(t0_ns, rate_hz, ev.time_ns), k,
         None if ev.earliest_end_ns is None else index_at_or_after(t0_ns, rate_hz,
                                                                   ev.earliest_end_ns))
        for k, ev in enumerate(axles))
    events = [(max(i, 0), k, max(i, 0) if e is None else max(i, 0, e)) for i, k, e in events]
    qwin = [deque([QMAX] * (n_.env - 1)) for _ in response]
    qsum = [QMAX * (n_.env - 1) for _ in response]
    mu = sig = None
    active = False
    run_on = run_q = onset = start = ee = 0
    prev_end, ref_ok_from = -1, 0
    out: list[PassageWindow] = []
    for i in range(total):
        if i % n_.ref == 0 and not active and i >= n_.pre and i >= ref_ok_from:
            m, s_ = reference_stats(y[:, i - n_.pre:i].copy(), params.sigma_floor)
            mu, sig = m.tolist(), s_.tolist()
        exceed = False
        menv = 0
        for c, row in enumerate(rows):
            if mu is not None:
                d = (row[i] - mu[c]) / sig[c]
                sq = d * d
                exceed = exceed or sq > k_on2
                q = round(min(sq, CLIP) * SCALE)
            else:
                q = QMAX
            qwin[c].append(q)
            qsum[c] += q
            if len(qwin[c]) > n_.env:
                qsum[c] -= qwin[c].popleft()
            menv = max(menv, qsum[c])
        forced = any(fr[i] > params.force_threshold for fr in frows)
        skip = False
        while events and events[0][0] <= i:
            _, _, e_end = events.pop(0)
            if active:
                ee = max(ee, e_end)
            elif mu is not None:
                active, onset, ee, run_q, run_on, skip = True, i, e_end, 0, 0, True
                start = max(onset - n_.lead, prev_end + 1, 0)
        if skip:
            continue
        if not active:
            if mu is None:
                continue
            run_on = run_on + 1 if exceed else 0
            if forced or run_on >= n_.min_on:
                active, ee, run_q = True, i, 0
                onset = i - max(run_on, 1) + 1
                start = max(onset - n_.lead, prev_end + 1, 0)
                run_on = 0
            continue
        quiet = menv < thr and not forced and i >= ee
        run_q = run_q + 1 if quiet else 0
        if run_q >= n_.hold:
            decay, timed_out = i - n_.hold + 1, False
        elif i - onset >= n_.max_len:
            decay, timed_out = i, True
        else:
            continue
        out.append(PassageWindow(time[start], time[onset], time[i], time[decay], timed_out))
        active, run_on, prev_end, ref_ok_from = False, 0, i, decay + n_.pre
    return out


def encode_block_reference(b: SampleBlock) -> bytes:
    """Encode a block with protobuf alone (``values.tolist()``); the oracle for encode_block."""
    try:
        msg = BlockMessage(
            channel=b.channel, start_ns=b.start_ns, rate_hz=b.rate_hz, seq=b.seq,
            units=b.units, source=b.source, time_source=b.time_source, values=b.values.tolist(),
        )
    except (ValueError, TypeError) as exc:
        raise DataError(f"cannot encode block of channel {b.channel!r} seq {b.seq}: {exc}") from exc
    return msg.SerializeToString()


def encode_frame_reference(f) -> bytes:
    """``bridgeid.FrameBlock`` bytes serialised by protobuf itself (the spliced encoder's
    oracle)."""
    from pipeline.core.wire_frame import FrameMessage

    msg = FrameMessage(source=f.source, start_ns=f.start_ns, rate_hz=f.rate_hz, seq=f.seq,
                       n=f.n, time_source=f.time_source)
    for name, unit, row in zip(f.channels, f.units, f.values):
        msg.channels.add(name=name, units=unit).values.extend(row.tolist())
    return msg.SerializeToString()
