"""The one adapter interface every acquisition device implements (serial, CAN, simulated).

Modelled on python-can's ``BusABC``: an abstract base with a small public surface and the
device-specific work behind three hooks (``_open_device``, ``_close_device``, ``_read``).

What the base class does for every adapter:

* context manager; ``open()`` / ``close()`` are idempotent (closing twice is harmless);
* ``poll(timeout)`` returns the :class:`SampleBlock` s completed and the :class:`Event` s raised
  since the last call and never blocks longer than ``timeout`` (s);
* numbers the blocks of each channel 0, 1, 2, ... (the sequence continues across reconnects, so a
  consumer sees a gap *event*, never a reused number);
* groups samples into blocks of ``block_size`` samples; a run of samples that is not uniformly
  sampled (a lost or rejected sample, a device-time jump, a reconnect) ends the current block
  early, so every block is uniform by construction;
* ``close()`` flushes partial blocks; they are returned by the next ``poll()`` or ``drain()``;
* rejected input is counted in :attr:`Adapter.stats` by reason and emitted as
  ``Event(kind="rejected", data={"reason": ...}, raw=<bytes>)`` -- never raised;
* device faults (``OSError`` incl. ``SerialException``, ``can.CanError``) raised by a hook are
  counted and re-raised as :class:`~pipeline.core.errors.DeviceError` (chained), which the
  acquisition loop (``acquire/node.py``) turns into fault/gap events and reconnects.

Time base (integer ns):

* ``time_source="device"``: the protocol carries a device clock (µs counter, wraps at 2**32, see
  :class:`DeviceClock`). The first device time seen after ``open()`` is placed on host time
  (``time.time_ns()``), serial: by the least latency of the first quarter second of reads
  (``acquire/arrival_anchor.py``); the mapping is emitted as
  ``Event(kind="clock_map", data={"device_ns", "host_ns", "time_source": "device"})``.
* ``time_source="host"``: the device streams at the declared ``rate_hz``; sample ``i`` (counted
  from the first sample after ``open()``) gets ``t0 + round(i * 1e9 / rate_hz)``, ``t0`` anchored
  on host arrival times (serial: each read's last sample, the least latency of the first quarter
  second of reads, see ``acquire/serial/adapter.py``; Modbus: each poll's answer, likewise;
  CAN: the first frame's receive time, which socketcan's kernel stamps, and on a host-stamped
  transport such as slcan the least latency of the first quarter second of frames); the
  mapping is emitted as
  ``Event(kind="clock_map", data={"sample_index": 0, "host_ns": t0, "rate_hz": ...,
  "time_source": "host"})``. ``stats.host_lag_ns`` tracks arrival time minus assigned time of the
  latest sample, which grows if the declared rate is slower than the device's real rate.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Self

import numpy as np

from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import DeviceError

if TYPE_CHECKING:
    from pipeline.core.site.devices import DeviceSpec

#: Exceptions a device raises when it faults (unplugged, I/O error). ``serial.SerialException``
#: subclasses ``OSError``; ``can.CanError`` is added lazily so this module does not need python-can.
_FAULTS: tuple[type[BaseException], ...] = (OSError,)



def fault_types() -> tuple[type[BaseException], ...]:
    """The exception types treated as device faults.

    Returns
    -------
    tuple of type
        ``OSError`` (``serial.SerialException`` included), and ``can.CanError`` when
        python-can is installed.
    """
    global _FAULTS
    if len(_FAULTS) == 1:
        try:
            import can

            _FAULTS = (OSError, can.CanError)
        except ImportError:  # python-can is optional for serial-only installs
            pass
    return _FAULTS


@dataclass
class AdapterStats:
    """Counters of one adapter, all cumulative since construction.

    Attributes
    ----------
    samples_ok : int
        Samples accepted into blocks.
    lines_or_frames_rejected : dict of str to int
        Rejected lines/frames by reason (``"malformed"``, ``"checksum"``, ``"truncated"``,
        ``"sync"``, ``"overlong"``, ``"nonfinite"``, ``"saturated"``, ``"unknown_head"``,
        ``"unknown_id"``, ``"error_frame"``, ``"remote_frame"``, ...).
    blocks_emitted : int
        Blocks handed out (full and partial).
    faults : int
        Device faults seen (each one ends a ``poll``/``open`` with DeviceError).
    reconnects : int
        Successful ``open()`` calls after the first.
    gaps : int
        Discontinuities inside a stream (lost samples, device-time jumps).
    host_lag_ns : int
        For host-timed streams, arrival time minus assigned time of the latest sample, ns.
    """

    samples_ok: int = 0
    lines_or_frames_rejected: dict[str, int] = field(default_factory=dict)
    blocks_emitted: int = 0
    faults: int = 0
    reconnects: int = 0
    gaps: int = 0
    host_lag_ns: int = 0

    @property
    def rejected_total(self) -> int:
        """Total rejected lines/frames over all reasons."""
        return sum(self.lines_or_frames_rejected.values())


class BlockAssembler:
    """Cuts one channel's uniformly sampled runs into numbered blocks of ``block_size`` samples.

    ``add(values, start_ns)`` appends a run that continues the current one (the caller asserts
    the first value follows the last one by exactly one sample interval); ``break_run()`` ends the
    current run (the partial block is emitted). Block start times are ``run_start_ns +
    round(k * 1e9 / rate_hz)`` for the block's first sample index ``k`` within the run, so
    rounding never accumulates.

    Parameters
    ----------
    channel : str
        The channel's name.
    rate_hz : float
        Sample rate, Hz.
    block_size : int
        Samples per full block.
    units : str
        SI unit string of the values.
    source : str
        The device's id.
    time_source : str
        ``"device"`` or ``"host"``.

    Raises
    ------
    ValueError
        ``block_size`` < 1.
    """

    def __init__(
        self, channel: str, rate_hz: float, block_size: int, units: str, source: str,
        time_source: str,
    ) -> None:
        if block_size < 1:
            raise ValueError(f"channel {channel!r}: block_size must be >= 1, got {block_size}")
        self.channel = channel
        self.rate_hz = float(rate_hz)
        self.block_size = int(block_size)
        self.units = units
        self.source = source
        self.time_source = time_source
        self.next_seq = 0
        self._parts: list[np.ndarray] = []
        self._n = 0  # samples held in _parts
        self._run_start_ns: int | None = None
        self._run_index = 0  # index within the run of the first held sample

    @property
    def in_run(self) -> bool:
        """True while a run is open (the next ``add`` may continue it without a start time)."""
        return self._run_start_ns is not None

    @property
    def pending(self) -> int:
        """Samples held that have not been emitted yet."""
        return self._n

    def add(self, values: np.ndarray, start_ns: int | None = None) -> list[SampleBlock]:
        """Append samples to the current run.

        Parameters
        ----------
        values : numpy.ndarray
            float64 samples continuing the run.
        start_ns : int, optional
            Time of ``values[0]``, integer ns; required when no run is open, ignored otherwise.

        Returns
        -------
        list of SampleBlock
            The full blocks completed (possibly none).

        Raises
        ------
        ValueError
            No run is open and ``start_ns`` is None.
        """
        if self._run_start_ns is None:
            if start_ns is None:
                raise ValueError(f"channel {self.channel!r}: first run needs start_ns")
            self._run_start_ns = int(start_ns)
            self._run_index = 0
        if values.size:
            self._parts.append(values)
            self._n += values.size
        out: list[SampleBlock] = []
        if self._n < self.block_size:
            return out
        held = np.concatenate(self._parts) if len(self._parts) > 1 else self._parts[0]
        n_full = self._n // self.block_size
        for k in range(n_full):
            out.append(self._make(held[k * self.block_size:(k + 1) * self.block_size]))
        rest = held[n_full * self.block_size:]
        self._parts = [rest] if rest.size else []
        self._n = rest.size
        return out

    def break_run(self) -> list[SampleBlock]:
        """End the current run: emit the partial block (if any) and forget the run's time.

        Returns
        -------
        list of SampleBlock
            The partial block, or an empty list when no sample was held.
        """
        out = [self._make(np.concatenate(self._parts))] if self._n else []
        self._parts, self._n = [], 0
        self._run_start_ns = None
        return out

    def _make(self, values: np.ndarray) -> SampleBlock:
        assert self._run_start_ns is not None
        start = self._run_start_ns + round(self._run_index * 1e9 / self.rate_hz)
        self._run_index += values.size
        block = SampleBlock(
            channel=self.channel, start_ns=start, rate_hz=self.rate_hz,
            values=np.array(values, dtype=np.float64), seq=self.next_seq, units=self.units,
            source=self.source, time_source=self.time_source,
        )
        self.next_seq += 1
        return block


class DeviceClock:
    """Unwraps a device's counter (uint32 µs by default, ``bits`` wide); where it lies on the host
    clock is :class:`~acquire.arrival_anchor.ArrivalAnchor`'s business.

    ``unwrap(counts)`` turns raw counter values (in stream order) into a monotonic int64 µs count:
    each step is taken modulo 2**32 and read as signed, so wraps (every 71.6 min) are followed and
    a small backwards step stays a backwards step. Valid while consecutive readings are less than
    2**31 µs (35.8 min) apart.
    """

    def __init__(self, bits: int = 32) -> None:
        self.modulus = 1 << bits
        self._last_raw: int | None = None
        self._last_us = 0

    def reset(self) -> None:
        """Forget the counter (after a reconnect the device may have restarted)."""
        self._last_raw = None
        self._last_us = 0

    def unwrap(self, counts: np.ndarray) -> np.ndarray:
        """Unwrap raw counter values, continuing from the previous call.

        Parameters
        ----------
        counts : numpy.ndarray
            Raw counter values (any int dtype), in stream order, e.g. µs.

        Returns
        -------
        numpy.ndarray
            int64 monotonic (unwrapped) counts in the counter's unit.
        """
        mod = self.modulus
        raw = np.asarray(counts).astype(np.int64) % mod
        if raw.size == 0:
            return raw
        if self._last_raw is None:
            self._last_raw, self._last_us = int(raw[0]), int(raw[0])
        prev = np.empty_like(raw)
        prev[0] = self._last_raw
        prev[1:] = raw[:-1]
        step = (raw - prev) % mod
        step[step >= mod // 2] -= mod
        out = self._last_us + np.cumsum(step)
        self._last_raw, self._last_us = int(raw[-1]), int(out[-1])
        return out


@dataclass
class _RunTimer:
    run_start: int | None = None  # time of the current run's first sample, ns
    run_count: int = 0  # samples in the current run
    last_t: int | None = None  # time of the last sample, ns


class Adapter(ABC):
    """Abstract acquisition device (see the module docstring for what it guarantees).

    Subclasses implement ``_open_device``, ``_close_device`` and ``_read(timeout)``; they report
    what they decode through the ``_emit_*`` helpers.

    Parameters
    ----------
    spec : DeviceSpec
        The device's ``[[devices]]`` entry: id, kind, ``rate_hz`` (Hz), ``block_size``
        (samples), channels.
    """

    #: registry kind, e.g. "serial"
    kind: str = ""

    def __init__(self, spec: DeviceSpec) -> None:
        self.spec = spec
        self.stats = AdapterStats()
        self._is_open = False
        self._opened_once = False
        self._pending: list[SampleBlock | Event] = []
        self._assemblers: dict[str, BlockAssembler] = {}
        self._timers: dict[str, _RunTimer] = {}
        time_source = self._time_source()
        for ch in spec.channels:
            if ch.is_event:
                continue
            self._assemblers[ch.name] = BlockAssembler(
                ch.name, spec.rate_hz, spec.block_size, ch.units, spec.id, time_source
            )

    # ---- public surface -------------------------------------------------------------------

    @property
    def id(self) -> str:
        """Device id from the configuration."""
        return self.spec.id

    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the channels this adapter produces (sample and event channels)."""
        return tuple(ch.name for ch in self.spec.channels)

    @property
    def is_open(self) -> bool:
        """True between a successful :meth:`open` and :meth:`close`."""
        return self._is_open

    def open(self) -> None:
        """Open the device; a no-op if it is open.

        Raises
        ------
        DeviceError
            The device cannot be opened (the fault chained; counted in ``stats.faults``).
        """
        if self._is_open:
            return
        try:
            self._open_device()
        except fault_types() as exc:
            self.stats.faults += 1
            raise DeviceError(f"device {self.id!r}: cannot open: {exc}") from exc
        self._is_open = True
        if self._opened_once:
            self.stats.reconnects += 1
        self._opened_once = True
        self._on_open()

    def close(self) -> None:
        """Close the device and flush partial blocks into the pending output. Idempotent."""
        if not self._is_open:
            return
        self._is_open = False
        try:
            self._close_device()
        except fault_types():
            pass  # closing a device that already went away is not a new fault
        finally:
            for asm in self._assemblers.values():
                self._push_blocks(asm.break_run())

    def poll(self, timeout: float) -> list[SampleBlock | Event]:
        """The blocks completed and events raised since the last call.

        On a closed adapter returns what is pending (e.g. partial blocks flushed by ``close``)
        without touching the device.

        Parameters
        ----------
        timeout : float
            The longest wait for the device, s (negative: 0).

        Returns
        -------
        list of SampleBlock or Event
            In the order they were decoded.

        Raises
        ------
        DeviceError
            A device fault (chained; counted in ``stats.faults``); items decoded before it
            stay pending and are returned by :meth:`drain`.
        """
        if self._is_open:
            try:
                self._read(max(0.0, float(timeout)))
            except fault_types() as exc:
                self.stats.faults += 1
                raise DeviceError(f"device {self.id!r}: {type(exc).__name__}: {exc}") from exc
        return self.drain()

    def drain(self) -> list[SampleBlock | Event]:
        """Return and clear the pending output without touching the device.

        Returns
        -------
        list of SampleBlock or Event
        """
        out, self._pending = self._pending, []
        return out

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self._is_open else "closed"
        return f"<{type(self).__name__} {self.id!r} {state} channels={list(self.channels)}>"

    # ---- hooks ----------------------------------------------------------------------------

    @abstractmethod
    def _open_device(self) -> None:
        """Open the underlying device; raise OSError/CanError on failure."""

    @abstractmethod
    def _close_device(self) -> None:
        """Release the underlying device."""

    @abstractmethod
    def _read(self, timeout: float) -> None:
        """Read what is available (waiting at most ``timeout`` s) and report it via ``_emit_*``."""

    def _time_source(self) -> str:
        """``"device"`` or ``"host"``: fixed per adapter (protocol property)."""
        return "host"

    def _on_open(self) -> None:
        """Reset per-connection state after a successful open (time base, parser)."""

    # ---- helpers for subclasses -----------------------------------------------------------

    def _push_blocks(self, blocks: list[SampleBlock]) -> None:
        if blocks:
            self.stats.blocks_emitted += len(blocks)
            self._pending.extend(blocks)

    def _emit(self, event: Event) -> None:
        self._pending.append(event)

    def _emit_samples(self, channel: str, values: np.ndarray, start_ns: int | None) -> None:
        """Append a run continuing the channel's current run (``start_ns`` starts a new one)."""
        asm = self._assemblers[channel]
        if start_ns is not None:
            self._push_blocks(asm.break_run())
        self.stats.samples_ok += int(values.size)
        self._push_blocks(asm.add(values, start_ns))

    def _emit_timed(self, channel: str, values: np.ndarray, t_ns: np.ndarray) -> None:
        """Append samples with their individual times (int64 ns), cutting runs where needed.

        A sample more than half an interval away from ``run start + k / rate_hz`` starts a new
        run: if it is also not one interval after the previous sample, a gap event is emitted
        (lost/rejected samples, a device clock jump); otherwise it is a silent re-anchor that
        keeps a slowly drifting device clock and the declared rate in step.
        """
        n = int(values.size)
        if n == 0:
            return
        st = self._timers.setdefault(channel, _RunTimer())
        period = 1e9 / self.spec.rate_hz
        half = 0.5 * period
        pos = 0
        asm = self._assemblers[channel]
        if not asm.in_run:
            st.run_start = None
        while pos < n:
            start_ns = None
            if st.run_start is None:
                t_first = int(t_ns[pos])
                if st.last_t is not None:
                    diff = t_first - st.last_t
                    if abs(diff - period) > half:
                        missing = max(0, round(diff / period) - 1)
                        self._emit_gap(channel, st.last_t + round(period), t_first,
                                       "discontinuity", missing)
                st.run_start, st.run_count, start_ns = t_first, 0, t_first
            pred = st.run_start + (st.run_count + np.arange(n - pos)) * period
            off = np.abs(t_ns[pos:] - pred) > half
            k = int(np.argmax(off)) if off.any() else n - pos
            if k == 0:
                st.run_start = None
                continue
            self._emit_samples(channel, values[pos:pos + k], start_ns)
            st.run_count += k
            st.last_t = int(t_ns[pos + k - 1])
            pos += k
            if pos < n:
                st.run_start = None

    def _reset_timers(self) -> None:
        """Forget run/last-sample times (after a reconnect the time base starts afresh)."""
        self._timers.clear()

    def _break_run(self, channel: str) -> None:
        self._push_blocks(self._assemblers[channel].break_run())

    def _emit_reject(self, reason: str, raw: bytes, channel: str = "", time_ns: int | None = None,
                     **extra: object) -> None:
        counts = self.stats.lines_or_frames_rejected
        counts[reason] = counts.get(reason, 0) + 1
        data: dict = {"reason": reason}
        data.update(extra)
        self._emit(Event(kind="rejected", time_ns=time_ns if time_ns is not None
                         else time.time_ns(), source=self.id, channel=channel, data=data,
                         raw=bytes(raw)))

    def _emit_gap(self, channel: str, start_ns: int, end_ns: int, reason: str,
                  missing: int) -> None:
        self.stats.gaps += 1
        self._emit(Event(kind="gap", time_ns=int(end_ns), source=self.id, channel=channel,
                         data={"start_ns": int(start_ns), "end_ns": int(end_ns),
                               "reason": reason, "missing": int(missing)}))
