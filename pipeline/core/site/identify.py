"""The ``[identify]`` table of a site file: which parameters to identify and the window rules."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table


@dataclass(frozen=True)
class IdentifyOptions:
    """How to identify. parameters: ``EI`` (one EI), ``EI_span`` (one per span),
    ``EI_segment`` (one per [[structure.segments]] plus the rest), ``k_v:<i>`` (support i's
    vertical spring), ``k_r:<i>``, ``eta`` (lateral factor)."""

    parameters: tuple[str, ...] = ("EI",)
    pre_window: float = 4.0  # s of quiet data before onset used for the baseline
    onset_k: float = 6.0  # onset when |y − baseline| > onset_k·σ
    decay_k: float = 3.0  # decayed when the envelope < decay_k·σ ...
    hold_periods: float = 5.0  # ... for this many fundamental periods
    max_duration: float = 600.0  # s, a passage longer than this times out


IDENTIFY = declare(
    "identify", "What to identify, and the rules that find a passage's window.",
    Key("parameters", list, ("EI",), doc="EI, EI_span (one per span), EI_segment, eta, "
        "k_v:<support index>, k_r:<support index>"),
    Key("pre_window", NUM, 4.0, "s", positive=True, doc="quiet data before onset (baseline)"),
    Key("onset_k", NUM, 6.0, positive=True, doc="onset when |y − baseline| > onset_k·σ"),
    Key("decay_k", NUM, 3.0, positive=True, doc="decayed when the envelope < decay_k·σ …"),
    Key("hold_periods", NUM, 5.0, positive=True, doc="… for this many fundamental periods"),
    Key("max_duration", NUM, 600.0, "s", positive=True,
        doc="a passage longer than this times out"),
)


def parse_identify(raw: dict, top: Table, where: str, n_supports: int) -> IdentifyOptions:
    """The ``[identify]`` table of a site file (defaults when absent); ``n_supports`` bounds
    the support indices of ``k_v:<i>``/``k_r:<i>``."""
    ident = IdentifyOptions()
    if "identify" in raw:
        t = Table(top.get("identify", dict), where, "identify")
        values = {k.name: t.get(k.name) for k in IDENTIFY.keys}
        for i, p in enumerate(values["parameters"]):
            if not isinstance(p, str) or not _valid_parameter(p, n_supports):
                t.fail(f"identify.parameters[{i}]", f"unknown parameter {p!r} (expected EI, "
                       f"EI_span, EI_segment, eta, k_v:<support index>, k_r:<support index>)")
        values["parameters"] = tuple(values["parameters"])
        ident = IdentifyOptions(**values)
        t.done()
    top.seen.add("identify")
    return ident


def _valid_parameter(p: str, n_supports: int) -> bool:
    if p in ("EI", "EI_span", "EI_segment", "eta"):
        return True
    kind, _, idx = p.partition(":")
    return kind in ("k_v", "k_r") and idx.isdigit() and int(idx) < n_supports
