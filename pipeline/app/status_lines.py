"""What the field terminal shows: one line of the pipeline's status, one line per device of an
acquisition status, written to stderr (stdout stays one JSON result per line)."""

from __future__ import annotations

import sys
from pathlib import Path


def print_site_notes(site) -> None:
    """The site file's notes (quantities written with a unit, read in SI), one line each on
    stderr."""
    for note in getattr(site, "notes", ()):
        print(f"note: {note}", file=sys.stderr)


def format_status_line(st: dict) -> str:
    """One terminal line of the pipeline's status."""
    chans = "  ".join(f"{ch} {c['rate_hz']:.0f}/s" for ch, c in sorted(st["channels"].items()))
    last = st.get("last_result") or {}
    ei = f"  last EI {last['EI']:.4e}" if last.get("EI") else ""
    return (f"[{st['state']:<7}] {chans}  passages {st['passages']}  aborted {st['aborted']}"
            f"{ei}  log {Path(st['current_file']).name if st.get('current_file') else '-'}")


def format_device_lines(st: dict) -> list[str]:
    """One terminal line per device of an acquisition status: state, samples/s, rejects by
    reason with the first one's raw bytes, the last fault, and why it is in error::

        [ok   ] laser4 (serial): 200.0 samples/s | rejected 0 | last fault -
        [ERROR] laser4 (serial): every sample rejected for 5.0 s (none accepted since the start)
                | 0.0 samples/s | rejected malformed 1000 e.g. 'x12\\r\\n' | last fault -
    """
    lines = []
    for dev, h in sorted(st.get("devices", {}).items()):
        tag = {"ok": "ok   ", "error": "ERROR", "warn": "warn ", "waiting": "wait "}.get(
            h["state"], h["state"])
        rej = h.get("rejected") or {}
        shown = ", ".join(f"{k} {r['count']} e.g. {r['example']}" for k, r in rej.items())
        fault = h.get("last_fault")
        last = "last fault -"
        if fault:  # the device's id heads the adapter's message: once on the line is enough
            error = fault["error"].removeprefix(f"device {dev!r}: ")
            last = f"last fault {fault['age_s']:.0f} s ago ({fault['during']}): {error}"
        why = f"{h['error']} | " if h.get("error") else ""
        lines.append(f"[{tag}] {dev} ({h['kind']}): {why}{h['rate_hz']:.1f} samples/s | "
                     f"rejected {shown or 0} | {last}")
    return lines


def to_terminal(lines: list[str]) -> None:
    """Status lines on stderr (stdout stays one JSON result per line)."""
    try:
        print("\n".join(lines), file=sys.stderr, flush=True)
    except (BrokenPipeError, OSError):
        pass  # nobody reads the terminal any more; the log has everything
