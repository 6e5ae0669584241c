"""Stitching history to live data (pipeline/core/history.py), with the order of arrival fixed by the test.

The real Zenoh path is in tests/test_transport.py; here the caches are a dict served by a query
function that the test releases when it chooses, so each interleaving that the network can
produce (history before live, live before history, a gap between them, a publisher first seen
late) is run exactly, every time.
"""

from __future__ import annotations

import threading
from urllib.parse import parse_qsl

from pipeline.core import history as hist

PREFIX = "bridgeid/a9"
KEY = f"{PREFIX}/raw/w%3As4"
OTHER = f"{PREFIX}/event"
S1, S2 = 0x1111, 0x2222


class Caches:
    """Publishers' caches: {(stream, key): [seq, ...]} served like HistoryCache does; every query
    but the first (everything, ``None``) waits for ``release`` and is recorded. ``first``: what
    the first query finds instead (the caches as they were when it reached them)."""

    def __init__(self, held: dict[tuple[int, str], list[int]],
                 first: dict[tuple[int, str], list[int]] | None = None) -> None:
        self.held = held
        self.first = first
        self.release = threading.Event()
        self.queries: list[str | None] = []

    def query(self, selector: str | None):
        if selector is None and self.first is not None:
            yield from Caches(self.first).answer(None)
            return
        self.queries.append(selector)
        assert self.release.wait(10)
        yield from self.answer(selector)

    def answer(self, selector: str | None):
        stream = lo = hi = None
        key = None
        if selector is not None:
            path, params = selector.split("?", 1)
            p = dict(parse_qsl(params, separator=";"))
            stream, lo, hi = int(p["stream"], 16), int(p["from"]), int(p["to"])
            key = PREFIX + path[len(hist.history_prefix(PREFIX)):]
        for (s, k), seqs in self.held.items():
            if selector is None or (s == stream and k == key):
                for q in seqs:
                    if selector is None or lo <= q < hi:
                        yield k, s, q, ("hist", k, q)


def tracker(caches: Caches, history: bool = True):
    out: list[tuple[str, int, bool]] = []
    tr = hist.StreamTracker(lambda m, h: out.append((m[1], m[2], h)), caches.query, PREFIX,
                            history=history)
    return tr, out


def seqs(out, key=KEY):
    return [q for k, q, _ in out if k == key]


def test_history_then_live_once_each_in_order() -> None:
    caches = Caches({(S1, KEY): list(range(5, 10)), (S1, OTHER): [0, 1]})
    tr, out = tracker(caches)
    tr.start()
    for q in (8, 9, 10, 11):  # live overlaps the cache: 8 and 9 come twice
        tr.live(KEY, S1, q, ("live", KEY, q))
    assert out == [] and not tr.complete.is_set()  # live is held while catching up
    caches.release.set()
    assert tr.complete.wait(10)
    assert seqs(out) == list(range(5, 12)) and seqs(out, OTHER) == [0, 1]
    # where history and live overlap (8, 9) the live copy is delivered
    assert [h for k, _, h in out if k == KEY] == [True] * 3 + [False] * 4
    assert tr.catch_up_delivered == len(out) == 9 and tr.missed == 0
    assert caches.queries == [None]  # no gap: one query
    tr.live(KEY, S1, 12, ("live", KEY, 12))
    tr.live(KEY, S1, 11, ("live", KEY, 11))  # a duplicate is dropped
    assert seqs(out)[-1] == 12 and tr.duplicates == 1


def test_gap_between_history_and_live_is_asked_for_exactly() -> None:
    # The cache answered 0..9 first (10..14 were published after it answered, before the
    # subscription reached the publisher) ...
    caches = Caches({(S1, KEY): list(range(20))}, first={(S1, KEY): list(range(10))})
    tr, out = tracker(caches)
    tr.live(KEY, S1, 15, ("live", KEY, 15))  # ... and live began at 15
    tr.start()
    caches.release.set()
    assert tr.complete.wait(10)
    assert caches.queries == [(f"{hist.history_prefix(PREFIX)}/raw/w%3As4?stream={S1:016x};"
                              f"from=10;to=15")]
    assert seqs(out) == list(range(16)) and tr.missed == 0


def test_gap_no_cache_can_fill_is_counted_missed() -> None:
    caches = Caches({(S1, KEY): list(range(10))})
    caches.release.set()
    tr, out = tracker(caches)
    tr.live(KEY, S1, 15, ("live", KEY, 15))
    tr.start()
    assert tr.complete.wait(10)
    assert seqs(out) == list(range(10)) + [15] and tr.missed == 5


def test_publisher_first_seen_after_the_catch_up_is_asked_for_what_came_before() -> None:
    caches = Caches({(S2, KEY): list(range(30))}, first={})  # not reachable at first
    tr, out = tracker(caches)
    tr.start()
    assert tr.complete.wait(10) and out == []
    tr.live(KEY, S2, 30, ("live", KEY, 30))
    tr.live(KEY, S2, 31, ("live", KEY, 31))
    assert out == []  # held until its cache answers
    caches.release.set()
    pause = threading.Event()
    for _ in range(1000):  # the fill runs on its own thread: poll its result, bounded
        if len(out) == 32:
            break
        pause.wait(0.01)
    assert seqs(out) == list(range(32)) and tr.missed == 0
    assert caches.queries == [(f"{hist.history_prefix(PREFIX)}/raw/w%3As4?stream={S2:016x};"
                              f"from=0;to=30")]


def test_live_gap_is_filled_from_the_cache_in_order() -> None:
    """A link that dropped and came back: 3..6 never arrived live; the stream is held, the cache
    is asked for exactly 3..6, and the stream goes on in order, nothing missed."""
    caches = Caches({(S1, KEY): list(range(20))}, first={})
    tr, out = tracker(caches)
    tr.start()
    assert tr.complete.wait(10)
    for q in (0, 1, 2, 7, 8):
        tr.live(KEY, S1, q, ("live", KEY, q))
    tr.live(OTHER, S2, 0, ("live", OTHER, 0))  # another stream is not held
    assert seqs(out) == [0, 1, 2] and seqs(out, OTHER) == [0]
    caches.release.set()
    pause = threading.Event()
    for _ in range(1000):
        if len(seqs(out)) == 9:
            break
        pause.wait(0.01)
    assert seqs(out) == list(range(9)) and tr.missed == 0 and tr.recovered == 4
    assert caches.queries == [(f"{hist.history_prefix(PREFIX)}/raw/w%3As4?stream={S1:016x};"
                              f"from=3;to=7")]
    tr.live(KEY, S1, 9, ("live", KEY, 9))  # live again, not held
    assert seqs(out)[-1] == 9


def test_without_history_live_gaps_are_counted_and_rejects_are_not() -> None:
    caches = Caches({})
    tr, out = tracker(caches, history=False)
    assert tr.complete.is_set()
    tr.live(KEY, S1, 7, ("live", KEY, 7))  # the first one seen: no gap before it
    tr.live(KEY, S1, 8, None)  # rejected by the subscriber: takes its number, not delivered
    tr.live(KEY, S1, 9, ("live", KEY, 9))
    tr.live(KEY, S1, 12, ("live", KEY, 12))
    tr.live(KEY, S2, 0, ("live", KEY, 0))  # another publisher on the same key: its own stream
    assert seqs(out) == [7, 9, 12, 0] and tr.missed == 2 and caches.queries == []


def test_header_round_trip() -> None:
    class Att:
        def __init__(self, b: bytes) -> None:
            self.b = b

        def to_bytes(self) -> bytes:
            return self.b

    assert hist.parse_header(Att(hist.header(2**64 - 1, 5))) == (2**64 - 1, 5)
    assert hist.parse_header(None) is None and hist.parse_header(Att(b"short")) is None


def test_caches_stay_within_their_byte_bound_newest_kept() -> None:
    """At 10 M samples/s the 60 s of history a publisher keeps by default would be 4.8 GB: the
    caches hold at most max_bytes, dropping the oldest of the key that sends, then of the
    others, each key keeping its newest message."""
    caches = hist.BoundedCaches(max_bytes=10_000)
    caches.add_key(KEY, hist._Cached("h/raw", None, depth=1000))
    caches.add_key(OTHER, hist._Cached("h/event", None, depth=1000))
    for seq in range(3):
        caches.append(OTHER, seq, b"e" * 100)
    for seq in range(100):
        caches.append(KEY, seq, b"x" * 1000)
        assert caches.bytes <= 10_000
        assert caches.bytes == sum(len(d) for c in caches.keys.values() for _, d in c.entries)
    raw = [s for s, _ in caches.keys[KEY].entries]
    assert raw == list(range(91, 100))  # the newest that fit beside the events
    assert [s for s, _ in caches.keys[OTHER].entries] == [0, 1, 2]
    assert caches.dropped == 91
    # One message larger than the bound: the other keys give way down to their newest.
    caches.append(KEY, 100, b"y" * 12_000)
    assert [s for s, _ in caches.keys[KEY].entries] == [100]
    assert [s for s, _ in caches.keys[OTHER].entries] == [2]
    # The depth still drops the oldest on its own, with the bytes kept right.
    small = hist.BoundedCaches(max_bytes=10**6)
    small.add_key(KEY, hist._Cached("h/raw", None, depth=2))
    for seq in range(5):
        small.append(KEY, seq, b"z" * 10)
    assert [s for s, _ in small.keys[KEY].entries] == [3, 4] and small.bytes == 20
    assert small.dropped == 0
