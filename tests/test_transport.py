"""Zenoh transport: validated settings, safe configs, key mapping, two processes on loopback."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from pipeline.core import topics
from pipeline.core import transport as tr
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import ConfigError, DataError

WHERE = "sites/a9.toml"


# ------------------------------------------------------------------ settings and config


def test_parse_zenoh_valid() -> None:
    s = tr.parse_zenoh({"mode": "peer", "listen": ["tcp/127.0.0.1:7447"],
                        "connect": ["tcp/127.0.0.1:7448", "tcp/[::1]:7449"]}, WHERE)
    assert s == tr.ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:7447",),
                                 connect=("tcp/127.0.0.1:7448", "tcp/[::1]:7449"))
    c = tr.parse_zenoh({"mode": "client", "connect": ["tcp/10.1.2.3:7447"]}, WHERE)
    assert c.mode == "client" and c.listen == ()


@pytest.mark.parametrize("table,needle", [
    ({"listen": ["tcp/127.0.0.1:1"], "scouting": True}, "zenoh.scouting: unknown key"),
    ({"mode": "mesh", "listen": ["tcp/127.0.0.1:1"]}, "mode"),
    ({"listen": "tcp/127.0.0.1:1"}, "listen: expected a list"),
    ({"listen": ["tcp/0.0.0.0:7447"]}, "wildcard"),
    ({"listen": ["tcp/[::]:7447"]}, "wildcard"),
    ({"listen": ["tcp/127.0.0.1"]}, "'<proto>/<host>:<port>'"),
    ({"connect": ["ws/127.0.0.1:80"]}, "protocol"),
    ({"connect": ["tcp/127.0.0.1:70000"]}, "port"),
    ({"mode": "client"}, "client needs"),
    ({"mode": "router", "connect": ["tcp/127.0.0.1:1"]}, "router needs"),
    ({}, "peer needs"),
])
def test_parse_zenoh_errors_name_file_and_key(table: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        tr.parse_zenoh(table, WHERE)
    assert WHERE in str(info.value) and needle in str(info.value)


def test_make_config_is_loopback_only_without_multicast() -> None:
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    connect = tr.loopback_settings(port, listen=False)
    for s in (listen, connect):
        conf = tr.make_config(s)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        assert json.loads(conf.get_json("mode")) == "peer"
        assert json.loads(conf.get_json("listen/endpoints")) == list(s.listen)
        assert json.loads(conf.get_json("connect/endpoints")) == list(s.connect)
    # A connect-only peer must not fall back to Zenoh's default listen on every interface.
    assert json.loads(tr.make_config(connect).get_json("listen/endpoints")) == []
    with pytest.raises(ConfigError):
        tr.loopback_settings(listen=False)


# ------------------------------------------------------------------ keys


def test_key_helpers() -> None:
    assert tr.key_for("a9", "raw", "w:s4") == "bridgeid/a9/raw/w%3As4"
    assert tr.key_for("a9", "preview", "w:s4") == "bridgeid/a9/preview/w%3As4"
    assert tr.key_for("a9", "event") == "bridgeid/a9/event"
    assert tr.key_for("a9", "result") == "bridgeid/a9/result"
    assert tr.key_for("a9", "status") == "bridgeid/a9/status"
    assert tr.parse_key("bridgeid/a9/raw/w%3As4") == ("a9", "raw", "w:s4")
    assert tr.parse_key("bridgeid/a9/event") == ("a9", "event", "")
    for bad in ["other/a9/event", "bridgeid/a9/raw", "bridgeid/a9/event/x", "bridgeid/a9/zz",
                "bridgeid/a9/raw/w%3"]:
        with pytest.raises(DataError):
            tr.parse_key(bad)


@given(st.text(min_size=1, max_size=30))
def test_name_chunk_mapping_is_reversible_and_legal(name: str) -> None:
    chunk = tr.name_to_chunk(name)
    assert tr.chunk_to_name(chunk) == name
    assert "/" not in chunk and ":" not in chunk
    key = tr.key_for(name, "raw", name)
    zenoh.KeyExpr(key)  # raises on an illegal key
    assert tr.parse_key(key) == (name, "raw", name)


# ------------------------------------------------------------------ in-process pub/sub


@pytest.fixture
def peers():
    """A listening subscriber session and a connecting publisher session on loopback."""
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    a = tr.open_session(listen)
    b = tr.open_session(tr.loopback_settings(port, listen=False))
    try:
        yield a, b
    finally:
        b.close()
        a.close()
    assert a.is_closed() and b.is_closed()


def test_publish_all_kinds_to_callback(peers) -> None:
    sa, sb = peers
    got: list[tr.Received] = []
    done = threading.Event()

    def on_msg(m: tr.Received) -> None:
        got.append(m)
        if len(got) == 5:
            done.set()

    b = SampleBlock("w:s4", 10, 100.0, np.arange(20.0), 0, "m")
    e = Event("axle", 11, "det0", "x:T1", {"axle": 1}, b"\x00")
    with tr.Subscriber(sa, "a9", callback=on_msg) as sub, tr.Publisher(sb, "a9") as pub:
        for kind, channel in (("raw", "w:s4"), ("event", ""), ("result", ""), ("status", ""),
                              ("preview", "w:s4")):
            assert pub.wait_for_subscribers(kind, channel, timeout=10)
        sent = [pub.publish_block(b)]
        sent += [pub.publish_event(e), pub.publish_result({"EI": 1.0}),
                 pub.publish_status({"state": "ok"}), pub.publish_preview(b, 5)]
        assert done.wait(10), f"received {len(got)} of 5"
        assert sub.stats.rejected == 0
    assert [m.kind for m in got] == ["raw", "event", "result", "status", "preview"]
    assert [m.payload for m in got] == sent  # the bytes on Zenoh are the encoded bytes
    assert got[0].decoded.seq == 0 and np.array_equal(got[0].decoded.values, b.values)
    assert got[1].decoded == e and got[2].decoded == {"EI": 1.0}
    assert got[0].key == "bridgeid/a9/raw/w%3As4" and got[0].channel == "w:s4"
    assert pub.counts["raw"] == 1 and pub.counts["preview"] == 1


def test_subscriber_counts_undecodable_messages(peers) -> None:
    sa, sb = peers
    with tr.Subscriber(sa, "a9", maxsize=10) as sub, tr.Publisher(sb, "a9") as pub:
        assert pub.wait_for_subscribers("event", timeout=10)
        pub.publish_bytes("event", b"not json")
        pub.publish_event(Event("axle", 1))
        m = sub.get(timeout=10)
        assert m.kind == "event" and m.decoded.kind == "axle"
        assert sub.stats.rejected == 1 and "event" in sub.stats.last_error
        with pytest.raises(queue.Empty):
            sub.get(timeout=0.05)


def _collect(n: int):
    """A callback that keeps messages and sets an event once it has ``n`` raw blocks."""
    got: list[tr.Received] = []
    done = threading.Event()

    def on_msg(m: tr.Received) -> None:
        got.append(m)
        if sum(1 for g in got if g.kind == "raw") >= n:
            done.set()

    return got, done, on_msg


def _block(i: int, channel: str = "w:s4") -> SampleBlock:
    # 100 samples at 1 kHz: 0.1 s per block
    return SampleBlock(channel, 1_000_000_000 + i * 100_000_000, 1000.0, np.full(100, i * 1.0),
                       i, "m")


def _seqs(got: list[tr.Received], ch: str) -> list[int]:
    return [m.decoded.seq for m in got if m.kind == "raw" and m.channel == ch]


@pytest.mark.parametrize("history", [True, False], ids=["history", "no-history"])
def test_late_subscriber_catches_up_from_the_publishers_cache(history: bool) -> None:
    """Blocks published before any subscriber existed reach a late subscriber declared with
    history, in order and once each; it knows when the catch-up is complete, and the live ones
    follow. Without history only the live ones come. The cache keeps history_s seconds per key:
    2 s of 0.1 s blocks = 21 blocks (9..29 of 0..29)."""
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    with tr.Publisher(listen, "a9", history_s=2.0) as pub:
        for i in range(30):
            pub.publish_block(_block(i))
            pub.publish_block(_block(i, "w:s5"))
        pub.publish_event(Event("axle", 5, "det0"))
        pub.publish_result({"passage": 1, "EI": 1.0})
        session = tr.open_session(tr.loopback_settings(port, listen=False))
        try:
            assert tr.wait_connected(session, 10.0)
            n_history = 21 if history else 0
            got, done, on_msg = _collect(2 * (n_history + 10))
            with tr.Subscriber(session, "a9", callback=on_msg, history=history) as sub:
                assert sub.history_complete.wait(20)
                assert sub.catch_up_count == len(got) == (2 * 21 + 2 if history else 0)
                assert all(m.from_history for m in got)
                assert pub.wait_for_subscribers("raw", "w:s4", timeout=10)
                for i in range(30, 40):
                    pub.publish_block(_block(i))
                    pub.publish_block(_block(i, "w:s5"))
                assert done.wait(20), f"{len(got)} messages"
                assert sub.stats.missed == 0 and sub.stats.rejected == 0
        finally:
            session.close()
    assert sub.stats.duplicates == 0
    for ch in ("w:s4", "w:s5"):
        assert _seqs(got, ch) == list(range(40 - n_history - 10, 40)), (ch, _seqs(got, ch))
        assert [m.from_history for m in got if m.channel == ch] == [True] * n_history + [False] * 10
    kinds = {m.kind for m in got}
    assert ("event" in kinds and "result" in kinds) == history


def test_catch_up_racing_live_data_is_complete_in_order_once() -> None:
    """Live blocks published while the catch-up is still running (no wait at all): each key is
    delivered whole, 0..N-1, in order, once each, whichever arrived first."""
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    n = 300
    with tr.Publisher(listen, "a9", history_s=60.0) as pub:
        for i in range(100):
            pub.publish_block(_block(i))
            pub.publish_block(_block(i, "w:s5"))
        session = tr.open_session(tr.loopback_settings(port, listen=False))
        try:
            assert tr.wait_connected(session, 10.0)
            got, done, on_msg = _collect(2 * n)
            with tr.Subscriber(session, "a9", callback=on_msg, history=True) as sub:
                for i in range(100, n):  # races the history query
                    pub.publish_block(_block(i))
                    pub.publish_block(_block(i, "w:s5"))
                assert done.wait(30), f"{len(got)} messages"
                assert sub.history_complete.is_set()
                assert sub.stats.missed == 0
        finally:
            session.close()
    for ch in ("w:s4", "w:s5"):
        assert _seqs(got, ch) == list(range(n)), ch
        flags = [m.from_history for m in got if m.channel == ch]
        assert flags[:100] == [True] * 100  # what was published before subscribing: history
        assert flags == sorted(flags, reverse=True)  # history first, then live


def test_publisher_reached_after_the_catch_up_is_asked_for_its_cache() -> None:
    """A subscriber that started before it could reach the publisher (catch-up found no cache)
    sees the publisher's first message with sequence number 30 and asks its cache for exactly
    what came before: 0..29 arrive before 30, nothing twice."""
    port = tr.free_port()
    with tr.Publisher(tr.loopback_settings(port, listen=False), "a9", history_s=60.0) as pub:
        for i in range(30):  # nobody to hear them: cached only
            pub.publish_block(_block(i))
        got, done, on_msg = _collect(40)
        with tr.Subscriber(tr.loopback_settings(port), "a9", callback=on_msg, history=True,
                           history_wait_s=0.0) as sub:
            assert sub.history_complete.wait(20) and got == []
            assert pub.wait_for_subscribers("raw", "w:s4", timeout=20)
            for i in range(30, 40):
                pub.publish_block(_block(i))
            assert done.wait(20), f"{len(got)} messages"
            assert sub.stats.missed == 0 and sub.stats.from_history == 30
    assert _seqs(got, "w:s4") == list(range(40))


def test_subscriber_counts_messages_it_missed(peers) -> None:
    """Numbered messages sent with DROP congestion control (as a lossy sender would, with no
    cache to fill the gaps from) to a subscriber whose callback is held: their sequence numbers
    reveal messages that never came,
    and every one counted as missed is one that was not delivered (delivered + missed ≤ sent;
    equality does not hold: a loss after the last message that arrived cannot be seen)."""
    from pipeline.core import history as hist
    sa, sb = peers
    gate, last = threading.Event(), threading.Event()
    got: list[tr.Received] = []

    def on_msg(m: tr.Received) -> None:
        gate.wait(30)
        got.append(m)
        if m.payload == b'{"last": 1}':
            last.set()

    assert tr.wait_connected(sa, 10.0)
    with tr.Subscriber(sa, "a9", callback=on_msg, decode=False) as sub:
        pub = sb.declare_publisher(tr.key_for("a9", "status"),
                                   congestion_control=zenoh.CongestionControl.DROP)
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        assert pub.matching_status.matching or matched.wait(10)
        listener.undeclare()
        stream = hist.new_stream_id()
        big = b'{"x": "' + b"a" * 60_000 + b'"}'
        n = 2000
        for i in range(n):
            pub.put(big, attachment=hist.header(stream, i))
        gate.set()
        # A closing message, repeated until one gets through the congested link (a gap after
        # the last message that arrived cannot be seen): each one sent counts.
        for n_last in range(1, 300):
            pub.put(b'{"last": 1}', attachment=hist.header(stream, n + n_last - 1))
            if last.wait(0.1):
                break
        assert last.is_set()
        sent = n + n_last
        pub.undeclare()
        assert sub.stats.missed > 0 and len(got) + sub.stats.missed <= sent, (
            len(got), sub.stats.missed, sent)
        assert "missed" in sub.stats.last_error


def test_history_settings() -> None:
    assert tr.parse_zenoh({"listen": ["tcp/127.0.0.1:1"]}, WHERE).history_s == 60.0
    assert tr.parse_zenoh({"listen": ["tcp/127.0.0.1:1"], "history_s": 0}, WHERE).history_s == 0
    for bad, needle in [(-1, "between 0 and 3600"), (1e5, "between"), ("60", "number"),
                        (True, "number")]:
        with pytest.raises(ConfigError) as info:
            tr.parse_history({"history_s": bad}, WHERE)
        assert WHERE in str(info.value) and "history_s" in str(info.value) and needle in str(
            info.value)
    assert tr.cache_depth("raw", 60.0, 0.1) == 601
    assert tr.cache_depth("raw", 60.0, None) == 6001
    assert tr.cache_depth("status", 60.0) == 1


def test_closed_publisher_refuses() -> None:
    pub = tr.Publisher(tr.loopback_settings(), "a9")
    pub.close()
    pub.close()  # idempotent
    assert pub.session.is_closed()
    with pytest.raises(DataError, match="closed"):
        pub.publish_event(Event("axle", 1))


# ------------------------------------------------------------------ two processes

CHILD = textwrap.dedent("""
    import sys, threading
    import numpy as np
    from pipeline.core import transport as tr
    from pipeline.core.block import SampleBlock
    port, n = int(sys.argv[1]), int(sys.argv[2])
    settings = tr.loopback_settings(port, listen=False)
    session = tr.open_session(settings)
    done = threading.Event()
    try:
        # The parent answers on status when it has everything: close only then, so nothing
        # still queued in the transport is dropped by close().
        sub = tr.Subscriber(session, "a9", kinds={"status"},
                            callback=lambda m: done.set() if m.decoded.get("done") else None)
        with tr.Publisher(session, "a9") as pub:
            if not pub.wait_for_subscribers("raw", "w:s4", timeout=20):
                sys.exit(3)
            rng = np.random.default_rng(42)
            for i in range(n):
                pub.publish_block(SampleBlock("w:s4", 1_000_000_000 + i * 100_000_000, 1000.0,
                                              rng.standard_normal(100), i, "m", "child"))
            if not done.wait(60):
                sys.exit(4)
        sub.close()
    finally:
        session.close()
""")


def test_two_processes_10000_blocks_in_order_none_lost() -> None:
    n = 10_000
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    with tr.Subscriber(listen, "a9", kinds={"raw"}, maxsize=256) as sub:
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(port), str(n)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            rng = np.random.default_rng(42)
            for i in range(n):
                m = sub.get(timeout=30)
                b = m.decoded
                assert b.seq == i, f"expected seq {i}, got {b.seq}"
                assert b.start_ns == 1_000_000_000 + i * 100_000_000
                np.testing.assert_array_equal(b.values, rng.standard_normal(100))
            with tr.Publisher(sub.session, "a9") as pub:
                assert pub.wait_for_subscribers("status", timeout=20)
                pub.publish_status({"done": True})
            _out, err = child.communicate(timeout=30)
            assert child.returncode == 0, err.decode()
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(10)
        assert sub.stats.delivered["raw"] == n and sub.stats.rejected == 0
        with pytest.raises(queue.Empty):
            sub.get(timeout=0.1)
    assert sub.session.is_closed()


def test_topics_registry_covers_every_key_kind() -> None:
    for kind, spec in topics.TOPICS.items():
        key = tr.key_for("a9", kind, "w:s4" if spec.per_channel else "")
        assert tr.parse_key(key)[1] == kind


def test_gap_from_a_dropped_link_is_filled_from_the_cache() -> None:
    """Publisher and subscriber meet through a router; the router goes away while 10 blocks are
    published and comes back. The subscriber sees 20 after 9, holds the stream, asks the cache
    for exactly 10..19, and delivers 0..29 in order, once each, nothing missed."""
    from pipeline.app.router import router_settings

    port = tr.free_port()
    router_ep = [f"tcp/127.0.0.1:{port}"]
    client = tr.ZenohSettings(mode="client", connect=tuple(router_ep))
    router = tr.open_session(router_settings(router_ep))
    pub_session = tr.open_session(client)
    got, done, on_msg = _collect(30)
    pause = threading.Event()

    def until(pred, timeout: float = 20.0) -> bool:
        for _ in range(int(timeout / 0.01)):  # polling a state Zenoh sets, with a deadline
            if pred():
                return True
            pause.wait(0.01)
        return pred()

    try:
        with tr.Publisher(pub_session, "a9", history_s=60.0) as pub, \
                tr.Subscriber(client, "a9", callback=on_msg, history=True) as sub:
            assert sub.history_complete.wait(20)
            assert pub.wait_for_subscribers("raw", "w:s4", timeout=20)
            for i in range(10):
                pub.publish_block(_block(i))
            assert until(lambda: len(got) == 10), len(got)
            router.close()  # the link drops
            assert until(lambda: not tr.connected(pub_session))
            for i in range(10, 20):  # nobody hears these: cached only
                pub.publish_block(_block(i))
            router = tr.open_session(router_settings(router_ep))
            assert until(lambda: tr.connected(pub_session) and tr.connected(sub.session))
            assert pub.wait_for_subscribers("raw", "w:s4", timeout=20)
            for i in range(20, 30):
                pub.publish_block(_block(i))
            assert done.wait(20), f"{len(got)} messages: {_seqs(got, 'w:s4')}"
            assert sub.stats.missed == 0 and sub.stats.recovered == 10
    finally:
        pub_session.close()
        router.close()
    assert _seqs(got, "w:s4") == list(range(30))
    assert [m.from_history for m in got] == [False] * 10 + [True] * 10 + [False] * 10
