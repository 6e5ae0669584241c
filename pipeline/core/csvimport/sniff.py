"""What a DAQ export looks like before it is parsed: its encoding, and the layout of its head.

Encoding (from the bytes): a UTF-8 BOM, a UTF-16 BOM (either byte order), else UTF-8 if the
bytes are valid UTF-8, else Windows-1252 — the fallback that never fails (the five bytes
cp1252 leaves undefined map to the C1 controls, as the WHATWG Encoding Standard does), because
DAQ software on Windows writes ``°C`` and ``µm/m`` in the ANSI code page.

Layout (from the first :data:`HEAD_LINES` lines; CR, LF and CRLF all end a line): the
delimiter (tab, ``;``, ``,`` or a run of whitespace) and the decimal mark (``.`` or ``,``) are
the pair under which the rows of numbers of the commonest width (≥ 2 columns) hold the most
numbers less other cells (so ``0,5;1,5`` is two numbers, not three cells split at ','); ties go
to the reading first listed in :data:`CANDIDATES`. The data start at the first row of numbers
at least that wide (a wider one is the reader's error to name). Directly above it: the row of
names, or the names and a units row under them (a row of the same width whose cells read as
units, such as ``s``, ``mm``, ``[µm/m]``, ``°C``); anything
further up is a preamble (title, comments, DAQ settings) and is skipped. No row of the data's
width above the data: a headerless file, whose columns the site's ``[import]`` must describe.
A delimiter after the last value of every row (``1;2;``) is a trailing delimiter, not a column.
A file with quoted cells may also be comma-separated with a decimal comma (``"-5,0","6,9e-06"``):
in a file with quotes every reading splits at delimiters outside quotes only (as the parser
does), and this one is tried last.
"""

from __future__ import annotations

import codecs
import csv
import re
from dataclasses import dataclass

from pipeline.core.errors import DataError
from pipeline.core.timestamps import STAMP

HEAD_LINES = 256
HEAD_CHARS = 1 << 20
#: (delimiter, decimal mark), in the order ties are broken; "ws" is a run of whitespace.
CANDIDATES = (("\t", "."), ("\t", ","), (";", ","), (";", "."), (",", "."), ("ws", "."),
              ("ws", ","))
LINE_END = re.compile(r"\r\n|\r|\n")
# ASCII digits only: \d would take '١' (ARABIC-INDIC ONE), which float() reads as 1. Written
# so that no string matches two ways (``[0-9]+\.?[0-9]*`` backtracks quadratically on a long
# run of digits followed by a letter).
NUMBER_PATTERN = {".": r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?",
           ",": r"[+-]?(?:[0-9]+(?:,[0-9]*)?|,[0-9]+)(?:[eE][+-]?[0-9]+)?"}
MAX_SNIFF_CELL = 64  # longer cells are not numbers for the sniffer (the reader checks them)
NUMBER = {mark: re.compile(rx) for mark, rx in NUMBER_PATTERN.items()}
_MISSING = {"", "nan", "NaN", "NAN", "inf", "-inf", "+inf", "Inf", "-Inf"}
# A units cell: short, not a number, no ':' (which would make it a channel name).
_UNIT_CELL = re.compile(r"[\[(]?[^0-9\s:=;,+-][^:=;]{0,23}[\])]?|[\[(]?1?[\])]?|-")


def _whatwg_c1(exc: UnicodeDecodeError):
    """cp1252's undefined bytes (0x81, 0x8D, 0x8F, 0x90, 0x9D) as the C1 controls."""
    return chr(exc.object[exc.start]), exc.start + 1


codecs.register_error("bridgeid-cp1252", _whatwg_c1)


@dataclass(frozen=True)
class Decoded:
    text: str
    encoding: str  # "utf-8", "utf-8 with BOM", "utf-16", "windows-1252"


def decode(raw: bytes, path: str) -> Decoded:
    """The file's text (see module doc); a NUL character is refused naming its line."""
    if raw.startswith(codecs.BOM_UTF8):
        raw, bom = raw[3:], " with BOM"
    else:
        bom = ""
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) and not bom:
        try:
            text, encoding = raw.decode("utf-16"), "utf-16"
        except UnicodeDecodeError as exc:
            raise DataError(f"{path}: byte offset {exc.start}: not UTF-16 although the file "
                            f"starts with a UTF-16 byte-order mark ({exc.reason})") from None
    else:
        try:
            text, encoding = raw.decode("utf-8"), "utf-8" + bom
        except UnicodeDecodeError:
            text, encoding = raw.decode("cp1252", "bridgeid-cp1252"), "windows-1252"
    nul = text.find("\x00")
    if nul >= 0:
        row = len(LINE_END.findall(text, 0, nul)) + 1
        raise DataError(f"{path}: row {row}: a NUL character: not a text export (UTF-16 without "
                        "its byte-order mark? export as UTF-8), nor a binary file bridgeid reads "
                        "(TDMS, MDF4, Parquet, Arrow, HDF5, told by their first bytes)")
    return Decoded(text, encoding)


@dataclass(frozen=True)
class Layout:
    """Where the data are: line indexes are 0-based, ``offset`` is the data's first character."""

    delimiter: str  # "\t", ";", ",", or "ws" (a run of whitespace)
    decimal: str  # "." or ","
    ncol: int  # columns of data (a trailing delimiter not counted)
    trailing: bool  # every data row ends with a delimiter
    data_line: int
    offset: int
    names: list[str] | None  # the row of names, None in a headerless file
    units: list[str] | None  # the units row under the names, if any
    skipped: int  # preamble lines above the names (or above the data)


#: The reading of a comma-separated file whose quoted cells hold a decimal comma.
QUOTED_COMMA = (",", ",")


def cells(line: str, delimiter: str, quoted: bool = False) -> list[str]:
    """A line's cells for sniffing (quotes and surrounding blanks removed); ``quoted``: split
    only at delimiters outside double quotes."""
    parts = None
    if quoted and '"' in line:
        try:
            parts = next(csv.reader([line], delimiter=delimiter), [])
        except csv.Error:  # a field over the csv module's limit: the reader names it
            parts = None
    if parts is None:
        parts = line.split() if delimiter == "ws" else line.split(delimiter)
    return [p.strip().strip('"').strip() for p in parts]


def _is_data(row: list[str], decimal: str) -> bool:
    """A row of numbers: more than half its cells numbers, time stamps (or a NaN or empty cell
    the reader will refuse by name), one number at least. A DAQ's text column (``OK``) does not hide a data row;
    a preamble line ``Sample rate<tab>200`` is not one."""
    rx = NUMBER[decimal]
    numbers = sum(1 for c in row if len(c) <= MAX_SNIFF_CELL and rx.fullmatch(c))
    missing = sum(1 for c in row if c in _MISSING)
    # A time stamp counts as a number (``2026-12-25T10:00:00Z,1.5`` is a row of data).
    stamps = sum(1 for c in row if len(c) <= MAX_SNIFF_CELL and STAMP.match(c)) if numbers else 0
    return numbers >= 1 and 2 * (numbers + missing + stamps) > len(row)


def _width(row: list[str], trailing: bool) -> int:
    return len(row) - 1 if trailing and row and row[-1] == "" else len(row)


def _score(lines: list[str], delimiter: str, decimal: str, quoted: bool = False):
    """(Σ numbers − other cells over the rows of numbers of the commonest width, width,
    trailing, first such row) or None. Subtracting the other cells makes ``0,5;1,5`` read
    as two numbers under ';' rather than three cells (one of them '5;1') under ','."""
    rows = [cells(ln, delimiter, quoted) if ln.strip() else None for ln in lines]
    data = [(i, r) for i, r in enumerate(rows) if r is not None and _is_data(r, decimal)]
    if not data:
        return None
    trailing = len(data[0][1]) > 1 and all(r[-1] == "" for _, r in data)
    widths: dict[int, int] = {}
    for _, r in data:
        widths[len(r)] = widths.get(len(r), 0) + 1
    width = max(widths, key=lambda w: (widths[w], w))
    ncol = width - 1 if trailing else width
    if ncol < 2:
        return None
    # The data start at the first row of numbers at least that wide (a wider one is an error
    # the reader names; a narrower one above is a preamble line such as "200<tab>Hz").
    first = next(i for i, r in data if len(r) >= width)
    rx = NUMBER[decimal]
    score = sum(2 * sum(1 for c in r if len(c) <= MAX_SNIFF_CELL and rx.fullmatch(c)) - len(r) + (1 if trailing else 0)
                for _, r in data if len(r) == width)
    return score, ncol, trailing, first


def sniff(text: str, path: str) -> Layout:
    """The layout of ``text`` (see module doc); DataError when no rows of numbers are found."""
    head = text[:HEAD_CHARS]
    starts = [0] + [m.end() for m in LINE_END.finditer(head)]
    lines = [head[a:b] for a, b in zip(starts, starts[1:] + [len(head)])][:HEAD_LINES]
    lines = [LINE_END.sub("", ln) for ln in lines]
    if len(head) < len(text) and len(lines) > 1:
        lines = lines[:-1]  # cut mid-line by the head's size
    best, pick = None, None
    quotes = any('"' in ln for ln in lines)
    for delimiter, decimal in CANDIDATES + ((QUOTED_COMMA,) if quotes else ()):
        s = _score(lines, delimiter, decimal, quotes and delimiter != "ws")
        if s is not None and (best is None or s[:2] > best[:2]):
            best, pick = s, (delimiter, decimal)
    if best is None:
        raise DataError(f"{path}: no rows of numbers with at least two columns (time and a "
                        "channel) separated by tab, ';', ',' or spaces in its first "
                        f"{len(lines)} lines")
    _, ncol, trailing, first = best
    delimiter, decimal = pick
    above = [i for i in range(first) if lines[i].strip()]
    names = units = None
    skipped = len(above)

    def fits(i: int) -> list[str] | None:
        row = cells(lines[i], delimiter, quotes and delimiter != "ws")
        while len(row) > ncol and row[-1] == "":
            row = row[:-1]
        return row if len(row) == ncol else None

    if above and (a := fits(above[-1])) is not None:
        b = fits(above[-2]) if len(above) > 1 else None
        if b is not None and all(_UNIT_CELL.fullmatch(c) or not c for c in a):
            names, units, skipped = b, a, len(above) - 2
        else:
            names, skipped = a, len(above) - 1
    return Layout(delimiter, decimal, ncol, trailing, first, starts[first] if first < len(
        starts) else len(text), names, units, skipped)
