"""Re-identify an MCAP log in-process: the logged raw blocks and events, in log-time order (the
order the live pipeline received them), through the same :class:`PassagePipeline`.

Since the streaming stages do not depend on how the stream was cut and the identification is the
same function, re-identifying a log reproduces the results it holds; :func:`compare_results`
says by how much: zero on the machine that recorded it, rounding on another
(:data:`REPRODUCED_RTOL`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pipeline.core.errors import LogError
from pipeline.core.site.config import SiteConfig, parse_site
from pipeline.core.text import shown
from pipeline.core.topics import TOPICS
from pipeline.service.recorder import METADATA_NAME
from pipeline.stream.identifier import PassagePipeline
from pipeline.stream.live_series import LiveSeries
from replay.reader import LogMetadata, describe_contents, foreign_topics, open_log

#: Result fields compared between a log and its re-identification.
COMPARED = ("EI", "EI_std")
#: Largest relative difference of a reproduced result, per stage. On another CPU the same
#: arithmetic is rounded differently (OpenBLAS picks its kernels by CPU). An identification is
#: linear algebra: 1e-12 is far above that rounding and far below any σ. The loop's fits stop
#: within their tolerance (xtol 1e-7) and its σ comes from a finite-difference Jacobian, which
#: magnify the last bit, so a diagnosis is reproduced within 1e-6. Unknown stages take the
#: identification's tolerance.
REPRODUCED_RTOL = {"identify": 1e-12, "diagnosis": 1e-6}
#: The kinds of message a re-identification reads.
READ_KINDS = ("raw", "frame", "event", "result")


#: The kinds of message that carry samples: a log without any is not one to re-identify.
SAMPLE_KINDS = ("raw", "frame")


@dataclass(frozen=True)
class Reidentification:
    """Results recomputed from a log, the results logged in it, and the site used.

    Attributes
    ----------
    site : SiteConfig
        The site the log was re-identified with.
    results : list of dict
        The recomputed result messages, in the order published.
    logged : list of dict
        The result messages the log holds (without its diagnoses when not diagnosing).
    messages : int
        Messages read.
    series : LiveSeries or None
        The re-identified passages' series (with its members).
    backwards : str
        What :class:`BackwardsTimes` found (one sentence, ``""`` when the sample times of
        every topic run forwards).
    """

    site: SiteConfig
    results: list[dict]
    logged: list[dict]
    messages: int
    series: LiveSeries | None = None  # the re-identified passages' series (with its members)
    backwards: str = ""


def require_bridgeid(metadata: LogMetadata) -> None:
    """Refuse a log bridgeid did not write, or one without samples: re-identifying it would
    find nothing and look like success.

    Parameters
    ----------
    metadata : LogMetadata

    Raises
    ------
    LogError
        A topic named as bridgeid's whose schema or encoding is not
        (:func:`replay.reader.foreign_topics`), or no topic of a sample kind
        (``/raw/<channel>`` as ``bridgeid.SampleBlock``, ``/frame/<device>``) with bridgeid's
        schema and encoding; the message says what the file holds instead
        (:func:`replay.reader.describe_contents`).
    """
    foreign = foreign_topics(metadata, READ_KINDS)
    if foreign:
        raise LogError(f"{metadata.path}: {'; '.join(foreign[:3])}"
                       f"{f' and {len(foreign) - 3} more' if len(foreign) > 3 else ''}: "
                       "not a log bridgeid can re-identify (its messages would be skipped)")
    if any(info.kind in SAMPLE_KINDS for info in metadata.topics.values()):
        return
    what = ("a bridgeid log with no samples" if METADATA_NAME in metadata.extra
            else "not a bridgeid log")
    raise LogError(f"{metadata.path}: {what}: no topic /raw/<channel> with schema "
                   f"{TOPICS['raw'].schema_name!r} or /frame/<device> with schema "
                   f"{TOPICS['frame'].schema_name!r}; it holds {describe_contents(metadata)}")


def log_site(path: str, site: SiteConfig | None = None) -> SiteConfig:
    """The site of a log: the given one, else the configuration stored in the log.

    Parameters
    ----------
    path : str
        The MCAP log.
    site : SiteConfig, optional
        Returned as given when not None (the log is not opened).

    Returns
    -------
    SiteConfig

    Raises
    ------
    LogError
        The log cannot be read, is not bridgeid's (:func:`require_bridgeid`), or stores no
        site configuration.
    ConfigError
        The stored configuration does not validate.
    """
    if site is not None:
        return site
    with open_log(path) as log:
        require_bridgeid(log.metadata)
        text = log.metadata.site_config_text
    if not text:
        raise LogError(f"{path}: the log stores no site configuration; pass --config SITE.toml")
    return parse_site(text, f"{path} (stored site configuration)", check_files=False)


class BackwardsTimes:
    """Sample times that run backwards through a log, topic by topic, in the order the messages
    are fed (log-time order): a block whose first sample is earlier than the start of the block
    of its topic fed before it. The streaming stages take such a block as a restart, so the
    passages around it are lost; this says where and by how much instead of a bare "not
    reproduced".

    Parameters
    ----------
    origin_ns : int
        The log's first log time, integer ns (messages say how far into the log, in s).
    """

    def __init__(self, origin_ns: int = 0) -> None:
        self.origin_ns = origin_ns  # the log's first log time, ns
        self._last: dict[str, int] = {}
        self.count = 0
        self.first: tuple[str, int, int, int] | None = None  # topic, message, log time, step
        self.largest_ns = 0

    def see(self, topic: str, index: int, log_time_ns: int, start_ns: int) -> None:
        """Note one message.

        Parameters
        ----------
        topic : str
        index : int
            Its number in feed order (1-based).
        log_time_ns : int
            Its log time, integer ns.
        start_ns : int
            Its first sample's time, integer ns.
        """
        last = self._last.get(topic)
        self._last[topic] = start_ns
        if last is None or start_ns >= last:
            return
        self.count += 1
        self.largest_ns = max(self.largest_ns, last - start_ns)
        if self.first is None:
            self.first = (topic, index, log_time_ns, last - start_ns)

    def text(self) -> str:
        """One sentence (``""`` when every topic's times run forwards)."""
        if self.first is None:
            return ""
        topic, index, at, step = self.first
        return (f"sample times run backwards {self.count} time(s): first on topic "
                f"{shown(repr(topic))} at message {index} (log time {at} ns, "
                f"{(at - self.origin_ns) / 1e9:.6g} s into the log), a block starting "
                f"{step / 1e9:.6g} s "
                f"before the one fed before it (largest step back {self.largest_ns / 1e9:.6g} "
                "s); the log was written out of order or its times were rewritten")


def reidentify(path: str, site: SiteConfig | None = None, *,
               on_result: Callable[[dict], None] | None = None,
               progress: Callable[[int, int], None] | None = None,
               diagnose: bool = True, series: LiveSeries | None = None) -> Reidentification:
    """Feed the log's raw blocks, frames and events, in log-time order, to a fresh
    :class:`PassagePipeline`; collect its results.

    Parameters
    ----------
    path : str
        The MCAP log.
    site : SiteConfig, optional
        The site; default the one stored in the log.
    on_result : callable, optional
        Called with each recomputed result dict as it is published.
    progress : callable, optional
        Called as ``progress(messages read, messages in the log)`` every 5000 messages.
    diagnose : bool
        Close the loop on every passage; False skips it and leaves the logged diagnoses out
        of ``logged``, so :func:`compare_results` compares the identifications only.
    series : LiveSeries, optional
        The series the diagnosed passages join; default the pipeline's own.

    Returns
    -------
    Reidentification

    Raises
    ------
    LogError
        The log cannot be read or is not bridgeid's (:func:`require_bridgeid`), or stores no
        site and none is given.
    DataError
        A message that does not decode.
    """
    if site is not None:  # else log_site refuses a log that is not bridgeid's
        with open_log(path) as log:
            require_bridgeid(log.metadata)
    site = log_site(path, site)
    pipe = PassagePipeline(site, on_result=on_result, diagnose=diagnose, series=series)
    logged: list[dict] = []
    n = 0
    with open_log(path) as log:
        backwards = BackwardsTimes(log.metadata.start_ns)
        total = log.metadata.message_count
        for msg in log.messages(kinds=READ_KINDS):
            n += 1
            if msg.kind == "raw":
                backwards.see(msg.topic, n, msg.log_time_ns, msg.decoded.start_ns)
                pipe.feed_block(msg.decoded)
            elif msg.kind == "frame":
                backwards.see(msg.topic, n, msg.log_time_ns, msg.decoded.start_ns)
                pipe.feed_frame(msg.decoded)
            elif msg.kind == "event":
                pipe.feed_event(msg.decoded)
            elif diagnose or msg.decoded.get("stage") != "diagnosis":
                logged.append(msg.decoded)
            if progress is not None and n % 5000 == 0:
                progress(n, total)
    return Reidentification(site, pipe.results, logged, n, pipe.series, backwards.text())


def reproduced(diffs: dict[str, float]) -> bool:
    """Whether :func:`compare_stages` differences are a reproduction (up to rounding).

    Parameters
    ----------
    diffs : dict of str to float
        Per stage, the largest relative difference.

    Returns
    -------
    bool
        True when every stage is within its :data:`REPRODUCED_RTOL` (an unknown stage: the
        identification's).
    """
    strict = REPRODUCED_RTOL["identify"]
    return all(d <= REPRODUCED_RTOL.get(stage, strict) for stage, d in diffs.items())


def describe_reproduction(diffs: dict[str, float]) -> str:
    """Say whether :func:`compare_stages` differences are a reproduction.

    Parameters
    ----------
    diffs : dict of str to float
        Per stage, the largest relative difference.

    Returns
    -------
    str
        ``"yes"`` (no difference), ``"yes (to rounding: …)"`` or ``"no (…)"`` with the
        differences per stage.
    """
    if not any(diffs.values()):
        return "yes"
    detail = ", ".join(f"{stage} {d:.3g}" for stage, d in diffs.items() if d)
    return f"{'yes (to rounding: ' if reproduced(diffs) else 'no ('}max rel. diff {detail})"


def compare_results(new: list[dict], logged: list[dict]) -> float:
    """The largest relative difference of EI and EI_std between matching results.

    Parameters
    ----------
    new, logged : list of dict
        Result messages, recomputed and logged.

    Returns
    -------
    float
        0 when identical; inf when the results differ in number, stage or status.
    """
    return max(compare_stages(new, logged).values(), default=0.0)


def compare_stages(new: list[dict], logged: list[dict]) -> dict[str, float]:
    """:func:`compare_results` per stage, for :func:`reproduced`; results matched by passage
    and stage.

    Parameters
    ----------
    new, logged : list of dict
        Result messages, recomputed and logged.

    Returns
    -------
    dict of str to float
        Per stage (``identify``, ``diagnosis``), the largest relative difference;
        ``{"passages": inf}`` when they differ in number, stage or status.
    """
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
            worst[stage] = max(worst[stage], _relative(x, y))
    return worst


def _relative(x: float, y: float) -> float:
    """|x - y| / |y|; 0 for equal values (infinities included), inf when either is NaN or
    infinite otherwise: a NaN would compare as no difference at all."""
    if x == y:
        return 0.0
    if not (math.isfinite(x) and math.isfinite(y)):
        return math.inf
    return abs(x - y) / max(abs(y), 1e-300)


#: Units of the compared fields, for the messages of :func:`explain_differences`.
_UNITS = {"EI": "N m²", "EI_std": "N m²"}


def _name(r: dict) -> str:
    """A result as the messages name it: ``passage 3 identify`` (text from the log escaped)."""
    return shown(f"passage {r.get('passage', '?')} {r.get('stage') or '(no stage)'}")


def explain_differences(new: list[dict], logged: list[dict], most: int = 5) -> list[str]:
    """Why :func:`compare_stages` found the logged results not reproduced, one sentence per
    result (at most ``most``, then how many more): a result logged and not found again, one
    found and not logged, a status that differs, or a compared field whose relative difference
    exceeds its stage's tolerance (:data:`REPRODUCED_RTOL`) with both values and units.
    Results are matched by passage and stage.

    Parameters
    ----------
    new, logged : list of dict
        Result messages, recomputed and logged.
    most : int
        The most sentences listed before "and N more difference(s)".

    Returns
    -------
    list of str
        Empty when nothing differs beyond tolerance.
    """
    def key(r):
        return (r.get("passage", 0), r.get("stage", ""))

    def status(r):
        why = f": {r.get('reason')}" if r.get("reason") else ""
        return shown(f"{r.get('status')!r}{why}")

    out: list[str] = []
    mine = {key(r): r for r in new}
    theirs = {key(r): r for r in logged}
    for k in sorted(theirs.keys() - mine.keys(), key=str):
        out.append(f"{_name(theirs[k])}: logged ({status(theirs[k])}), not found again by the "
                   f"re-identification ({len(new)} result(s) against {len(logged)} logged)")
    for k in sorted(mine.keys() - theirs.keys(), key=str):
        out.append(f"{_name(mine[k])}: found by the re-identification ({status(mine[k])}), not "
                   "in the log")
    for k in sorted(mine.keys() & theirs.keys(), key=str):
        a, b = mine[k], theirs[k]
        if a.get("status") != b.get("status"):
            out.append(f"{_name(b)}: status {status(b)} logged, {status(a)} recomputed")
            continue
        tol = REPRODUCED_RTOL.get(str(a.get("stage", "")), REPRODUCED_RTOL["identify"])
        for field in COMPARED:
            x, y = a.get(field), b.get(field)
            if x is None and y is None:
                continue
            unit = _UNITS.get(field, "")
            if x is None or y is None:
                out.append(f"{_name(b)}: {field} {y!r} logged, {x!r} recomputed")
                continue
            rel = _relative(x, y)
            if rel > tol:
                out.append(f"{_name(b)}: {field} = {y:.10g} {unit} logged, {x:.10g} {unit} "
                           f"recomputed (rel. diff {rel:.3g} > {tol:g})")
    if len(out) > most:
        out = [*out[:most], f"and {len(out) - most} more difference(s)"]
    return out
