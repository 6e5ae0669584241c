"""Names that reach a terminal: ids checked where they are declared, escaped where they are read.

A sensor id holding U+202E (right-to-left override) reorders the terminal line that prints it,
so ``passage 3: EI = …`` can read as something else; a NUL or an escape sequence does worse.
Ids the site file declares (sensors, vehicles, axles, pulses, devices, channels, detectors, the
site name) are refused when they hold such a character (:func:`unsafe_char`); names read from a
log, which any program may have written, are printed through :func:`shown`.
"""

from __future__ import annotations

import unicodedata

__all__ = ["id_error", "shown", "unsafe_char"]

#: Unicode categories that are not visible text: controls, format characters (which include
#: every bidirectional control: U+202A–202E, U+2066–2069, U+200E/F, and U+FEFF), line and
#: paragraph separators.
UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Zl", "Zp"})


def unsafe_char(text: str) -> str:
    """The first character of ``text`` a terminal would not show as itself, described as
    ``"U+202E (RIGHT-TO-LEFT OVERRIDE) at position 3"``; ``""`` when there is none."""
    for i, c in enumerate(text):
        # isprintable() also refuses unassigned code points and spaces other than U+0020
        if unicodedata.category(c) in UNSAFE_CATEGORIES or not c.isprintable():
            name = unicodedata.name(c, "a control character")
            return f"U+{ord(c):04X} ({name}) at position {i}"
    return ""


def shown(text: str) -> str:
    """``text`` with every character :func:`unsafe_char` would name written as a Python escape
    (``\\u202e``, ``\\x1b``), so what a log holds is printed, never obeyed."""
    if not unsafe_char(text):
        return text
    return "".join(c if not unsafe_char(c) else ascii(c)[1:-1] for c in text)


def id_error(ident: str) -> str:
    """Why ``ident`` cannot be an id (``""`` when it can): the reason every id check of the
    site file gives for a character a terminal would not show as itself."""
    bad = unsafe_char(ident)
    return (f"must be printable text without control, format or bidirectional characters; "
            f"{ident!a} holds {bad}" if bad else "")
