"""A bounded front for the live view's WebSocket server: what one local client may cost.

foxglove-sdk 0.30 lets its server be configured with ``message_backlog_size`` (per client,
oldest data dropped) and observed through a ``ServerListener`` (``on_subscribe`` …), but not
bounded: no limit on clients, on subscriptions, on the size or rate of a client's messages;
a listener cannot refuse a subscription or drop a client; each subscription to an unknown
channel id is logged as one warning. So the view's port is served by this guard, which relays
each accepted client to the SDK server listening on a loopback port of its own:

- the HTTP upgrade (at most :data:`MAX_REQUEST_BYTES`, within :data:`HANDSHAKE_TIMEOUT_S`) is
  passed on without ``Sec-WebSocket-Extensions``, so no compression is negotiated and the
  client's frames can be read; at most :data:`MAX_PENDING` connections may be in their
  handshake, a new one beyond drops the oldest (idle connections cannot lock fresh clients
  out); at most :data:`MAX_CLIENTS` are relayed, more are answered ``503``;
- every client message is read (RFC 6455 framing, masked, at most
  :data:`MAX_MESSAGE_BYTES`, at most :data:`MAX_MESSAGES_PER_S` on average): ``subscribe`` is
  passed on with only the channels the view advertises, up to :data:`MAX_SUBSCRIPTIONS` per
  client; ``unsubscribe``, ping, pong and close as they come; anything else (not JSON, another
  op, binary data) is refused. A client over a size or rate limit, or with more than
  :data:`MAX_REFUSED` refusals, is dropped;
- the server's bytes go to the client as they come; a client that takes nothing for
  :data:`SEND_TIMEOUT_S` is dropped (meanwhile the SDK's backlog drops its oldest data).

Each kind of refusal is logged once (WARNING) and counted (:attr:`ViewGuard.refused`); a
dropped client's counts are logged in one line when it goes. The guard's threads only move
bytes and parse the client's small control messages: the pipeline never waits on them.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import struct
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable

log = logging.getLogger(__name__)

MAX_CLIENTS = 16  # WebSocket clients relayed at once
MAX_PENDING = 64  # connections in their HTTP handshake; beyond, the oldest is dropped
HANDSHAKE_TIMEOUT_S = 5.0  # for the whole HTTP upgrade request
MAX_REQUEST_BYTES = 16 << 10  # the HTTP upgrade request
MAX_MESSAGE_BYTES = 64 << 10  # one client message (a subscribe of ~1000 channels)
MAX_SUBSCRIPTIONS = 256  # per client (the demo's view advertises about 30 channels)
MAX_MESSAGES_PER_S = 50.0  # a client's messages, on average (a token bucket ...)
MESSAGE_BURST = 200  # ... holding this many)
MAX_REFUSED = 1000  # refusals (unknown channels, garbage) before a client is dropped
SEND_TIMEOUT_S = 5.0  # a client that takes no byte for this long is dropped
_ACCEPT_POLL_S = 0.2  # the accept loop looks at the stop flag this often

_OP_TEXT, _OP_BINARY, _OP_CLOSE, _OP_PING, _OP_PONG = 1, 2, 8, 9, 10


class _Dropped(Exception):
    """A client broke a limit or the protocol: it is disconnected (the reason is logged)."""


class _Conn:
    """One client: its socket, the upstream socket once upgraded, its counts."""

    def __init__(self, sock: socket.socket, peer: str) -> None:
        self.sock, self.peer = sock, peer
        self.up: socket.socket | None = None
        self.refused: Counter[str] = Counter()
        self.subscriptions: set[int] = set()
        self.tokens = float(MESSAGE_BURST)
        self.tokens_at = time.monotonic()
        self.closed = threading.Event()

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        for s in (self.sock, self.up):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()


class ViewGuard:
    """Serves ``host:port`` and relays each client, within the module's limits, to the SDK's
    server on ``127.0.0.1:upstream_port``.

    Parameters
    ----------
    host, port
        Where the view is served (``port`` 0: any free port, see :attr:`port`).
    upstream_port
        The SDK server's loopback port.
    channel_ids
        Returns the ids of the channels the view advertises (a subscription to any other is
        refused).

    Raises
    ------
    OSError
        When ``host:port`` cannot be bound (in use, not this host's address).
    """

    def __init__(self, host: str, port: int, upstream_port: int,
                 channel_ids: Callable[[], frozenset[int]]) -> None:
        self.upstream_port = upstream_port
        self._channel_ids = channel_ids
        family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host.strip("[]"), port))
            self._listener.listen(128)
        except OSError:
            self._listener.close()
            raise
        self._listener.settimeout(_ACCEPT_POLL_S)
        self.port: int = self._listener.getsockname()[1]
        self.refused: Counter[str] = Counter()
        """Refusals by kind over the run (connections, subscriptions, messages, drops)."""
        self.served_clients = 0  # clients relayed (upgraded) so far
        self._lock = threading.Lock()
        self._pending: OrderedDict[int, _Conn] = OrderedDict()
        self._active: set[_Conn] = set()
        self._told: set[str] = set()  # refusal kinds logged already
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._acceptor = threading.Thread(target=self._accept, name="view-guard", daemon=True)
        self._acceptor.start()

    # -- bookkeeping ------------------------------------------------------------------------
    def _refuse(self, conn: _Conn | None, kind: str, n: int = 1) -> None:
        """Count ``n`` refusals of ``kind``; the first of each kind is logged."""
        with self._lock:
            self.refused[kind] += n
            first = kind not in self._told
            self._told.add(kind)
        if conn is not None:
            conn.refused[kind] += n
        if first:
            log.warning("live view: refused %s%s (further ones are counted, not logged)",
                        kind, f" from {conn.peer}" if conn else "")
        if conn is not None and sum(conn.refused.values()) > MAX_REFUSED:
            raise _Dropped(f"more than {MAX_REFUSED} refusals")

    @property
    def clients(self) -> int:
        """Clients relayed now."""
        with self._lock:
            return len(self._active)

    def _spawn(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, name="view-guard-conn", daemon=True)
        with self._lock:
            self._threads = [x for x in self._threads if x.is_alive()]
            self._threads.append(t)
        t.start()

    # -- accepting and the handshake --------------------------------------------------------
    def _accept(self) -> None:
        while not self._stopping.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed
            conn = _Conn(sock, f"{addr[0]}:{addr[1]}")
            evicted = None
            with self._lock:
                self._pending[id(conn)] = conn
                if len(self._pending) > MAX_PENDING:
                    _, evicted = self._pending.popitem(last=False)
            if evicted is not None:
                self._refuse(None, "connections idle in their handshake (oldest dropped)")
                evicted.close()
            self._spawn(self._serve, conn)

    def _serve(self, conn: _Conn) -> None:
        try:
            request, rest = self._read_request(conn)
            with self._lock:
                self._pending.pop(id(conn), None)
                full = len(self._active) >= MAX_CLIENTS
            if full:
                self._refuse(None, f"clients beyond {MAX_CLIENTS}")
                conn.sock.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\n"
                                  b"Connection: close\r\n\r\n")
                return
            if not self._upgrade(conn, request):
                return
            with self._lock:
                self._active.add(conn)
                self.served_clients += 1
            self._spawn(self._downstream, conn)
            self._upstream(conn, rest)
        except _Dropped as why:
            if conn.up is None:  # not yet a client: one count per kind
                self._refuse(None, f"connections: {why}")
            else:
                self._say_goodbye(conn)
                self._refuse(None, "clients dropped (over a limit)")
                log.info("live view: client %s dropped: %s; refused %s", conn.peer, why,
                         dict(conn.refused) or "nothing")
        except OSError:
            pass  # the client or the server went away
        finally:
            with self._lock:
                self._pending.pop(id(conn), None)
                self._active.discard(conn)
            conn.close()

    @staticmethod
    def _say_goodbye(conn: _Conn) -> None:
        """A close frame to the server for a client dropped between its messages (the server
        then logs no connection reset)."""
        if conn.up is not None:
            try:
                conn.up.sendall(_frame(_OP_CLOSE, struct.pack(">H", 1000)))
            except OSError:
                pass

    def _read_request(self, conn: _Conn) -> tuple[bytes, bytes]:
        """The client's HTTP request head and any bytes after it."""
        deadline = time.monotonic() + HANDSHAKE_TIMEOUT_S
        buf = b""
        while b"\r\n\r\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise _Dropped(f"no HTTP upgrade within {HANDSHAKE_TIMEOUT_S:g} s")
            conn.sock.settimeout(left)
            try:
                chunk = conn.sock.recv(4096)
            except TimeoutError:
                raise _Dropped(f"no HTTP upgrade within {HANDSHAKE_TIMEOUT_S:g} s") from None
            if not chunk:
                raise OSError("closed during the handshake")
            buf += chunk
            if len(buf) > MAX_REQUEST_BYTES:
                raise _Dropped(f"an HTTP request over {MAX_REQUEST_BYTES} bytes")
        head, _, rest = buf.partition(b"\r\n\r\n")
        return head, rest

    def _upgrade(self, conn: _Conn, head: bytes) -> bool:
        """Pass the upgrade on (no extensions: the frames stay readable) and the server's answer
        back; True when the server switched protocols."""
        lines = head.split(b"\r\n")
        if not lines[0].startswith(b"GET "):
            raise _Dropped("not an HTTP GET")
        kept = [ln for ln in lines[1:] if not ln.lower().startswith(b"sec-websocket-extensions:")]
        up = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=SEND_TIMEOUT_S)
        conn.up = up
        up.sendall(b"\r\n".join([lines[0], *kept]) + b"\r\n\r\n")
        answer = b""
        while b"\r\n\r\n" not in answer:
            chunk = up.recv(4096)
            if not chunk:
                raise OSError("the view's server closed during the handshake")
            answer += chunk
            if len(answer) > MAX_REQUEST_BYTES:
                raise OSError("the view's server answered over the limit")
        conn.sock.settimeout(SEND_TIMEOUT_S)
        conn.sock.sendall(answer)
        return answer.startswith(b"HTTP/1.1 101")

    # -- relaying ---------------------------------------------------------------------------
    def _downstream(self, conn: _Conn) -> None:
        """Server → client, the bytes as they come; a client that takes none for
        SEND_TIMEOUT_S is dropped."""
        assert conn.up is not None
        try:
            conn.up.settimeout(None)
            while True:
                data = conn.up.recv(1 << 16)
                if not data:
                    return
                try:
                    conn.sock.sendall(data)
                except TimeoutError:
                    self._refuse(None, f"clients that read nothing for {SEND_TIMEOUT_S:g} s")
                    log.info("live view: client %s dropped: it read nothing for %g s",
                             conn.peer, SEND_TIMEOUT_S)
                    return
        except OSError:
            return
        finally:
            conn.close()

    def _upstream(self, conn: _Conn, rest: bytes) -> None:
        """Client → server, message by message, within the limits (the module docstring)."""
        reader = _FrameReader(conn.sock, rest, self._stopping)
        assert conn.up is not None
        while True:
            opcode, payload = reader.message()
            self._keep_rate(conn)
            if opcode == _OP_TEXT:
                out = self._filter(conn, payload)
                if out is not None:
                    conn.up.sendall(_frame(_OP_TEXT, out))
            elif opcode in (_OP_PING, _OP_PONG):
                conn.up.sendall(_frame(opcode, payload))
            elif opcode == _OP_CLOSE:
                conn.up.sendall(_frame(_OP_CLOSE, payload))
                return
            else:
                self._refuse(conn, "binary messages from clients")

    def _keep_rate(self, conn: _Conn) -> None:
        now = time.monotonic()
        conn.tokens = min(MESSAGE_BURST, conn.tokens + (now - conn.tokens_at)
                          * MAX_MESSAGES_PER_S)
        conn.tokens_at = now
        conn.tokens -= 1
        if conn.tokens < 0:
            raise _Dropped(f"more than {MAX_MESSAGES_PER_S:g} messages/s")

    def _filter(self, conn: _Conn, payload: bytes) -> bytes | None:
        """The text message to pass on, or None (refused, counted)."""
        try:
            msg = json.loads(payload)
            op = msg.get("op") if isinstance(msg, dict) else None
        except (ValueError, UnicodeDecodeError):
            self._refuse(conn, "messages that are not JSON")
            return None
        if op == "unsubscribe":
            ids = msg.get("subscriptionIds")
            if isinstance(ids, list):
                conn.subscriptions.difference_update(i for i in ids if isinstance(i, int))
            return payload
        if op != "subscribe" or not isinstance(msg.get("subscriptions"), list):
            self._refuse(conn, "client ops other than subscribe/unsubscribe")
            return None
        known = self._channel_ids()
        subs = msg["subscriptions"]
        kept, unknown, over = [], 0, 0
        for s in subs:
            if not (isinstance(s, dict) and isinstance(s.get("id"), int)
                    and s.get("channelId") in known):
                unknown += 1
            elif s["id"] in conn.subscriptions or len(conn.subscriptions) < MAX_SUBSCRIPTIONS:
                conn.subscriptions.add(s["id"])
                kept.append({"id": s["id"], "channelId": s["channelId"]})
            else:
                over += 1
        if over:
            self._refuse(conn, f"subscriptions beyond {MAX_SUBSCRIPTIONS} per client", over)
        if unknown:
            self._refuse(conn, "subscriptions to channels the view does not advertise",
                         unknown)
        if not kept:
            return None
        return payload if len(kept) == len(subs) else json.dumps(
            {"op": "subscribe", "subscriptions": kept}).encode()

    # -- lifetime ---------------------------------------------------------------------------
    def close(self, timeout: float = 2.0) -> None:
        """Stop accepting, drop every client, join the threads. Idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self._acceptor.join(timeout)
        self._listener.close()
        with self._lock:
            conns = [*self._pending.values(), *self._active]
            threads = list(self._threads)
        for c in conns:
            c.close()
        deadline = time.monotonic() + timeout
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))


class _FrameReader:
    """Client frames from a socket (RFC 6455 §5.2): masked, no extension bits; fragments
    joined; a message over MAX_MESSAGE_BYTES or a protocol error drops the client."""

    def __init__(self, sock: socket.socket, initial: bytes, stopping: threading.Event) -> None:
        self.sock, self.buf, self.stopping = sock, bytearray(initial), stopping

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            try:
                chunk = self.sock.recv(max(4096, n - len(self.buf)))
            except TimeoutError:
                if self.stopping.is_set():
                    raise OSError("stopping") from None
                continue  # an idle viewer: the timeout is for sending
            if not chunk:
                raise OSError("the client closed")
            self.buf += chunk
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def _frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = self._exact(2)
        if b0 & 0x70:
            raise _Dropped("a frame with extension bits (none was negotiated)")
        if not b1 & 0x80:
            raise _Dropped("an unmasked client frame")
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._exact(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._exact(8))[0]
        if n > MAX_MESSAGE_BYTES:
            raise _Dropped(f"a message over {MAX_MESSAGE_BYTES} bytes ({n})")
        mask = self._exact(4)
        data = self._exact(n)
        return bool(b0 & 0x80), b0 & 0x0F, _unmask(data, mask)

    def message(self) -> tuple[int, bytes]:
        """The next whole message: (opcode, payload)."""
        fin, opcode, data = self._frame()
        if opcode >= _OP_CLOSE:  # control frames are never fragmented
            return opcode, data
        if opcode == 0:
            raise _Dropped("a continuation frame without a first frame")
        parts, size = [data], len(data)
        while not fin:
            fin, op, more = self._frame()
            if op >= _OP_CLOSE:
                continue  # a ping between fragments: the server answers its own pings
            if op != 0:
                raise _Dropped("a new message inside a fragmented one")
            size += len(more)
            if size > MAX_MESSAGE_BYTES:
                raise _Dropped(f"a message over {MAX_MESSAGE_BYTES} bytes")
            parts.append(more)
        return opcode, b"".join(parts)


def _unmask(data: bytes, mask: bytes) -> bytes:
    if not data:
        return data
    key = int.from_bytes((mask * (len(data) // 4 + 1))[:len(data)], "little")
    return (int.from_bytes(data, "little") ^ key).to_bytes(len(data), "little")


def _frame(opcode: int, payload: bytes) -> bytes:
    """One masked client frame (a client's frames must be masked, RFC 6455 §5.3)."""
    n = len(payload)
    if n < 126:
        head = struct.pack(">BB", 0x80 | opcode, 0x80 | n)
    elif n < 1 << 16:
        head = struct.pack(">BBH", 0x80 | opcode, 0x80 | 126, n)
    else:
        head = struct.pack(">BBQ", 0x80 | opcode, 0x80 | 127, n)
    mask = os.urandom(4)
    return head + mask + _unmask(payload, mask)
