"""The generic ``ascii`` line protocol: records read by the site file's regular expression.

The format (pattern, decimal separator, timestamp group, record terminator) is described in
``pipeline/core/site/serial_formats.py``; this is its pure, incremental parser (no I/O, no clock),
with the interface of ``acquire/serial/protocols.py``: any split of the stream gives the same
concatenated result.

Per record: no full match of the pattern → one ``"malformed"`` reject with the record's bytes
(head unknown); a record longer than ``max_line`` bytes → ``"overlong"`` (its first
``max_line`` bytes), which also bounds the regex's work on one record: ``max_line`` is at most
``MAX_ASCII_LINE`` (1024) bytes here, and patterns that backtrack exponentially (nested
quantifiers) are refused when the site file is read (``serial_formats.backtracking_risk``), so
no line can hang the acquisition. Then per value group
(head j): a number → a candidate value (converted and range-checked like every protocol);
``nan``/``inf`` → ``"nonfinite"``; other text → ``"malformed"``, each with head j. A bad
timestamp group rejects the whole record (``"malformed"`` / ``"nonfinite"``, head unknown).
Device time: the timestamp group in s, as integer µs (``round(t · 1e6)``) like ``plain_ts``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

from acquire.serial.protocols import Conversion, Parser, ParseResult, Reject
from pipeline.core.site.serial_formats import (
    MAX_ASCII_LINE,
    AsciiFormat,
    number_pattern,
    record_end,
)

_NONFIN = re.compile(rb"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_MAX_T_S = 2.0**62 / 1e6  # a device time beyond this does not fit int64 µs
_BLANK = b" \t"


class AsciiParser(Parser):
    """Parser of an :class:`~pipeline.core.site.serial_formats.AsciiFormat`."""

    protocol = "ascii"

    def __init__(self, fmt: AsciiFormat, conversions: Mapping[int, Conversion],
                 max_line: int = 256) -> None:
        if max_line > MAX_ASCII_LINE:
            # the bound on the regular expression's work per record (serial_formats)
            raise ValueError(f"max_line {max_line}: at most {MAX_ASCII_LINE} bytes for ascii")
        super().__init__(conversions, max_line)
        self.fmt = fmt
        self.has_device_time = fmt.timestamp_group is not None
        self._rx = re.compile(fmt.pattern.encode("utf-8"))
        self._num = number_pattern(fmt.decimal)
        self._end = record_end(fmt.terminator)
        self._groups = fmt.value_groups
        self._comma = fmt.decimal == ","
        self._partial = b""
        self._discarding = False  # inside an overlong record, dropping bytes until its end

    def reset(self) -> None:
        self._partial = b""
        self._discarding = False

    def feed(self, data: bytes) -> ParseResult:
        records = self._end.split(self._partial + bytes(data))
        self._partial = records.pop()
        return self._parse(records)

    def flush(self) -> ParseResult:
        partial, self._partial = self._partial, b""
        discarding, self._discarding = self._discarding, False
        pre: list[tuple[int, Reject]] = []
        if partial.strip(_BLANK) and not discarding:
            pre.append((0, Reject("truncated", partial, None)))
        return self._finish([], [], [] if self.has_device_time else None, [], pre)

    def _parse(self, records: list[bytes]) -> ParseResult:
        heads: list[int] = []
        vals: list[float] = []
        times: list[int] | None = [] if self.has_device_time else None
        raws: list[bytes] = []
        pre: list[tuple[int, Reject]] = []
        if self._discarding and records:
            records[0] = b""  # the end of the overlong record already rejected
            self._discarding = False
        for rec in records:
            if not rec.strip(_BLANK):
                continue
            if len(rec) > self.max_line:
                pre.append((len(vals), Reject("overlong", rec[:self.max_line], None)))
                continue
            m = self._rx.fullmatch(rec.strip(_BLANK))
            if m is None:
                pre.append((len(vals), Reject("malformed", rec, None)))
                continue
            t_us = 0
            if times is not None:
                t, why = self._number(m[self.fmt.timestamp_group])
                if why is None and not abs(t) < _MAX_T_S:
                    why = "malformed"
                if why is not None:
                    pre.append((len(vals), Reject(why, rec, None)))
                    continue
                t_us = round(t * 1e6)
            for head, g in enumerate(self._groups):
                v, why = self._number(m[g])
                if why is not None:
                    pre.append((len(vals), Reject(why, rec, head)))
                    continue
                heads.append(head)
                vals.append(v)
                raws.append(rec)
                if times is not None:
                    times.append(t_us)
        # a partial record already longer than max_line cannot become valid: reject it now
        # (what a one-shot parse gives), then drop the rest of it when it ends
        if len(self._partial) > self.max_line and not self._discarding:
            pre.append((len(vals), Reject("overlong", self._partial[:self.max_line], None)))
            self._partial = b""
            self._discarding = True
        elif self._discarding:
            self._partial = b""
        return self._finish(heads, vals, times, raws, pre)

    def _number(self, text: bytes | None) -> tuple[float, str | None]:
        """(value, None) for a number, else (nan, reason)."""
        if text is None:
            return math.nan, "malformed"  # an optional group that did not take part
        text = text.strip(_BLANK)
        if self._num.fullmatch(text):
            return float(text.replace(b",", b".") if self._comma else text), None
        return math.nan, "nonfinite" if _NONFIN.fullmatch(text) else "malformed"
