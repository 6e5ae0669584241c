"""The live view's guard (pipeline/service/view_guard.py) in front of the real foxglove-sdk
server: what one hostile local client may cost. Real sockets on loopback, the real SDK server,
the tests' Foxglove client; synchronised on messages and on the guard's counters (with
deadlines), never on sleeps.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from importlib import resources

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from pipeline.core.block import SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.core.site.live_view import LiveViewRequest
from pipeline.core.transport import free_port
from pipeline.service import view_guard
from pipeline.service.live_view import LiveView
from tests.support.foxglove_client import SUBPROTOCOLS, FoxgloveClient, hostile_session

pytestmark = pytest.mark.timeout(120)
DEMO_TOML = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")


@pytest.fixture
def view():
    site = parse_site(DEMO_TOML, "<demo>")
    v = LiveView.start(site, LiveViewRequest("127.0.0.1", free_port(), 100.0, True))
    yield v
    v.close()


def _until(condition, timeout: float = 20.0) -> bool:
    pause = threading.Event()
    for _ in range(int(timeout / 0.05)):  # a counter polled with a deadline
        if condition():
            return True
        pause.wait(0.05)
    return condition()


def _served(v: LiveView, client: FoxgloveClient, seq0: int) -> bool:
    """Offer blocks of w:s4 until the client has samples of them (its subscription may reach
    the server after the advertisement: offered again until then, with a deadline)."""
    topic = "/bridgeid/w/s4"
    assert client.wait_for(lambda: len(client.channels) >= len(v._ids), 10)
    n0 = len(client.messages.get(topic, []))
    for k in range(20):
        for i in range(4):
            seq = seq0 * 1000 + k * 4 + i
            v.offer_block(SampleBlock("w:s4", seq * 250_000_000, 200.0, np.zeros(50), seq,
                                      "m", "sim"))
        if client.wait_for(lambda: len(client.messages.get(topic, [])) >= n0 + 25, 1.0):
            return True
    return False


def test_a_hostile_client_and_idle_connections_do_not_lock_out_a_fresh_one(view, caplog):
    caplog.set_level(logging.INFO, logger="pipeline.service.view_guard")
    first = FoxgloveClient(view.url)
    assert _served(view, first, 0)
    hostile_session(view.url)
    idle = [socket.create_connection(("127.0.0.1", view.port)) for _ in range(200)]
    try:
        assert _until(lambda: view.guard.refused[
            "connections idle in their handshake (oldest dropped)"] >= 200 - 64)
        fresh = FoxgloveClient(view.url, open_timeout=5)  # still let in at once
        assert _served(view, fresh, 10)
        fresh.close()
    finally:
        for s in idle:
            s.close()
    assert not first.closed.is_set() and _served(view, first, 20)  # never disturbed
    first.close()
    refused = view.guard.refused
    print("\nrefused:", dict(refused))
    assert refused["subscriptions to channels the view does not advertise"] > 1000
    assert refused["messages that are not JSON"] >= 1
    assert refused["clients dropped (over a limit)"] == 3
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == len(set(warnings)) <= 8, warnings  # once per kind, not per id
    drops = [r.getMessage() for r in caplog.records if "dropped:" in r.getMessage()]
    assert any(f"a message over {view_guard.MAX_MESSAGE_BYTES} bytes" in m for m in drops)
    assert any(f"more than {view_guard.MAX_REFUSED} refusals" in m for m in drops)


def test_clients_beyond_the_limit_get_503_and_are_counted(view, monkeypatch):
    monkeypatch.setattr(view_guard, "MAX_CLIENTS", 2)
    clients = [FoxgloveClient(view.url) for _ in range(2)]
    assert _until(lambda: view.guard.clients == 2)
    with pytest.raises(InvalidStatus, match="503"):
        connect(view.url, subprotocols=SUBPROTOCOLS, open_timeout=5)
    assert view.guard.refused["clients beyond 2"] == 1
    clients[0].close()
    assert _until(lambda: view.guard.clients == 1)
    late = FoxgloveClient(view.url)  # a place came free
    assert _served(view, late, 0)
    for c in (late, clients[1]):
        c.close()


def test_subscriptions_beyond_the_limit_are_cut(view, monkeypatch):
    monkeypatch.setattr(view_guard, "MAX_SUBSCRIPTIONS", 3)
    client = FoxgloveClient(view.url)
    assert client.wait_for(lambda: len(client.channels) >= len(view._ids), 10)
    n = len(view._ids)
    assert _until(lambda: view.guard.refused["subscriptions beyond 3 per client"] == n - 3)
    assert sum(ch.has_sinks() for ch in view._channels.values()) == 3
    client.close()


def _raw_client(port: int, channel_ids) -> socket.socket:
    """A client that upgrades, subscribes to every channel and then reads nothing (a small
    receive buffer, so that the guard's sends stall soon)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
              b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
              b"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    subs = [{"id": i, "channelId": c} for i, c in enumerate(sorted(channel_ids))]
    s.sendall(view_guard._frame(1, json.dumps({"op": "subscribe",
                                               "subscriptions": subs}).encode()))
    return s


def test_a_client_that_reads_nothing_is_dropped_and_the_others_served(view, monkeypatch):
    monkeypatch.setattr(view_guard, "SEND_TIMEOUT_S", 1.0)
    kind = "clients that read nothing for 1 s"
    good = FoxgloveClient(view.url)
    stuck = _raw_client(view.port, view._ids)
    try:
        assert _until(lambda: view.guard.clients == 2)
        topic = "/bridgeid/w/s4"
        for k in range(60):  # ≈ 1 MB of samples a round, until the guard gives up on it
            if view.guard.refused[kind]:
                break
            n0 = len(good.messages.get(topic, []))
            for i in range(16):  # 2000 samples at 200 Hz: 1000 bins of the view each
                seq = 1000 + k * 16 + i
                view.offer_block(SampleBlock("w:s4", seq * 10**10, 200.0, np.zeros(2000), seq,
                                             "m", "sim"))
            # the good client is served all along
            assert good.wait_for(lambda n0=n0: len(good.messages.get(topic, [])) >= n0 + 8000, 20)
        assert view.guard.refused[kind] == 1 and _until(lambda: view.guard.clients == 1)
        assert _served(view, good, 500)
    finally:
        stuck.close()
        good.close()
