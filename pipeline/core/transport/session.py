"""A Zenoh session opened from validated settings only (multicast scouting off, explicit
endpoints), and the session holding shared by publisher and subscriber."""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Self

import zenoh

from pipeline.core.errors import ConfigError
from pipeline.core.site.transport import ZenohSettings, _read_password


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
