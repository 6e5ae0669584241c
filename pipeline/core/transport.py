"""Zenoh transport for bridgeid: settings, safe session configuration, key names, publish, subscribe.

Key space (one site per deployment)::

    bridgeid/<site>/raw/<sensor>       SampleBlock, protobuf (wire.py)
    bridgeid/<site>/preview/<sensor>   decimated preview, JSON
    bridgeid/<site>/event              Event, JSON
    bridgeid/<site>/result             identification result, JSON
    bridgeid/<site>/status             status, JSON

``<site>`` and ``<sensor>`` are single key chunks. A channel name such as ``"w:s4"`` is mapped to a
chunk by percent-encoding every byte outside ``[A-Za-z0-9_.-]`` as ``%XX`` (upper-case hex of its
UTF-8 bytes): ``"w:s4"`` -> ``"w%3As4"``. The mapping is reversible (:func:`chunk_to_name`), keeps
``/``, ``*``, ``$``, ``?``, ``#`` (which Zenoh reserves) and ``:`` out of keys, and leaves plain
names unchanged. Zenoh itself accepts ``:``, but keys also become file and storage names in
Zenoh storages, where ``:`` is not portable.

Sessions are never opened with Zenoh's default configuration (which listens on every interface and
multicasts): :func:`make_config` always disables multicast scouting and sets the listen and
connect endpoints explicitly, from validated :class:`ZenohSettings`.

Field network (TLS and user/password authentication). On a network others can reach, the
acquisition nodes and the pipeline talk TLS only, each side proves it holds a certificate signed
by the site's CA, and every session is authenticated by user and password::

    [zenoh]
    mode = "peer"
    listen = ["tls/10.0.0.2:7447"]          # the pipeline laptop's address on the field LAN
    [zenoh.tls]
    root_ca = "pki/site-ca.pem"             # relative paths: from the site file's folder
    certificate = "pki/pipeline.pem"        # this node's certificate (SAN = its address)
    private_key = "pki/pipeline.key"        # keep it 0600
    mutual = true                           # connecting peers must present a CA-signed cert
    [zenoh.auth]
    user = "pipeline"
    password_file = "pki/pipeline.password" # first line = the password (never in the site file)
    dictionary_file = "pki/users.txt"       # "user:password" lines accepted from peers

An acquisition node connects with ``connect = ["tls/10.0.0.2:7447"]``, its own certificate, and
its user/password listed in the pipeline's dictionary. A peer with a certificate the CA did not
sign, or a wrong password, is refused (``tests/test_security_tls.py``).

History for a late or restarted subscriber (``[zenoh] history_s``, default 60 s). Zenoh keeps
nothing for a subscriber that was not there. Every message but previews is numbered per key
(stream id and sequence number in its attachment), each publisher keeps its last ``history_s``
seconds per key and answers history queries, and a subscriber created with ``history=True`` (the
pipeline's) asks for them, stitches them to the live stream in order, once each, and says when
its catch-up is complete; gaps the numbers reveal are counted. The protocol, and why it replaced
``zenoh.ext``'s advanced publisher/subscriber, are in :mod:`pipeline.core.history`. The cache costs
about ``history_s`` × the raw data rate (≈ 8.5 bytes per sample: 16 channels at 1 kHz for 60 s
≈ 8 MB). Declare the subscriber once its session is connected (:func:`wait_connected`): the first
query then reaches the caches at once instead of after ``history_wait_s``.
"""

from __future__ import annotations

import json
import math
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Self

import zenoh

from pipeline.core import history as hist
from pipeline.core import wire
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import ConfigError, DataError

__all__ = [
    "AuthSettings",
    "Publisher",
    "Received",
    "Subscriber",
    "TlsSettings",
    "ZenohSettings",
    "cache_depth",
    "chunk_to_name",
    "connected",
    "event_key",
    "free_port",
    "loopback_settings",
    "make_config",
    "name_to_chunk",
    "open_session",
    "parse_history",
    "parse_key",
    "parse_zenoh",
    "preview_key",
    "raw_key",
    "result_key",
    "site_prefix",
    "status_key",
    "wait_connected",
]

KEY_ROOT = "bridgeid"
_MODES = ("peer", "client", "router")
_PROTOCOLS = ("tcp", "udp", "tls", "quic")
DEFAULT_HISTORY_S = 60.0
MAX_HISTORY_S = 3600.0
_WILDCARD_HOSTS = {"0.0.0.0", "::", "[::]", "*", ""}
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[^:/\[\]]+):(?P<port>\d+)$")


# --------------------------------------------------------------------------------------------
# Settings


@dataclass(frozen=True)
class TlsSettings:
    """Validated ``[zenoh.tls]``: paths of PEM files (Zenoh's ``transport/link/tls`` keys).

    root_ca: CA certificate that signed the peers' certificates (``root_ca_certificate``); a
    peer whose certificate it did not sign is refused. certificate / private_key: this node's
    certificate and key, required to listen on ``tls/`` endpoints (``listen_certificate``,
    ``listen_private_key``) and, with ``mutual``, also presented when connecting
    (``connect_certificate``, ``connect_private_key``; ``enable_mtls``).
    """

    root_ca: str
    certificate: str = ""
    private_key: str = ""
    mutual: bool = False


@dataclass(frozen=True)
class AuthSettings:
    """Validated ``[zenoh.auth]``: user/password authentication (``transport/auth/usrpwd``).

    user: the name this node presents when it connects; password_file: a file holding its
    password (first line; the password is never written in the site file); dictionary_file: for
    a node that accepts connections, a file of ``user:password`` lines it accepts.
    """

    user: str
    password_file: str
    dictionary_file: str = ""


@dataclass(frozen=True)
class ZenohSettings:
    """Validated ``[zenoh]`` settings.

    mode: ``peer`` (default), ``client`` or ``router``.
    listen: endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``.
    connect: endpoints to connect to.
    tls: ``[zenoh.tls]`` (needed by ``tls/`` endpoints); auth: ``[zenoh.auth]``.
    history_s: seconds of messages each publisher keeps for a late or restarted subscriber
    (0: none; see the module docstring).
    Every endpoint is ``<proto>/<host>:<port>`` with an explicit host (no ``0.0.0.0``/``[::]``)
    and port.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    tls: TlsSettings | None = None
    auth: AuthSettings | None = None
    history_s: float = DEFAULT_HISTORY_S


def _check_endpoint(ep: Any, where: str, key: str) -> str:
    if not isinstance(ep, str):
        raise ConfigError(f"{where}: [zenoh] {key}: endpoint must be a string, got {ep!r}")
    m = _ENDPOINT_RE.match(ep)
    if m is None:
        raise ConfigError(f"{where}: [zenoh] {key}: endpoint {ep!r} is not "
                          f"'<proto>/<host>:<port>' (e.g. 'tcp/127.0.0.1:7447')")
    if m["proto"] not in _PROTOCOLS:
        raise ConfigError(f"{where}: [zenoh] {key}: endpoint {ep!r}: protocol must be one of "
                          f"{list(_PROTOCOLS)}")
    if m["host"] in _WILDCARD_HOSTS:
        raise ConfigError(f"{where}: [zenoh] {key}: endpoint {ep!r}: give an explicit interface "
                          f"address, not a wildcard")
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"{where}: [zenoh] {key}: endpoint {ep!r}: port must be 1..65535")
    return ep


def parse_zenoh(table: dict, where: str) -> ZenohSettings:
    """Validate a TOML ``[zenoh]`` table: keys ``mode``, ``listen``, ``connect``, ``history_s``,
    and the ``tls`` / ``auth`` sub-tables.

    ``where`` names the file (for error messages). Unknown keys, bad modes and endpoints raise
    ConfigError naming ``where`` and the key. A client needs ``connect``; a router needs
    ``listen``; a peer needs at least one of them.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [zenoh] must be a table, got {type(table).__name__}")
    allowed = {"mode", "listen", "connect", "tls", "auth", "history_s"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: [zenoh] unknown key {unknown[0]!r} "
                          f"(allowed: {sorted(allowed)})")
    mode = table.get("mode", "peer")
    if mode not in _MODES:
        raise ConfigError(f"{where}: [zenoh] mode: expected one of {list(_MODES)}, got {mode!r}")
    lists: dict[str, tuple[str, ...]] = {}
    for key in ("listen", "connect"):
        value = table.get(key, [])
        if not isinstance(value, list):
            raise ConfigError(f"{where}: [zenoh] {key}: expected a list of endpoints, "
                              f"got {value!r}")
        lists[key] = tuple(_check_endpoint(ep, where, key) for ep in value)
    if mode == "client" and not lists["connect"]:
        raise ConfigError(f"{where}: [zenoh] connect: a client needs at least one endpoint")
    if mode == "router" and not lists["listen"]:
        raise ConfigError(f"{where}: [zenoh] listen: a router needs at least one endpoint")
    if mode == "peer" and not (lists["listen"] or lists["connect"]):
        raise ConfigError(f"{where}: [zenoh] a peer needs 'listen' or 'connect' endpoints")
    tls = _parse_tls(table["tls"], where) if "tls" in table else None
    auth = _parse_auth(table["auth"], where) if "auth" in table else None
    uses_tls = [ep for ep in lists["listen"] + lists["connect"] if ep.startswith(("tls/", "quic/"))]
    if uses_tls and tls is None:
        raise ConfigError(f"{where}: [zenoh] endpoint {uses_tls[0]!r} needs a [zenoh.tls] table "
                          "(root_ca, and certificate/private_key to listen)")
    if tls is not None and any(ep.startswith(("tls/", "quic/")) for ep in lists["listen"]) and \
            not (tls.certificate and tls.private_key):
        raise ConfigError(f"{where}: [zenoh.tls] certificate, private_key: a node listening on "
                          "tls/ endpoints needs its certificate and private key")
    if auth is not None and lists["listen"] and not auth.dictionary_file:
        raise ConfigError(f"{where}: [zenoh.auth] dictionary_file: a listening node needs the "
                          "file of accepted 'user:password' lines")
    return ZenohSettings(mode=mode, listen=lists["listen"], connect=lists["connect"], tls=tls,
                         auth=auth, history_s=parse_history(table, where))


def parse_history(table: dict, where: str) -> float:
    """``history_s`` of a ``[zenoh]`` table (seconds, 0 ≤ h ≤ 3600; default 60)."""
    value = table.get("history_s", DEFAULT_HISTORY_S)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: [zenoh] history_s: expected a number of seconds, "
                          f"got {value!r}")
    if not 0.0 <= float(value) <= MAX_HISTORY_S:
        raise ConfigError(f"{where}: [zenoh] history_s: must be between 0 and "
                          f"{MAX_HISTORY_S:g} s, got {value!r}")
    return float(value)


def _file_key(table: dict, key: str, where: str, section: str, required: bool) -> str:
    value = table.get(key, "")
    if not isinstance(value, str):
        raise ConfigError(f"{where}: [{section}] {key}: expected a file path, got {value!r}")
    if not value:
        if required:
            raise ConfigError(f"{where}: [{section}] {key}: required")
        return ""
    path = value if os.path.isabs(value) or where.startswith("<") else \
        os.path.join(os.path.dirname(os.path.abspath(where)), value)
    if not os.path.isfile(path):
        raise ConfigError(f"{where}: [{section}] {key}: no such file {value!r}")
    return path


def _parse_tls(table: Any, where: str) -> TlsSettings:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [zenoh.tls] must be a table, got {type(table).__name__}")
    allowed = {"root_ca", "certificate", "private_key", "mutual"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: [zenoh.tls] unknown key {unknown[0]!r} "
                          f"(allowed: {sorted(allowed)})")
    mutual = table.get("mutual", False)
    if not isinstance(mutual, bool):
        raise ConfigError(f"{where}: [zenoh.tls] mutual: expected true or false, got {mutual!r}")
    cert = _file_key(table, "certificate", where, "zenoh.tls", mutual)
    key = _file_key(table, "private_key", where, "zenoh.tls", mutual or bool(cert))
    if key and not cert:
        raise ConfigError(f"{where}: [zenoh.tls] certificate: required with private_key")
    return TlsSettings(root_ca=_file_key(table, "root_ca", where, "zenoh.tls", True),
                       certificate=cert, private_key=key, mutual=mutual)


def _parse_auth(table: Any, where: str) -> AuthSettings:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [zenoh.auth] must be a table, got {type(table).__name__}")
    allowed = {"user", "password_file", "dictionary_file"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: [zenoh.auth] unknown key {unknown[0]!r} "
                          f"(allowed: {sorted(allowed)})")
    user = table.get("user", "")
    if not isinstance(user, str) or not user or ":" in user:
        raise ConfigError(f"{where}: [zenoh.auth] user: expected a non-empty name without ':', "
                          f"got {user!r}")
    return AuthSettings(user=user,
                        password_file=_file_key(table, "password_file", where, "zenoh.auth", True),
                        dictionary_file=_file_key(table, "dictionary_file", where, "zenoh.auth",
                                                  False))


def _read_password(path: str) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            password = f.readline().rstrip("\r\n")
    except OSError as exc:
        raise ConfigError(f"[zenoh.auth] password_file: cannot read {path}: {exc}") from exc
    if not password:
        raise ConfigError(f"[zenoh.auth] password_file: {path} holds no password")
    return password


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (bind to port 0 and read it back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_settings(port: int | None = None, *, listen: bool = True) -> ZenohSettings:
    """Peer settings on ``tcp/127.0.0.1:<port>``: listening (default) or connecting to it.

    ``port=None`` picks a free port (meaningful for the listening side only).
    """
    if port is None:
        if not listen:
            raise ConfigError("loopback_settings: a connecting peer needs the listener's port")
        port = free_port()
    ep = (f"tcp/127.0.0.1:{int(port)}",)
    return ZenohSettings(mode="peer", listen=ep if listen else (), connect=() if listen else ep)


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh.Config from settings: multicast scouting off, explicit listen/connect only.

    The listen list is always set (possibly empty) so Zenoh never falls back to its default of
    every interface. Reconnection starts after 100 ms (default 1 s) so a restarted peer is found
    quickly.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000,
                                                   "period_increase_factor": 2}))
    if settings.tls is not None:
        t = settings.tls
        tls: dict[str, Any] = {"root_ca_certificate": t.root_ca}
        if t.certificate:
            tls.update(listen_certificate=t.certificate, listen_private_key=t.private_key)
        if t.mutual:
            tls.update(connect_certificate=t.certificate, connect_private_key=t.private_key,
                       enable_mtls=True)
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if settings.auth is not None:
        a = settings.auth
        usrpwd = {"user": a.user, "password": _read_password(a.password_file)}
        if a.dictionary_file:
            usrpwd["dictionary_file"] = a.dictionary_file
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session from validated settings (never the default configuration).

    A listen endpoint that cannot be bound (a port in use: another pipeline listening there) is
    a ConfigError naming it, not Zenoh's trace."""
    try:
        return zenoh.open(make_config(settings))
    except zenoh.ZError as exc:
        text = str(exc)
        reason = "address already in use" if "already in use" in text else text.split(" at /")[0]
        eps = ", ".join(settings.listen) or "-"
        raise ConfigError(f"cannot open a Zenoh session listening on {eps}: {reason} (is "
                          "another bridgeid process using that port?)") from exc


def connected(session: zenoh.Session) -> bool:
    """True when the session has a transport to at least one peer or router."""
    info = session.info
    return bool(list(info.peers_zid()) or list(info.routers_zid()))


def wait_connected(session: zenoh.Session, timeout: float) -> bool:
    """Wait up to ``timeout`` s for the session's first connection; True when it has one.

    Zenoh has no connection callback in Python: poll every 10 ms (``Event.wait`` as a
    deadline-bounded pause).
    """
    pause = threading.Event()
    deadline = time.monotonic() + timeout
    while not connected(session):
        if time.monotonic() >= deadline:
            return False
        pause.wait(0.01)
    return True


def cache_depth(kind: str, history_s: float, block_s: float | None = None) -> int:
    """Messages a Publisher caches per key of ``kind`` to cover ``history_s`` seconds.

    raw: one block every ``block_s`` seconds (the first block's duration; 100 blocks/s assumed
    when unknown), plus one; events: up to 20 per second (axle hits of a convoy); results: one per
    second at most; status: only the last.
    """
    if kind == "raw":
        per_s = 100.0 if not block_s or block_s <= 0 else 1.0 / block_s
        return max(2, math.ceil(history_s * per_s) + 1)
    if kind == "event":
        return max(64, math.ceil(20.0 * history_s))
    if kind == "result":
        return max(16, math.ceil(history_s))
    return 1


# --------------------------------------------------------------------------------------------
# Keys

_SAFE = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")
_PCT_RE = re.compile(r"%([0-9A-F]{2})")


def name_to_chunk(name: str) -> str:
    """Map a channel or site name to one legal key chunk (percent-encoding, see module doc)."""
    if not name:
        raise DataError("empty name cannot be a Zenoh key chunk")
    return "".join(chr(c) if c in _SAFE else f"%{c:02X}" for c in name.encode("utf-8"))


def chunk_to_name(chunk: str) -> str:
    """Inverse of :func:`name_to_chunk`."""
    raw = bytearray()
    i = 0
    while i < len(chunk):
        if chunk[i] == "%":
            m = _PCT_RE.match(chunk, i)
            if m is None:
                raise DataError(f"key chunk {chunk!r}: bad escape at position {i}")
            raw.append(int(m[1], 16))
            i += 3
        else:
            raw += chunk[i].encode("utf-8")
            i += 1
    return raw.decode("utf-8")


def site_prefix(site: str) -> str:
    """``bridgeid/<site>``."""
    return f"{KEY_ROOT}/{name_to_chunk(site)}"


def raw_key(site: str, channel: str) -> str:
    """``bridgeid/<site>/raw/<sensor>``, e.g. ``raw_key("a9", "w:s4") == "bridgeid/a9/raw/w%3As4"``."""
    return f"{site_prefix(site)}/raw/{name_to_chunk(channel)}"


def preview_key(site: str, channel: str) -> str:
    """``bridgeid/<site>/preview/<sensor>``."""
    return f"{site_prefix(site)}/preview/{name_to_chunk(channel)}"


def event_key(site: str) -> str:
    """``bridgeid/<site>/event``."""
    return f"{site_prefix(site)}/event"


def result_key(site: str) -> str:
    """``bridgeid/<site>/result``."""
    return f"{site_prefix(site)}/result"


def status_key(site: str) -> str:
    """``bridgeid/<site>/status``."""
    return f"{site_prefix(site)}/status"


def key_for(site: str, kind: str, channel: str = "") -> str:
    """The key of a topic kind (``raw``, ``preview`` need a channel)."""
    spec = wire.topic_spec(kind)
    if spec.per_channel:
        if not channel:
            raise DataError(f"topic kind {kind!r} needs a channel name")
        return f"{site_prefix(site)}/{kind}/{name_to_chunk(channel)}"
    return f"{site_prefix(site)}/{kind}"


def parse_key(key: str) -> tuple[str, str, str]:
    """``"bridgeid/a9/raw/w%3As4"`` -> ``("a9", "raw", "w:s4")``; channel ``""`` for global kinds."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise DataError(f"key {key!r}: expected '{KEY_ROOT}/<site>/<kind>[/<sensor>]'")
    site, kind = chunk_to_name(parts[1]), parts[2]
    spec = wire.topic_spec(kind)
    rest = parts[3:]
    if spec.per_channel:
        if len(rest) != 1:
            raise DataError(f"key {key!r}: kind {kind!r} needs exactly one sensor chunk")
        return site, kind, chunk_to_name(rest[0])
    if rest:
        raise DataError(f"key {key!r}: kind {kind!r} takes no sensor chunk")
    return site, kind, ""


# --------------------------------------------------------------------------------------------
# Publisher and Subscriber share how they hold a session


class _SessionUser:
    """Holds a Zenoh session: its own (opened from ZenohSettings, closed with it) or a shared
    open one (left open); a context manager."""

    def _take_session(self, target: ZenohSettings | zenoh.Session) -> None:
        self._own = isinstance(target, ZenohSettings)
        self._session = open_session(target) if self._own else target

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def _release(self, entities: list[Any]) -> None:
        """Undeclare Zenoh entities (a shared session may be closed already), then close the
        session if it is this object's own."""
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        if self._own:
            self._session.close()

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Outlet:
    """One key of a Publisher: its Zenoh publisher and, for numbered kinds, the next sequence
    number and the lock that keeps numbering, caching and sending in one order."""

    __slots__ = ("key", "lock", "numbered", "seq", "zpub")

    def __init__(self, key: str, zpub: Any, numbered: bool) -> None:
        self.key = key
        self.zpub = zpub
        self.numbered = numbered
        self.seq = 0
        self.lock = threading.Lock()


class Publisher(_SessionUser):
    """Publishes bridgeid messages of one site; a context manager.

    ``target`` is ZenohSettings (the Publisher opens and closes its own session) or an open
    zenoh.Session (shared; not closed here). Zenoh publishers are declared lazily, one per key.
    Raw data, events, results and status use ``CongestionControl.BLOCK`` (the default DROP
    loses samples silently under load); previews use DROP, a viewer may skip frames.

    Every message but previews is numbered: a 16-byte attachment holds this publisher's stream
    id and the message's sequence number on its key (:mod:`pipeline.core.history`), so a subscriber
    puts them in order, drops duplicates and counts what it missed.

    ``publish_*`` return the bytes they sent, so a recorder in the same process can log exactly
    those bytes. Counts per kind are in :attr:`counts`. Thread-safe.

    history_s: seconds of messages kept per key for a late subscriber (default: the settings'
    ``history_s``, or 60 s with a shared session; 0: none). The last :func:`cache_depth`
    messages of each numbered key are then kept and served to history queries
    (:class:`pipeline.core.history.HistoryCache`).
    """

    def __init__(self, target: ZenohSettings | zenoh.Session, site: str, *,
                 history_s: float | None = None) -> None:
        if history_s is None:
            history_s = (target.history_s if isinstance(target, ZenohSettings)
                         else DEFAULT_HISTORY_S)
        self.history_s = float(history_s)
        self._take_session(target)
        self.site = site
        self._prefix = site_prefix(site)  # validates the site name early
        self.stream_id = hist.new_stream_id()
        self._cache = (hist.HistoryCache(self._session, self._prefix, self.stream_id)
                       if self.history_s > 0 else None)
        self._outlets: dict[tuple[str, str], _Outlet] = {}  # (kind, channel) →
        self._lock = threading.Lock()
        self._closed = False
        self.counts: dict[str, int] = {k: 0 for k in wire.TOPICS}

    def _outlet(self, kind: str, channel: str, block_s: float | None = None) -> _Outlet:
        out = self._outlets.get((kind, channel))
        if out is None:
            with self._lock:
                if self._closed:
                    raise DataError(f"publisher of site {self.site!r} is closed")
                out = self._outlets.get((kind, channel))
                if out is None:
                    key = key_for(self.site, kind, channel)
                    out = self._outlets[(kind, channel)] = self._declare(key, kind, block_s)
        return out

    def _declare(self, key: str, kind: str, block_s: float | None) -> _Outlet:
        encoding = zenoh.Encoding(wire.topic_spec(kind).zenoh_encoding)
        if kind == "preview":  # a viewer may skip frames: DROP, not numbered, no history
            return _Outlet(key, self._session.declare_publisher(
                key, encoding=encoding, congestion_control=zenoh.CongestionControl.DROP), False)
        if self._cache is not None:
            self._cache.add_key(key, encoding, cache_depth(kind, self.history_s, block_s))
        return _Outlet(key, self._session.declare_publisher(
            key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK), True)

    def publish_bytes(self, kind: str, data: bytes, channel: str = "",
                      block_s: float | None = None) -> None:
        """Publish already-encoded bytes of a kind (replay uses this to send what it read).

        block_s: for raw data, the duration of a block (sizes the history cache of a new key).
        """
        if self._closed:
            raise DataError(f"publisher of site {self.site!r} is closed")
        out = self._outlet(kind, channel, block_s)
        if not out.numbered:
            out.zpub.put(data)
        else:
            with out.lock:  # one order for the number, the cache and the wire
                seq = out.seq
                out.seq += 1
                if self._cache is not None:
                    self._cache.append(out.key, seq, data)  # before the put: overlap, no hole
                out.zpub.put(data, attachment=hist.header(self.stream_id, seq))
        self.counts[kind] += 1

    def publish_block(self, b: SampleBlock) -> bytes:
        data = wire.encode_block(b)
        self.publish_bytes("raw", data, b.channel, b.n / b.rate_hz if b.rate_hz > 0 else None)
        return data

    def publish_preview(self, b: SampleBlock, factor: int) -> bytes:
        data = wire.encode_preview(b, factor)
        self.publish_bytes("preview", data, b.channel)
        return data

    def publish_event(self, e: Event) -> bytes:
        data = wire.encode_event(e)
        self.publish_bytes("event", data)
        return data

    def publish_result(self, result: dict) -> bytes:
        data = wire.encode_json(result, "bridgeid.Result")
        self.publish_bytes("result", data)
        return data

    def publish_status(self, status: dict) -> bytes:
        data = wire.encode_json(status, "bridgeid.Status")
        self.publish_bytes("status", data)
        return data

    def wait_for_subscribers(self, kind: str, channel: str = "", timeout: float = 10.0) -> bool:
        """Wait until a subscriber matches the key of (kind, channel); True when one does.

        A sender that must not lose the first messages to a subscriber without history (replay,
        tests) waits here first. Zenoh reports matching once the subscriber's declaration has
        reached this session, after which a BLOCK put reaches it.
        """
        return _wait_matching(self._outlet(kind, channel).zpub, timeout)

    def close(self) -> None:
        """Undeclare the publishers and close the session if this object opened it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pubs = [out.zpub for out in self._outlets.values()]
            self._outlets = {}
        if self._cache is not None:
            self._cache.close()
        self._release(pubs)


# --------------------------------------------------------------------------------------------
# Subscriber


class Received(NamedTuple):
    """One message received: kind, Zenoh key, channel (``""`` for global kinds), the payload bytes
    exactly as published, the decoded object (SampleBlock, Event or dict), and whether it came
    from a publisher's history cache rather than live."""

    kind: str
    key: str
    channel: str
    payload: bytes
    decoded: Any
    from_history: bool = False


@dataclass
class SubscriberStats:
    """Counters of a Subscriber: messages delivered per kind, rejected (undecodable or foreign
    keys) with the last reason, messages the publishers' sequence numbers show were missed for
    good (a lower bound: a loss after the last message that came cannot be seen), duplicates
    dropped, messages delivered from the publishers' caches, and of those the ones that filled
    gaps in live streams (``recovered``)."""

    delivered: dict[str, int] = field(default_factory=lambda: {k: 0 for k in wire.TOPICS})
    rejected: int = 0
    last_error: str = ""
    missed: int = 0
    duplicates: int = 0
    from_history: int = 0
    recovered: int = 0


HISTORY_WAIT_S = 2.0  # longest wait for a remote history cache to be known before asking
RANGE_WAIT_S = 2.0  # the same for one stream's missing range (a live message proved it exists)
RANGE_TIMEOUT_S = 5.0  # a range query holds its stream: a cache that never answers is given up


class Subscriber(_SessionUser):
    """Subscribes to ``bridgeid/<site>/**`` and delivers :class:`Received` messages.

    Either ``callback`` (called on Zenoh's thread, must be quick) or a bounded FIFO queue of
    ``maxsize`` items read with :meth:`get` / iteration. When the queue is full, Zenoh's delivery
    thread waits: with BLOCK congestion control on the publisher that back-pressure reaches the
    sender, so nothing is dropped. Undecodable messages are counted in :attr:`stats`, not
    delivered. ``kinds`` restricts delivery (e.g. ``{"raw", "event"}``); ``decode=False`` gives
    ``decoded=None`` (the recorder needs only the bytes).

    Numbered messages (see :class:`Publisher`) come in order per publisher and key, once each;
    gaps in their numbers are counted in ``stats.missed``, unless (with history) the publisher's
    cache fills them: the stream is then held until it has answered (``stats.recovered``).

    history: first catch up from the remote publishers' caches (:mod:`pipeline.core.history`): live
    messages are held until the caches have answered, then each stream is delivered as its
    history followed by the live messages, once each and in order
    (``Received.from_history`` tells which is which). :attr:`history_complete` is set when the
    catch-up is over, and :attr:`catch_up_count` is then the number of messages it delivered.
    Declare it once the session is connected (:func:`wait_connected`); it waits up to
    ``history_wait_s`` for a remote cache to be known before it asks.
    """

    def __init__(self, target: ZenohSettings | zenoh.Session, site: str, *,
                 callback: Callable[[Received], None] | None = None, maxsize: int = 4096,
                 kinds: set[str] | frozenset[str] | None = None, decode: bool = True,
                 history: bool = False, history_wait_s: float = HISTORY_WAIT_S) -> None:
        self._take_session(target)
        self.site = site
        self.stats = SubscriberStats()
        self._callback = callback
        self._queue: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self._kinds = frozenset(kinds) if kinds is not None else None
        self._decode = decode
        self._closed = False
        self.history = history
        self._history_wait_s = history_wait_s
        self._prefix = prefix = site_prefix(site)
        self._history_root = hist.history_prefix(prefix)
        self._tracker = hist.StreamTracker(self._deliver, self._history_query, prefix,
                                           history=history, on_miss=self._on_miss)
        self.history_complete = self._tracker.complete
        self._sub = self._session.declare_subscriber(f"{prefix}/**", self._on_sample)
        self._tracker.start()

    @property
    def catch_up_count(self) -> int:
        """Messages delivered by the catch-up (final once :attr:`history_complete` is set)."""
        return self._tracker.catch_up_delivered

    def _on_miss(self, n: int, key: str) -> None:
        self.stats.missed = self._tracker.missed  # (set here: the tracker counts under its lock)
        self.stats.last_error = f"{key}: {n} message(s) missed"

    def _accept(self, key: str, payload_bytes: Callable[[], bytes],
                from_history: bool) -> Received | None | bool:
        """The Received for a message on ``key``; None when it is rejected (counted); False when
        its kind is not wanted here."""
        try:
            _, kind, channel = parse_key(key)
            if self._kinds is not None and kind not in self._kinds:
                return False
            payload = payload_bytes()
            decoded = wire.decode(kind, payload) if self._decode else None
        except DataError as exc:
            self.stats.rejected += 1
            self.stats.last_error = f"{key}: {exc}"
            return None
        return Received(kind, key, channel, payload, decoded, from_history)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        msg = self._accept(key, sample.payload.to_bytes, False)
        if msg is False:
            return
        numbered = hist.parse_header(sample.attachment)
        if numbered is None or (msg is not None and msg.kind == "preview"):
            if msg is not None:
                self._deliver(msg, False)
            return
        self._tracker.live(key, numbered[0], numbered[1], msg)

    def _history_query(self, selector: str | None) -> Iterator[tuple[str, int, int, Any]]:
        """Run one history query (None: everything, after waiting for a remote cache to be
        known) and yield (live key, stream, seq, Received or None) for each reply."""
        if self._closed:
            return
        querier = self._session.declare_querier(
            f"{self._history_root}/**" if selector is None else selector.split("?", 1)[0],
            consolidation=zenoh.ConsolidationMode.NONE, target=zenoh.QueryTarget.ALL,
            allowed_destination=zenoh.Locality.REMOTE,
            timeout=hist.QUERY_TIMEOUT_S if selector is None else RANGE_TIMEOUT_S,
            congestion_control=zenoh.CongestionControl.BLOCK)  # replies take the query's QoS
        try:
            _wait_matching(querier, self._history_wait_s if selector is None else RANGE_WAIT_S)
            params = selector.split("?", 1)[1] if selector is not None else None
            for reply in querier.get(parameters=params):
                sample = reply.ok
                numbered = hist.parse_header(sample.attachment) if sample is not None else None
                hkey = str(sample.key_expr) if sample is not None else ""
                if numbered is None or not hkey.startswith(self._history_root + "/"):
                    continue
                key = self._prefix + hkey[len(self._history_root):]  # the live key
                msg = self._accept(key, sample.payload.to_bytes, True)
                if msg is not False:
                    yield key, numbered[0], numbered[1], msg
        finally:
            try:
                querier.undeclare()
            except zenoh.ZError:
                pass  # the session closed meanwhile

    def _deliver(self, msg: Received, from_history: bool) -> None:
        self.stats.delivered[msg.kind] += 1
        if from_history:
            self.stats.from_history += 1
            self.stats.recovered = self._tracker.recovered
        if self._callback is not None:
            if not self._closed:
                self._callback(msg)
            return
        while not self._closed:
            try:
                self._queue.put(msg, timeout=0.5)
                return
            except queue.Full:
                continue  # back-pressure; re-check closed so close() never deadlocks

    def get(self, timeout: float | None = None) -> Received:
        """Next message (FIFO); raises ``queue.Empty`` after ``timeout`` seconds."""
        if self._callback is not None:
            raise DataError("this Subscriber delivers to a callback, not a queue")
        return self._queue.get(timeout=timeout)

    def __iter__(self) -> Iterator[Received]:
        while True:
            yield self.get()

    def close(self) -> None:
        """Undeclare the subscriber and close the session if this object opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._tracker.close()
        self.stats.duplicates = self._tracker.duplicates
        self._release([self._sub])


def _wait_matching(entity: Any, timeout: float) -> bool:
    """Wait up to ``timeout`` s until a Zenoh publisher matches a subscriber, or a querier a
    queryable; True when it does."""
    matched = threading.Event()
    listener = entity.declare_matching_listener(
        lambda status: matched.set() if status.matching else None)
    try:
        return bool(entity.matching_status.matching) or matched.wait(timeout)
    finally:
        listener.undeclare()
