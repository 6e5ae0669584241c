"""A device's blocks of one time as one frame: the SampleBlocks of one source with the same
start, rate, length, seq and time source (its channels share a clock) become one
:class:`~pipeline.core.block.FrameBlock`, published as one message instead of one per channel.

An adapter's poll returns each channel's blocks in turn (``a0 a1 b0 b1``), so blocks are
grouped within each run between two events, each frame where its first block was. That moves
blocks of different channels past each other (the aligner takes channels in any interleaving)
but never a block past an event, nor one channel's blocks past each other: a run whose grouping
would (a device clock that went back) is delivered as it came, and so is any block without a
partner.
"""

from __future__ import annotations

from collections.abc import Sequence

from pipeline.core.block import Event, FrameBlock, SampleBlock


def _clock(b: SampleBlock) -> tuple:
    return (b.source, b.start_ns, b.rate_hz, b.n, b.seq, b.time_source)


def _group_run(run: list[SampleBlock]) -> list[SampleBlock | FrameBlock]:
    groups: dict[tuple, list[SampleBlock]] = {}
    for b in run:
        group = groups.setdefault(_clock(b), [])
        if any(x.channel == b.channel for x in group):
            return list(run)  # one channel twice at one time: not a frame
        group.append(b)
    if len(groups) == len(run):
        return list(run)  # nothing shares a clock
    before: dict[str, list[tuple]] = {}
    for b in run:
        before.setdefault(b.channel, []).append(_clock(b))
    after: dict[str, list[tuple]] = {}
    for key, group in groups.items():
        for b in group:
            after.setdefault(b.channel, []).append(key)
    if after != before:
        return list(run)  # a channel's own order would change
    return [FrameBlock.of_blocks(g[0].source, g) if len(g) >= 2 else g[0]
            for g in groups.values()]


def group_frames(items: Sequence[SampleBlock | Event]) -> list[SampleBlock | FrameBlock | Event]:
    """``items`` with the blocks sharing a clock (see the module doc) as FrameBlocks, rows in
    the order the blocks came."""
    out: list[SampleBlock | FrameBlock | Event] = []
    run: list[SampleBlock] = []
    for item in items:
        if isinstance(item, SampleBlock):
            run.append(item)
            continue
        if run:
            out += _group_run(run)
            run = []
        out.append(item)
    if run:
        out += _group_run(run)
    return out
