"""A Zenoh router process: ``bridgeid router --listen EP [--listen EP2 ...]``.

On a long bridge (or several bridges) acquisition nodes and the pipeline run on different hosts;
they connect (as clients or peers) to a router in between, which forwards every message. The
router listens only on the endpoints given (explicit interface addresses, never a wildcard, see
:class:`~pipeline.core.transport.ZenohSettings`), with multicast scouting off; it may also ``--connect``
to other routers. It prints ``READY <endpoints>`` once the session is open and runs until SIGTERM
or SIGINT, then closes the session, says which signal stopped it on one line and exits 128 + its
number (143, 130).
"""

from __future__ import annotations

import threading

from pipeline.core.transport import ZenohSettings, open_session, parse_zenoh


def router_settings(listen: list[str], connect: list[str] | None = None) -> ZenohSettings:
    """Validated router settings (ConfigError on a bad or wildcard endpoint)."""
    return parse_zenoh({"mode": "router", "listen": list(listen),
                        "connect": list(connect or [])}, "bridgeid router command line")


def run_router(settings: ZenohSettings, stop: threading.Event | None = None) -> int:
    """Open a router session from ``settings`` and hold it until ``stop`` is set or
    SIGTERM/SIGINT comes (when called from the main thread): 0 when ``stop`` ended it, else
    128 + the signal's number."""
    from pipeline.app.supervise import StopSignals

    with StopSignals() as signals:
        stop = stop or signals.event
        session = open_session(settings)
        try:
            print("READY " + " ".join(settings.listen), flush=True)
            while not stop.wait(1.0):
                pass
        finally:
            session.close()
    return signals.exit_status("router", None) or 0


def run(args) -> int:
    return run_router(router_settings(args.listen, args.connect))
