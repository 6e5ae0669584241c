"""What the streaming identifier publishes on ``…/result``: one typed result per passage and stage.

Every passage gets a number (one sequence for every outcome, so no two share one) and at least
one result: ``stage = "identify"`` as soon as its window has decayed (``ok`` or ``timed_out``
with the identification's keys, or ``failed`` / ``aborted`` with the reason), then, when the
loop is closed, ``stage = "diagnosis"`` (``ok`` with the diagnosis's keys, ``failed``, or
``skipped`` when the pipeline stopped first). A passage aborted before it had a complete window
(a block the stages refused, a detector abort) has no stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.stream.windows import CompletedPassage


@dataclass(frozen=True)
class PassageResult:
    """One message on ``…/result``; :meth:`to_json` is what is published and logged.

    passage: the passage's number; site: the site's name; status: ``ok`` | ``timed_out`` |
    ``failed`` | ``aborted`` | ``skipped``; stage: ``identify`` | ``diagnosis`` | None;
    reason: why, for failed, aborted and skipped; t0_ns: time of the passage's first sample, ns;
    window_ns: its window (start, onset, decay, end; ns); body: the stage's own keys
    (``Identification.to_json()`` and the vehicles, ``Diagnosis.to_json()`` and the trend, or
    where an aborted passage had got to).
    """

    passage: int
    site: str
    status: str
    stage: str | None = None
    reason: str | None = None
    t0_ns: int | None = None
    window_ns: dict[str, int] | None = None
    body: dict[str, Any] = field(default_factory=dict)

    @property
    def identified(self) -> bool:
        """An identification to close the loop on (ok or timed out)."""
        return self.stage == "identify" and self.status in ("ok", "timed_out")

    def to_json(self) -> dict[str, Any]:
        """passage, site, then the fields that are set, then the body's keys."""
        out: dict[str, Any] = {"passage": self.passage, "site": self.site}
        for key in ("stage", "status", "reason", "t0_ns", "window_ns"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        out.update(self.body)
        return out


def of_window(cp: CompletedPassage, passage: int, site: str, stage: str, status: str, *,
              reason: str | None = None, body: dict[str, Any] | None = None) -> PassageResult:
    """A result about a completed window: its first sample's time and its window attached."""
    return PassageResult(passage, site, status, stage, reason, cp.t0_ns, window_json(cp),
                         body or {})


def window_json(cp: CompletedPassage) -> dict[str, int]:
    """The passage's window in a result: start, onset, decay and end, ns."""
    w = cp.window
    return {"start": w.start_ns, "onset": w.onset_ns, "decay": w.decay_ns, "end": w.end_ns}
