"""A Foxglove WebSocket client for tests (``websockets``, sync API): connects, subscribes to
every channel advertised, decodes the message frames (opcode 1: uint32 LE subscription id,
uint64 LE log time, then the payload; JSON channels decoded).

foxglove-sdk 0.30 negotiates ``foxglove.sdk.v1`` and refuses a client that offers only
``foxglove.websocket.v1`` (HTTP 400): both are offered.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections import defaultdict
from collections.abc import Callable

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 1


class FoxgloveClient:
    """Connected to ``url`` until :meth:`close`; messages in :attr:`messages` (topic → list of
    (log_time_ns, decoded)). ``server_info``: the serverInfo op; ``channels``: id → advertised
    channel."""

    def __init__(self, url: str, *, open_timeout: float = 10.0) -> None:
        # entered as a context manager (websockets ≥ 17.1 warns otherwise); left in close()
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout,
                          max_size=2**24).__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list[tuple[int, object]]] = defaultdict(list)
        self._subs: dict[int, dict] = {}  # subscription id → channel
        self._next_sub = 1
        self._cond = threading.Condition()
        self.closed = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            while True:
                frame = self.ws.recv()
                if isinstance(frame, str):
                    self._control(json.loads(frame))
                elif frame and frame[0] == MESSAGE_DATA:
                    self._data(frame)
        except ConnectionClosed:
            pass
        finally:
            self.closed.set()
            with self._cond:
                self._cond.notify_all()

    def _control(self, op: dict) -> None:
        if op.get("op") == "serverInfo":
            with self._cond:
                self.server_info = op
                self._cond.notify_all()
        elif op.get("op") == "advertise":
            subs = []
            with self._cond:
                for ch in op["channels"]:
                    self.channels[ch["id"]] = ch
                    sid, self._next_sub = self._next_sub, self._next_sub + 1
                    self._subs[sid] = ch
                    subs.append({"id": sid, "channelId": ch["id"]})
                self._cond.notify_all()
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _data(self, frame: bytes) -> None:
        sid, log_time = struct.unpack_from("<IQ", frame, 1)
        payload = frame[13:]
        ch = self._subs.get(sid)
        if ch is None:
            return
        decoded = json.loads(payload) if ch.get("encoding") == "json" else payload
        with self._cond:
            self.messages[ch["topic"]].append((log_time, decoded))
            self._cond.notify_all()

    def topics(self) -> set[str]:
        with self._cond:
            return {ch["topic"] for ch in self.channels.values()}

    def wait_for(self, condition: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``condition()`` (evaluated under the lock, after each frame) holds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not condition():
                left = deadline - time.monotonic()
                if left <= 0 or self.closed.is_set():
                    return condition()
                self._cond.wait(left)
            return True

    def close(self) -> None:
        self.ws.__exit__(None, None, None)
        self._thread.join(5.0)


def hostile_session(url: str) -> None:
    """Unknown channel ids (10⁵ in one message, then in many small ones) and garbage: the
    guard drops the connection; each attempt reconnects."""
    attempts = [
        [json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": 10**6 + i} for i in range(100_000)]})],
        [json.dumps({"op": "subscribe", "subscriptions": [
            {"id": k * 500 + j, "channelId": 10**6 + k * 500 + j} for j in range(500)]})
         for k in range(200)],
        ["not json {{{", b"\x00\x01binary", json.dumps({"op": "advertise"})] * 600,
    ]
    for frames in attempts:
        ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10).__enter__()
        try:
            for f in frames:
                ws.send(f)
            until = time.monotonic() + 15.0
            while time.monotonic() < until:  # what the server still sends, until dropped
                ws.recv(timeout=10)
        except (ConnectionClosed, TimeoutError, OSError):
            pass
        finally:
            ws.__exit__(None, None, None)


def run_watched(site, text: str, signals, log_dir, port: int, **run_kw):
    """A run of acquisition + pipeline child (``run_with_child_pipeline``, ``run_kw`` passed on)
    with the live view on ``port`` and a client connected once the child is READY (before the
    acquisition starts), so it sees the whole run. Returns (the run's result, the client,
    closed once the child's server stopped)."""
    import queue

    from pipeline.app.supervise import run_with_child_pipeline
    from pipeline.core.site.live_view import LiveViewRequest

    children: queue.Queue = queue.Queue()
    outcome: dict = {}

    def run() -> None:
        try:
            outcome["run"] = run_with_child_pipeline(
                site, text, signals=signals, log_dir=str(log_dir), timeout=120.0,
                on_child=children.put, view=LiveViewRequest("127.0.0.1", port, 100.0, True),
                **run_kw)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            outcome["error"] = exc
            children.put(None)

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    child = children.get(timeout=60)
    assert child is not None, outcome
    assert child.ready.wait(60), child.lines[-5:]
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    runner.join(180)
    client.closed.wait(10)  # the child stopped: so did its server
    client.close()
    assert "error" not in outcome, outcome
    return outcome["run"], client
