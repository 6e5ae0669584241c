"""Zenoh settings: the ``[zenoh]`` table validated (mode, endpoints with no wildcard address,
TLS, user/password authentication, history), and loopback settings for tools and tests."""

from __future__ import annotations

import os
import re
import socket
from dataclasses import dataclass
from typing import Any

from pipeline.core.errors import ConfigError
from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table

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


ZENOH = declare(
    "zenoh", "The Zenoh transport between acquisition and pipeline. Every endpoint is "
    "`<proto>/<host>:<port>` with an explicit host (no `0.0.0.0` or `[::]`) and port; "
    "protocols " + ", ".join(_PROTOCOLS) + ". A client needs `connect`, a router `listen`, "
    "a peer one of them (or the command line's).",
    Key("mode", str, "peer", choices=_MODES, doc="the node's role"),
    Key("listen", list, (), doc="endpoints to listen on, e.g. [\"tcp/127.0.0.1:7447\"]"),
    Key("connect", list, (), doc="endpoints to connect to"),
    Key("history_s", NUM, DEFAULT_HISTORY_S, "s", range=(0.0, MAX_HISTORY_S),
        doc="messages each publisher keeps for a late or restarted subscriber (0: none)"),
    Key("tls", dict, None, doc="TLS ([zenoh.tls]), needed by tls/ and quic/ endpoints"),
    Key("auth", dict, None, doc="user/password authentication ([zenoh.auth])"),
)
TLS = declare(
    "zenoh.tls", "PEM files of TLS (a relative path is relative to the site file).",
    Key("root_ca", str, doc="CA certificate that signed the peers' certificates"),
    Key("certificate", str, "", doc="this node's certificate (to listen on tls/; with mutual)"),
    Key("private_key", str, "", doc="this node's private key (with certificate)"),
    Key("mutual", bool, False, doc="mutual TLS: present the certificate when connecting too"),
)
AUTH = declare(
    "zenoh.auth", "User/password authentication; the password is never in the site file.",
    Key("user", str, doc="the name this node presents (non-empty, no ':')"),
    Key("password_file", str, doc="file whose first line is its password"),
    Key("dictionary_file", str, "", doc="a listening node: file of accepted 'user:password' "
        "lines"),
)


def _check_endpoint(ep: Any, where: str, key: str) -> str:
    if not isinstance(ep, str):
        raise ConfigError(f"{where}: zenoh.{key}: endpoint must be a string, got {ep!r}")
    m = _ENDPOINT_RE.match(ep)
    if m is None:
        raise ConfigError(f"{where}: zenoh.{key}: endpoint {ep!r} is not "
                          f"'<proto>/<host>:<port>' (e.g. 'tcp/127.0.0.1:7447')")
    if m["proto"] not in _PROTOCOLS:
        raise ConfigError(f"{where}: zenoh.{key}: endpoint {ep!r}: protocol must be one of "
                          f"{list(_PROTOCOLS)}")
    if m["host"] in _WILDCARD_HOSTS:
        raise ConfigError(f"{where}: zenoh.{key}: endpoint {ep!r}: give an explicit interface "
                          f"address, not a wildcard")
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"{where}: zenoh.{key}: endpoint {ep!r}: port must be 1..65535")
    return ep


def parse_zenoh(table: dict, where: str, *, check_files: bool = True,
                endpoints_required: bool = True) -> ZenohSettings:
    """Validate a TOML ``[zenoh]`` table: keys ``mode``, ``listen``, ``connect``, ``history_s``,
    and the ``tls`` / ``auth`` sub-tables.

    ``where`` names the file (for error messages). endpoints_required: off when the command
    line may give the endpoints (a site file's ``[zenoh]`` with only ``history_s``). check_files: the TLS and password files
    must exist (off for a site file stored in a log, read on another machine). Unknown keys, bad modes and endpoints raise
    ConfigError naming ``where`` and the key. A client needs ``connect``; a router needs
    ``listen``; a peer needs at least one of them.
    """
    t = Table(table, where, "zenoh")
    mode = t.get("mode")
    lists: dict[str, tuple[str, ...]] = {}
    for key in ("listen", "connect"):
        value = table.get(key, [])
        if not isinstance(value, list):
            t.fail(f"zenoh.{key}", f"expected a list of endpoints, got {value!r}")
        lists[key] = tuple(_check_endpoint(ep, where, key) for ep in t.get(key))
    if endpoints_required:
        check_endpoints(mode, lists["listen"], lists["connect"], where)
    tls = _parse_tls(table["tls"], where, check_files) if "tls" in table else None
    auth = _parse_auth(table["auth"], where, check_files) if "auth" in table else None
    uses_tls = [ep for ep in lists["listen"] + lists["connect"] if ep.startswith(("tls/", "quic/"))]
    if uses_tls and tls is None:
        raise ConfigError(f"{where}: zenoh.tls: endpoint {uses_tls[0]!r} needs a [zenoh.tls] table "
                          "(root_ca, and certificate/private_key to listen)")
    if tls is not None and any(ep.startswith(("tls/", "quic/")) for ep in lists["listen"]) and \
            not (tls.certificate and tls.private_key):
        raise ConfigError(f"{where}: zenoh.tls.certificate, private_key: a node listening on "
                          "tls/ endpoints needs its certificate and private key")
    if auth is not None and lists["listen"] and not auth.dictionary_file:
        raise ConfigError(f"{where}: zenoh.auth.dictionary_file: a listening node needs the "
                          "file of accepted 'user:password' lines")
    return ZenohSettings(mode=mode, listen=lists["listen"], connect=lists["connect"], tls=tls,
                         auth=auth, history_s=parse_history(table, where))


def parse_history(table: dict, where: str) -> float:
    """``history_s`` of a ``[zenoh]`` table (seconds, 0 ≤ h ≤ 3600; default 60)."""
    value = table.get("history_s", DEFAULT_HISTORY_S)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and \
            not 0.0 <= float(value) <= MAX_HISTORY_S:
        raise ConfigError(f"{where}: zenoh.history_s: must be between 0 and "
                          f"{MAX_HISTORY_S:g} s, got {value!r}")
    return float(Table({"history_s": value}, where, "zenoh").get("history_s"))


def check_endpoints(mode: str, listen: tuple[str, ...], connect: tuple[str, ...],
                    where: str) -> None:
    """A client needs ``connect``, a router ``listen``, a peer one of them (ConfigError)."""
    if mode == "client" and not connect:
        raise ConfigError(f"{where}: zenoh.connect: a client needs at least one endpoint")
    if mode == "router" and not listen:
        raise ConfigError(f"{where}: zenoh.listen: a router needs at least one endpoint")
    if mode == "peer" and not (listen or connect):
        raise ConfigError(f"{where}: zenoh.listen, zenoh.connect: a peer needs 'listen' or 'connect' endpoints")


def _file_key(table: dict, key: str, where: str, section: str, required: bool,
              check_files: bool = True) -> str:
    value = table.get(key, "")
    if not isinstance(value, str):
        raise ConfigError(f"{where}: {section}.{key}: expected a file path, got {value!r}")
    if not value:
        if required:
            raise ConfigError(f"{where}: {section}.{key}: required")
        return ""
    path = value if os.path.isabs(value) or where.startswith("<") else \
        os.path.join(os.path.dirname(os.path.abspath(where)), value)
    if check_files and not os.path.isfile(path):
        raise ConfigError(f"{where}: {section}.{key}: no such file {value!r}")
    return path


def _parse_tls(table: Any, where: str, check_files: bool = True) -> TlsSettings:
    mutual = Table(table, where, "zenoh.tls").get("mutual")
    cert = _file_key(table, "certificate", where, "zenoh.tls", mutual, check_files)
    key = _file_key(table, "private_key", where, "zenoh.tls", mutual or bool(cert), check_files)
    if key and not cert:
        raise ConfigError(f"{where}: zenoh.tls.certificate: required with private_key")
    return TlsSettings(root_ca=_file_key(table, "root_ca", where, "zenoh.tls", True, check_files),
                       certificate=cert, private_key=key, mutual=mutual)


def _parse_auth(table: Any, where: str, check_files: bool = True) -> AuthSettings:
    Table(table, where, "zenoh.auth")  # known keys only
    user = table.get("user", "")
    if not isinstance(user, str) or not user or ":" in user:
        raise ConfigError(f"{where}: zenoh.auth.user: expected a non-empty name without ':', "
                          f"got {user!r}")
    return AuthSettings(user=user,
                        password_file=_file_key(table, "password_file", where, "zenoh.auth", True,
                                                      check_files),
                        dictionary_file=_file_key(table, "dictionary_file", where, "zenoh.auth",
                                                  False, check_files))


def _read_password(path: str) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            password = f.readline().rstrip("\r\n")
    except OSError as exc:
        raise ConfigError(f"zenoh.auth.password_file: cannot read {path}: {exc}") from exc
    if not password:
        raise ConfigError(f"zenoh.auth.password_file: {path} holds no password")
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
