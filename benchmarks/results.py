"""``benchmarks/RESULTS.md``: what ``make bench`` measured, written by the runner, never by hand.

The file is a header (what it is, the machine and the date it was last written) and one section
per benchmark between the markers ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->``. A run of
some benchmarks replaces their sections and keeps the others' as they were, so each section
carries its own date, duration and machine. Sections are kept in the runner's order; a section
whose name is no longer a benchmark, or whose markers are broken, is dropped with a note on
stderr.

Output is captured at the file-descriptor level (fd 1), so what child processes print to the
inherited stdout is captured too; it is still printed live.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Self

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"

_SECTION = re.compile(r"<!-- bench:(?P<name>[A-Za-z0-9_]+) -->\n(?P<body>.*?)<!-- /bench:(?P=name) -->\n?",
                      re.DOTALL)


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Processor", "cpu model") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _memory() -> str:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                kib = int(line.split()[1])
                return f"{kib / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return "unknown"


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception:  # noqa: BLE001 - a missing or broken module is reported, not raised
        return "not importable"


def machine() -> str:
    """One line: CPU, cores, memory, Python, numpy, scipy, OPENBLAS_CORETYPE when set."""
    cores = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = cores
    parts = [_cpu_model(), f"{cores} cores" + (f" ({usable} usable)" if usable != cores else ""),
             f"{_memory()} memory", f"Python {platform.python_version()}",
             f"numpy {_version('numpy')}", f"scipy {_version('scipy')}"]
    for var in ("OPENBLAS_CORETYPE", "BRIDGEID_BLAS_THREADS"):
        if os.environ.get(var):
            parts.append(f"{var}={os.environ[var]}")
    return "; ".join(parts)


class CapturedStdout:
    """Tee fd 1 into a buffer while the block runs (Python's and child processes' output)."""

    def __enter__(self) -> Self:
        sys.stdout.flush()
        self._saved = os.dup(1)
        self._read, write = os.pipe()
        os.dup2(write, 1)
        os.close(write)
        self._chunks: list[bytes] = []
        self._thread = threading.Thread(target=self._pump, name="bench-tee", daemon=True)
        self._thread.start()
        return self

    def _pump(self) -> None:
        while True:
            try:
                data = os.read(self._read, 65536)
            except OSError:
                return
            if not data:
                return
            self._chunks.append(data)
            try:
                os.write(self._saved, data)
            except OSError:
                pass  # the live copy is lost (a closed terminal); the capture goes on

    def __exit__(self, *exc) -> None:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        os.dup2(self._saved, 1)  # closes the pipe's write end that fd 1 held
        # A child that outlived its benchmark may still hold the write end: don't wait for it.
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            os.close(self._read)
        os.close(self._saved)

    @property
    def text(self) -> str:
        return b"".join(self._chunks).decode("utf-8", errors="replace")


@dataclass
class Run:
    name: str
    module: str
    started: str
    seconds: float
    status: str        # "ok", "exit status N", or the exception's one line
    output: str
    machine: str
    load: str          # load averages (1, 5, 15 min) at the start
    load_end: str = ""  # and at the end: other work on a shared machine moves the figures


def _fence(text: str) -> str:
    longest = max((len(m) for m in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def section(run: Run) -> str:
    output = run.output.rstrip("\n") or "(no output)"
    fence = _fence(output)
    return (f"<!-- bench:{run.name} -->\n"
            f"## {run.name}\n\n"
            f"- command: `python -m {run.module}`\n"
            f"- run: {run.started}, {run.seconds:.1f} s, {run.status}\n"
            f"- machine: {run.machine}\n"
            f"- load average (1, 5, 15 min): {run.load} at the start"
            + (f", {run.load_end} at the end" if run.load_end else "") + "\n\n"
            f"{fence}text\n{output}\n{fence}\n"
            f"<!-- /bench:{run.name} -->\n")


def read_sections(path: Path, known: list[str]) -> dict[str, str]:
    """The sections already in ``path`` (whole, markers included), by name."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as exc:
        print(f"benchmarks: {path}: cannot read ({exc}); its sections are not kept",
              file=sys.stderr)
        return {}
    found: dict[str, str] = {}
    for m in _SECTION.finditer(text):
        name = m["name"]
        if name not in known:
            print(f"benchmarks: {path}: dropping section '{name}' (no such benchmark)",
                  file=sys.stderr)
            continue
        found[name] = m.group(0).rstrip("\n") + "\n"
    opened = set(re.findall(r"<!-- bench:([A-Za-z0-9_]+) -->", text))
    for name in sorted((opened & set(known)) - set(found)):
        print(f"benchmarks: {path}: section '{name}' has no closing marker; dropped",
              file=sys.stderr)
    return found


def header(names: list[str]) -> str:
    return ("# Benchmark results\n\n"
            "<!-- Generated by `make bench` (python -m benchmarks). Do not edit by hand: "
            "the next run rewrites it. -->\n\n"
            "This file is written by `make bench` (`python -m benchmarks [NAME ...]`) and must not be "
            "edited by hand. Each section is one benchmark's printed output, verbatim, with its "
            "command, when it ran, how long it took and on what machine. `make bench "
            "BENCH=\"core stream\"` replaces those two sections and keeps the others.\n\n"
            "Figures are measured, never asserted; on a machine shared with other work they move "
            "from run to run, so compare only figures of one section (one run).\n\n"
            f"- last written: {_now()}\n"
            f"- machine: {machine()}\n"
            f"- benchmarks: {', '.join(f'[{n}](#{n})' for n in names)}\n")


def write(path: Path, order: list[str], new: dict[str, str]) -> None:
    """Rewrite ``path``: the header, then every known section, ``new`` replacing the old."""
    sections = read_sections(path, order)
    sections.update(new)
    present = [n for n in order if n in sections]
    body = "\n".join(sections[n] for n in present)
    text = header(present) + "\n" + body
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def describe_load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"
