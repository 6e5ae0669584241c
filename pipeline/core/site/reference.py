"""The site file's reference page, rendered from its schema (:mod:`.schema`).

``python -m pipeline.core.site.reference > docs/site-file.md`` writes it; a test fails when the
committed page differs from :func:`render`.
"""

from __future__ import annotations

import sys

# Importing the reader registers every table's declaration (each module declares its own).
import pipeline.core.site.config  # noqa: F401
from pipeline.core.site.schema import REQUIRED, SCHEMA, Key, TableSpec, kind_name

_INTRO = """\
# The site file

One TOML file describes a bridge, its sensors, the vehicles of a test, the acquisition devices
and how the runs are transported, logged and viewed. Every command reads the whole file and
refuses it before anything starts if a key is unknown (the closest allowed key is named), a
value has the wrong type, sign or range, or a required key is missing; every error reads
`<file>: <key path>: <why>`.

Numbers are SI unless the unit column says otherwise. A number may also be written as a string
with its unit, `speed = "20 km/h"`, `load = "152 kN"`, `x = "1500 mm"`: it is converted (by
pint) to the key's unit and echoed as a note (`note: site.toml: vehicles[0].speed = '20 km/h'
read as 5.55556 m/s`); a unit of another dimension is refused with the conversion shown. A plain
vehicle speed above 50 m/s is refused as a speed written in km/h; a vehicle truly that fast is
written with its unit (`"72 m/s"`).

*Generated from the schema (`pipeline/core/site/schema.py` and the declarations beside each
table's parser) by `python -m pipeline.core.site.reference > docs/site-file.md`; do not edit.*
"""


#: The page's order of the tables (a table declared elsewhere follows them)
ORDER = ("", "site", "structure", "structure.supports", "structure.segments", "sensors",
         "vehicles", "vehicles.axles", "pulses", "axle_detectors", "identify", "devices",
         "devices.channels", "devices.bus_options", "devices.frame", "devices.frame.fields",
         "zenoh", "zenoh.tls", "zenoh.auth", "import", "import.columns",
         "import.columns.<column>", "live_view", "logging", "simulation")


def render() -> str:
    """The reference page (Markdown) of every table and key of the site file."""
    names = [n for n in ORDER if n in SCHEMA] + [n for n in SCHEMA if n not in ORDER]
    return "\n".join([_INTRO] + [_table(SCHEMA[n]) for n in names])


def _table(spec: TableSpec) -> str:
    lines = [f"## `{spec.header}`" if spec.name else "## Top level", "", spec.doc, ""]
    if spec.open:
        lines += [f"Its keys are free: each names {spec.open}.", ""]
        return "\n".join(lines)
    variant = bool(spec.variant)
    head = ["key", "type", "unit", "default", "allowed"] + (["for"] if variant else []) + [
        "description"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for k in spec.keys:
        row = [f"`{k.name}`", _type(k), k.unit_text(), _default(k), _allowed(k)]
        if variant:
            row.append(", ".join(k.when) if k.when else "all")
        row.append(_cell(k.doc))
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    return "\n".join(lines)


def _type(k: Key) -> str:
    return kind_name(k.kinds).replace("an ", "").replace("a ", "")


def _default(k: Key) -> str:
    if k.default_doc:
        return _cell(k.default_doc)
    if k.default is REQUIRED:
        return "**required**"
    return _cell(_toml(k.default)) if k.default is not None else "—"


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "`true`" if v else "`false`"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, (list, tuple)):
        return "`[" + ", ".join(_toml(x).strip("`") for x in v) + "]`"
    if isinstance(v, dict):
        return "`{}`" if not v else f"`{v!r}`"
    if isinstance(v, float):
        return f"`{v:g}`"
    return f"`{v}`"


def _allowed(k: Key) -> str:
    out = []
    if k.choices:
        out.append(", ".join(_toml(c) for c in k.choices))
    if k.range is not None:
        out.append(f"[{k.range[0]:g}, {k.range[1]:g}]")
    if k.positive:
        out.append("> 0")
    if k.nonneg:
        out.append("≥ 0")
    if k.requires:
        out.append(f"only with `{k.requires[0]} = \"{k.requires[1]}\"`")
    return _cell("; ".join(out))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def main() -> int:
    """Write the reference page to standard output."""
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    sys.exit(main())
