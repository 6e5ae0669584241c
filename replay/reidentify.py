"""Re-identify an MCAP log in-process: the logged raw blocks and events, in log-time order (the
order the live pipeline received them), through the same :class:`PassagePipeline`.

Since the streaming stages do not depend on how the stream was cut and the identification is the
same function, re-identifying a log reproduces the results it holds; :func:`compare_results`
says by how much: zero on the machine that recorded it, rounding on another
(:data:`REPRODUCED_RTOL`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pipeline.core.errors import LogError
from pipeline.core.site.config import SiteConfig, parse_site
from pipeline.stream.identifier import PassagePipeline
from pipeline.stream.live_series import LiveSeries
from replay.reader import foreign_topics, open_log

#: Result fields compared between a log and its re-identification.
COMPARED = ("EI", "EI_std")
#: Largest relative difference of a reproduced result, per stage. On another CPU the same
#: arithmetic is rounded differently: OpenBLAS picks its kernels by CPU (the golden log came back
#: 1.05e-15 apart with this machine's, and exactly with ``OPENBLAS_CORETYPE=SkylakeX``). An
#: identification is linear algebra: 1e-12 is a thousand times that rounding and 10⁹ times below
#: any σ. The loop's fits stop within their tolerance (xtol 1e-7) and its σ comes from a
#: finite-difference Jacobian, which magnify the last bit: a log whose loop fitted a time_lag
#: came back 1.5e-11 apart in EI and up to 1.5e-8 in EI_std across three OpenBLAS kernels, so a
#: diagnosis is reproduced within 1e-6. Unknown stages take the identification's tolerance.
REPRODUCED_RTOL = {"identify": 1e-12, "diagnosis": 1e-6}
#: The kinds of message a re-identification reads.
READ_KINDS = ("raw", "frame", "event", "result")


@dataclass(frozen=True)
class Reidentification:
    """Results recomputed from a log, the results logged in it, and the site used."""

    site: SiteConfig
    results: list[dict]
    logged: list[dict]
    messages: int
    series: LiveSeries | None = None  # the re-identified passages' series (with its members)


def log_site(path: str, site: SiteConfig | None = None) -> SiteConfig:
    """The site of a log: the given one, else the configuration stored in the log."""
    if site is not None:
        return site
    with open_log(path) as log:
        text = log.metadata.site_config_text
    if not text:
        raise LogError(f"{path}: the log stores no site configuration; pass --config SITE.toml")
    return parse_site(text, f"{path} (stored site configuration)", check_files=False)


def reidentify(path: str, site: SiteConfig | None = None, *,
               on_result: Callable[[dict], None] | None = None,
               progress: Callable[[int, int], None] | None = None,
               diagnose: bool = True, series: LiveSeries | None = None) -> Reidentification:
    """Feed the log's raw blocks and events to a fresh pipeline; collect its results.

    diagnose=False skips closing the loop (seconds per passage); the logged diagnoses are then
    left out of ``logged``, so :func:`compare_results` compares the identifications only.
    series: the series the diagnosed passages join (default: the pipeline's own)."""
    site = log_site(path, site)
    pipe = PassagePipeline(site, on_result=on_result, diagnose=diagnose, series=series)
    logged: list[dict] = []
    n = 0
    with open_log(path) as log:
        foreign = foreign_topics(log.metadata, READ_KINDS)
        if foreign:
            raise LogError(f"{path}: {'; '.join(foreign[:3])}"
                           f"{f' and {len(foreign) - 3} more' if len(foreign) > 3 else ''}: "
                           "not a log bridgeid can re-identify (its messages would be skipped)")
        total = log.metadata.message_count
        for msg in log.messages(kinds=READ_KINDS):
            n += 1
            if msg.kind == "raw":
                pipe.feed_block(msg.decoded)
            elif msg.kind == "frame":
                pipe.feed_frame(msg.decoded)
            elif msg.kind == "event":
                pipe.feed_event(msg.decoded)
            elif diagnose or msg.decoded.get("stage") != "diagnosis":
                logged.append(msg.decoded)
            if progress is not None and n % 5000 == 0:
                progress(n, total)
    return Reidentification(site, pipe.results, logged, n, pipe.series)


def reproduced(diffs: dict[str, float]) -> bool:
    """Whether :func:`compare_stages` differences are a reproduction (up to rounding)."""
    strict = REPRODUCED_RTOL["identify"]
    return all(d <= REPRODUCED_RTOL.get(stage, strict) for stage, d in diffs.items())


def describe_reproduction(diffs: dict[str, float]) -> str:
    """``yes``, ``yes (to rounding: …)`` or ``no (…)`` for :func:`compare_stages` figures."""
    if not any(diffs.values()):
        return "yes"
    detail = ", ".join(f"{stage} {d:.3g}" for stage, d in diffs.items() if d)
    return f"{'yes (to rounding: ' if reproduced(diffs) else 'no ('}max rel. diff {detail})"


def compare_results(new: list[dict], logged: list[dict]) -> float:
    """Largest relative difference of EI and EI_std between matching passages (0 = identical);
    inf when the passages differ in number or status."""
    return max(compare_stages(new, logged).values(), default=0.0)


def compare_stages(new: list[dict], logged: list[dict]) -> dict[str, float]:
    """:func:`compare_results` per stage (``identify``, ``diagnosis``), for
    :func:`reproduced`; ``{"passages": inf}`` when they differ in number or status."""
    differ = {"passages": float("inf")}
    if len(new) != len(logged):
        return differ

    def key(r):
        return (r.get("passage", 0), r.get("stage", ""))

    # Match by passage and stage: live diagnoses run on a worker, so a passage's diagnosis may
    # be logged after the next passage's identification.
    worst: dict[str, float] = {}
    for a, b in zip(sorted(new, key=key), sorted(logged, key=key)):
        if a.get("status") != b.get("status") or a.get("stage") != b.get("stage"):
            return differ
        stage = str(a.get("stage", ""))
        worst.setdefault(stage, 0.0)
        for field in COMPARED:
            x, y = a.get(field), b.get(field)
            if x is None and y is None:
                continue
            if x is None or y is None:
                return differ
            worst[stage] = max(worst[stage], abs(x - y) / max(abs(y), 1e-300))
    return worst
