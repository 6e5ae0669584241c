"""The one block type for samples, and the event type, shared by acquisition, pipeline and replay.

Times are integer nanoseconds (since the Unix epoch for host time, or the device's epoch mapped
onto it). A block stores its start time, its rate and its values; the end time and dt are derived.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class _Sampled:
    """The times a block or frame derives from its ``start_ns``, ``rate_hz`` and ``n``."""

    start_ns: int
    rate_hz: float
    n: int

    @property
    def dt(self) -> float:
        """Sample interval, s."""
        return 1.0 / self.rate_hz

    @property
    def end_ns(self) -> int:
        """Time one sample interval after the last sample (start of the next block), ns."""
        return self.start_ns + round(self.n * 1e9 / self.rate_hz)


@dataclass(frozen=True)
class SampleBlock(_Sampled):
    """Consecutive, uniformly sampled values of one channel.

    Attributes
    ----------
    channel : str
        Channel name as in the CSV header, e.g. ``"w:s4"`` (displacement, m), ``"e:g1"``
        (strain, 1), ``"F:T1a1"`` (force, N), ``"x:T1"`` (position, m).
    start_ns : int
        Time of ``values[0]``, integer ns.
    rate_hz : float
        Sample rate, Hz.
    values : numpy.ndarray
        float64 samples in SI units (after the device's scale and offset); other dtypes are
        converted to float64, never truncated.
    seq : int
        Block sequence number of this channel, from 0, +1 per block.
    units : str
        SI unit string (``"m"``, ``"N"``, ``"1"``).
    source : str
        Id of the device that produced the block.
    time_source : str
        ``"device"`` when the protocol carries device time, ``"host"`` otherwise.

    Raises
    ------
    ValueError
        ``rate_hz`` is not > 0.
    """

    channel: str
    start_ns: int
    rate_hz: float
    values: np.ndarray
    seq: int
    units: str = ""
    source: str = ""
    time_source: str = "host"

    def __post_init__(self) -> None:
        values = np.asarray(self.values)
        if values.dtype != np.float64:
            # Never truncate silently: integer counts become float64 exactly.
            values = values.astype(np.float64)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "start_ns", int(self.start_ns))
        if not self.rate_hz > 0:
            raise ValueError(f"block of {self.channel!r}: rate_hz must be > 0, got {self.rate_hz}")

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.values.shape[0])

    def times(self) -> np.ndarray:
        """The sample times.

        Returns
        -------
        numpy.ndarray
            float64, s since the epoch of ``start_ns``.
        """
        return self.start_ns * 1e-9 + np.arange(self.n) / self.rate_hz


@dataclass(frozen=True)
class Event:
    """Something that happened at one instant: an axle detector hit, a fault, a rejected sample.

    Attributes
    ----------
    kind : str
        E.g. ``"axle"``, ``"vehicle"``, ``"fault"``, ``"rejected"``, ``"gap"``,
        ``"passage_start"``.
    time_ns : int
        When, integer ns.
    source : str
        The device or stage that raised it.
    channel : str
        The channel concerned, if any.
    data : dict
        A small JSON-serialisable mapping (e.g. ``{"x": 0.0, "vehicle": "T1"}``; a vehicle
        event's ``entry_time_ns`` in integer ns and ``speed`` in m/s).
    raw : bytes
        The raw bytes that caused it (for rejected input), kept for the log.
    """

    kind: str
    time_ns: int
    source: str = ""
    channel: str = ""
    data: dict = field(default_factory=dict)
    raw: bytes = b""


@dataclass(frozen=True)
class FrameBlock(_Sampled):
    """Consecutive samples of several channels that share one clock (one device's frame).

    Attributes
    ----------
    source : str
        Id of the device; the frame's key on Zenoh and its MCAP topic (``/frame/<source>``).
    start_ns : int
        Time of ``values[:, 0]``, integer ns.
    rate_hz : float
        Sample rate, Hz.
    channels : tuple of str
        Channel names (as in :class:`SampleBlock`), one per row of ``values``.
    units : tuple of str
        SI unit string per channel (same length as ``channels``).
    values : numpy.ndarray
        float64 array of shape (len(channels), n), SI units; row k is ``channels[k]``.
    seq : int
        Frame sequence number of this source, from 0, +1 per frame; it is every channel's
        block seq too (:meth:`block`), so a frame and the per-channel blocks cut from it
        align alike.
    time_source : str
        ``"device"`` or ``"host"`` (as for SampleBlock).

    Raises
    ------
    ValueError
        ``values`` not of shape (len(channels), n), units not one per channel, duplicate
        channel names, or ``rate_hz`` not > 0.
    """

    source: str
    start_ns: int
    rate_hz: float
    channels: tuple[str, ...]
    units: tuple[str, ...]
    values: np.ndarray
    seq: int
    time_source: str = "host"

    def __post_init__(self) -> None:
        values = np.asarray(self.values)
        if values.dtype != np.float64:
            values = values.astype(np.float64)  # never truncate: counts become float64 exactly
        channels, units = tuple(self.channels), tuple(self.units)
        if values.ndim != 2 or values.shape[0] != len(channels):
            raise ValueError(f"frame of {self.source!r}: values of shape {values.shape} for "
                             f"{len(channels)} channels; expected ({len(channels)}, n)")
        if len(units) != len(channels):
            raise ValueError(f"frame of {self.source!r}: {len(units)} units for "
                             f"{len(channels)} channels")
        if len(set(channels)) != len(channels):
            raise ValueError(f"frame of {self.source!r}: duplicate channel names")
        if not self.rate_hz > 0:
            raise ValueError(f"frame of {self.source!r}: rate_hz must be > 0, got {self.rate_hz}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "units", units)
        object.__setattr__(self, "start_ns", int(self.start_ns))

    @property
    def n(self) -> int:
        """Samples per channel."""
        return int(self.values.shape[1])

    def block(self, k: int) -> SampleBlock:
        """Row ``k`` as a SampleBlock (its values a view of the frame's row).

        Parameters
        ----------
        k : int
            The row, ``0 <= k < len(channels)``.

        Returns
        -------
        SampleBlock
            With the frame's start, rate, seq, source and time source.
        """
        return SampleBlock(self.channels[k], self.start_ns, self.rate_hz, self.values[k],
                           self.seq, self.units[k], self.source, self.time_source)

    def blocks(self) -> list[SampleBlock]:
        """Every row as a SampleBlock, in channel order."""
        return [self.block(k) for k in range(len(self.channels))]

    @classmethod
    def of_blocks(cls, source: str, blocks: list[SampleBlock], seq: int | None = None
                  ) -> FrameBlock:
        """The frame of blocks that share start, rate and length.

        Parameters
        ----------
        source : str
            The device's id.
        blocks : list of SampleBlock
            One per channel, in row order.
        seq : int, optional
            The frame's sequence number; default: the first block's.

        Returns
        -------
        FrameBlock

        Raises
        ------
        ValueError
            No block, or blocks that differ in start (ns), rate (Hz) or length.
        """
        if not blocks:
            raise ValueError(f"frame of {source!r}: no block")
        b0 = blocks[0]
        for b in blocks[1:]:
            if (b.start_ns, b.rate_hz, b.n) != (b0.start_ns, b0.rate_hz, b0.n):
                raise ValueError(f"frame of {source!r}: block of {b.channel!r} starts at "
                                 f"{b.start_ns} ns, {b.rate_hz} Hz, {b.n} samples; "
                                 f"{b0.channel!r} at {b0.start_ns} ns, {b0.rate_hz} Hz, {b0.n}")
        return cls(source, b0.start_ns, b0.rate_hz, tuple(b.channel for b in blocks),
                   tuple(b.units for b in blocks), np.stack([b.values for b in blocks]),
                   b0.seq if seq is None else seq, b0.time_source)
