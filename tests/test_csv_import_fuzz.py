"""A fuzzer of the DAQ export reader: ≥ 10 000 byte and text mutations of valid exports (random
delimiters and decimal marks, encodings, truncations, garbage bytes, huge fields, NUL, lone CR,
deleted and repeated lines, random [import] mappings) → a record that obeys every rule, or
DataError / ConfigError; never another exception. Seeded, so a failure reproduces.
"""

from __future__ import annotations

import random
import time
from collections import Counter

import numpy as np

from pipeline.core.csvimport.reader import parse_bytes
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.site.imports import ColumnSpec, ImportSettings

N_INPUTS = 10_000
SEED = 20261215
NAMES = ["t", "time", "Time [s]", "t (ms)", "time_ms", "w:s1", "w:s1 [mm]", "e:g2", "e:g2 [µm/m]",
         "F:a1", "T:air", "Temperature", "Accel_1", "q:x", "", "Zeit", "Weg_1", "h:1", "x:T",
         "w:s1", "t"]
UNITS = ["s", "ms", "mm", "m", "µm/m", "µε", "°C", "kN", "t", "V", "", "-", "furlong", "°", "[mm]",
         "(s)", "1"]
ENCODINGS = ["utf-8", "utf-8-sig", "utf-16", "cp1252", "utf-16-le", "latin-1"]
GARBAGE = [b"\x00", b"\r", b"\n", b"\xff\xfe", b"\xef\xbb\xbf", b'"', b"\t", b";", b",", b"\x81",
           b"\xc3", b"nan", b"1_0", b"0x1p-3", b"\xe2\x80\xa8", b"\x0b", b"#", b" ", b"e"]


def _valid(rng: random.Random) -> tuple[str, ImportSettings | None]:
    """A valid-looking export: random layout, names, units row, preamble, values."""
    sep, dec = rng.choice([(",", "."), (";", ","), ("\t", "."), ("\t", ","), (" ", "."),
                           (";", ".")])
    ncol = rng.randint(1, 5)
    names = ["t"] + [rng.choice(NAMES) for _ in range(ncol)]
    rng.shuffle(names)
    lines = [rng.choice(["catman export", "# °C comment", "Sample rate: 200 Hz", ""])
             for _ in range(rng.randint(0, 2))] if rng.random() < 0.3 else []
    header = rng.random() < 0.85
    if header:
        lines.append(sep.join(names))
        if rng.random() < 0.4:
            lines.append(sep.join(rng.choice(UNITS) for _ in names))
    n = rng.randint(0, 40)
    dt = rng.choice([0.005, 1.0, 1e-3, 2.5])
    for i in range(n):
        row = [repr(i * dt) if k == names.index("t") else repr(rng.uniform(-1, 1))
               for k in range(len(names))]
        lines.append(sep.join(c.replace(".", dec) for c in row) + (sep if rng.random() < 0.1
                                                                    else ""))
    settings = None
    if rng.random() < 0.3:
        cols = {}
        for _ in range(rng.randint(0, 3)):
            key = rng.choice([str(rng.randint(1, ncol + 2)), rng.choice(NAMES) or "x"])
            cols[key] = ColumnSpec(rng.choice(["w:s1", "e:g2", "F:a1", "w:s9"]),
                                   rng.choice([None, "mm", "V", "m", "t"]),
                                   rng.choice([None, 2e-5, 1e-3]), rng.random() < 0.2)
        settings = ImportSettings(rng.choice([None, 1, 2, "t", "Zeit"]),
                                  rng.choice([None, "ms", "s", "m"]), cols)
    end = rng.choice(["\n", "\r\n", "\r"])
    return end.join(lines) + end, settings


def _mutate(rng: random.Random, text: str) -> bytes:
    """Bytes of ``text`` in a random encoding, with up to three random mutations."""
    enc = rng.choice(ENCODINGS)
    raw = text.encode(enc, "replace")
    for _ in range(rng.choice([0, 0, 1, 2, 3])):
        op = rng.randrange(8)
        pos = rng.randrange(len(raw) + 1)
        if op == 0:
            raw = raw[:pos]  # truncation
        elif op == 1:
            raw = raw[:pos] + rng.choice(GARBAGE) + raw[pos:]
        elif op == 2 and raw:
            raw = raw[:pos] + bytes([rng.randrange(256)]) + raw[pos + 1:]
        elif op == 3:
            raw = raw[:pos] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 16))) + raw[pos:]
        elif op == 4 and rng.random() < 0.05:  # a huge field (kept rare: it is slow to build)
            raw = raw[:pos] + b"1" * rng.choice([131_072, 131_073, 200_000]) + raw[pos:]
        elif op == 5:
            lines = raw.split(b"\n")
            i = rng.randrange(len(lines))
            lines.insert(i, lines[rng.randrange(len(lines))]) if rng.random() < 0.5 else lines.pop(i)
            raw = b"\n".join(lines)
        elif op == 6:
            raw = raw.replace(rng.choice([b",", b";", b"\t", b" ", b"."]),
                              rng.choice([b",", b";", b"\t", b" ", b".", b""]))
        else:
            raw = raw.replace(b"\n", b"\r") if rng.random() < 0.5 else raw + b"\r"
    return raw


def _check(rec) -> None:
    """A record that was read obeys the reader's promises."""
    assert rec.t.size >= 2 and np.all(np.diff(rec.t) > 0)
    dt = np.diff(rec.t)
    assert np.all(np.abs(dt - np.median(dt)) <= 0.01 * np.median(dt) * (1 + 1e-9))
    for name, v in rec.channels.items():
        assert v.shape == rec.t.shape and np.isfinite(v).all(), name
        assert name[:2] in ("w:", "e:", "F:", "x:", "T:", "h:"), name


def test_fuzz_daq_reader() -> None:
    rng = random.Random(SEED)
    outcome: Counter = Counter()
    t0 = time.perf_counter()
    for i in range(N_INPUTS):
        text, settings = _valid(rng)
        raw = _mutate(rng, text) if rng.random() < 0.8 else text.encode()
        try:
            rec = parse_bytes(raw, "fuzz.csv", settings)
        except (DataError, ConfigError) as exc:
            assert "fuzz.csv" in str(exc) or "import" in str(exc), (i, str(exc))
            assert "\n" not in str(exc).rstrip() or len(str(exc)) < 2000, i
            outcome[type(exc).__name__] += 1
        except Exception as exc:  # the fuzzer's finding, with its input
            raise AssertionError(f"input {i} ({raw[:200]!r}, {settings}): "
                                 f"{type(exc).__name__}: {exc}") from exc
        else:
            _check(rec)
            outcome["read"] += 1
    elapsed = time.perf_counter() - t0
    print(f"csv import fuzz: {N_INPUTS} inputs in {elapsed:.1f} s: {dict(outcome)}")
    assert sum(outcome.values()) == N_INPUTS
    assert outcome["read"] >= 250 and outcome["DataError"] >= 500  # both paths exercised
    assert elapsed < 30.0
