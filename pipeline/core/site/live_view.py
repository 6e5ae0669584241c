"""The ``[live_view]`` table: where the Foxglove live view is served (:mod:`pipeline.service.live_view`).

The view is served on ``127.0.0.1`` unless the site file names another interface *and* says
``remote = true``: a field laptop on a site network must not show its signals to that network by
a typo. The host follows the rules of a ``[zenoh]`` endpoint (:mod:`pipeline.core.site.transport`):
an explicit interface address, never a wildcard (``0.0.0.0``, ``::``).

Which port, and what a port in use does (:func:`resolve_live_view`):

- ``--foxglove-port N`` on the command line wins, then ``[live_view] port``, then the
  command's default: :data:`DEFAULT_VIEW_PORT` (8765, Foxglove's usual port) for ``live`` and
  ``demo``, none for ``bridgeid pipeline`` alone (a building block of other deployments);
- ``0`` (either way) turns the view off;
- a port the user chose (command line or site file) must be free: a port in use is an error and
  nothing starts; the default port in use only warns (one line) and the run goes on without the
  view, so a second ``bridgeid demo`` on the same laptop still runs.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table

#: Foxglove's usual WebSocket port, used when neither the command line nor the site says
DEFAULT_VIEW_PORT = 8765
#: Highest rate per plotted channel, Hz (a plot needs no more; the view stays cheap)
DEFAULT_MAX_RATE_HZ = 100.0
MAX_RATE_RANGE_HZ = (1.0, 1000.0)
_WILDCARD_HOSTS = {"0.0.0.0", "::", "[::]", "*", ""}


@dataclass(frozen=True)
class LiveViewSettings:
    """Validated ``[live_view]`` settings.

    host: the interface address served on (loopback unless ``remote``); port: TCP port, 0 = no
    view, None = not given (the command's default applies); remote: the site declares that a
    non-loopback host is meant; max_rate_hz: highest rate of a plotted channel, Hz.
    """

    host: str = "127.0.0.1"
    port: int | None = None
    remote: bool = False
    max_rate_hz: float = DEFAULT_MAX_RATE_HZ


@dataclass(frozen=True)
class LiveViewRequest:
    """The view a run should serve: host, port (> 0), max_rate_hz, and ``required``: the user
    chose the port, so a port in use is an error (else a warning, and no view)."""

    host: str
    port: int
    max_rate_hz: float
    required: bool


LIVE_VIEW = declare(
    "live_view", "Where the Foxglove live view is served (loopback unless `remote = true`).",
    Key("host", str, "127.0.0.1", doc="interface address or 'localhost'; never a wildcard"),
    Key("port", int, None, nonneg=True, default_doc="the command's (8765 for live and demo)",
        doc="TCP port, 0..65535 (0: no view)"),
    Key("remote", bool, False, doc="serving on a non-loopback host is meant"),
    Key("max_rate_hz", NUM, DEFAULT_MAX_RATE_HZ, "Hz", positive=True,
        doc=f"highest rate of a plotted channel, {MAX_RATE_RANGE_HZ[0]:g} … "
        f"{MAX_RATE_RANGE_HZ[1]:g}"),
)


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_live_view(table: dict, where: str) -> LiveViewSettings:
    """Validate a TOML ``[live_view]`` table (keys ``host``, ``port``, ``remote``,
    ``max_rate_hz``); ConfigError ``<file>: live_view.<key>: <why>``."""
    t = Table(table, where, "live_view")
    host = t.get("host")
    remote = t.get("remote")
    if host in _WILDCARD_HOSTS:
        t.fail("live_view.host", f"give an explicit interface address, not a wildcard "
               f"({host!r})")
    if not is_loopback(host):
        try:
            ipaddress.ip_address(host.strip("[]"))
        except ValueError:
            t.fail("live_view.host", f"expected an IP address or 'localhost', got {host!r}")
        if not remote:
            t.fail("live_view.host", f"{host!r} is not a loopback address; serving the live "
                   "view on another interface needs 'remote = true' in [live_view]")
    port = t.get("port")
    if port is not None and port > 65535:
        t.fail("live_view.port", f"must be 0..65535 (0: no view), got {port}")
    rate = t.get("max_rate_hz")
    if not MAX_RATE_RANGE_HZ[0] <= rate <= MAX_RATE_RANGE_HZ[1]:
        t.fail("live_view.max_rate_hz", f"{rate:g} Hz is outside [{MAX_RATE_RANGE_HZ[0]:g}, "
               f"{MAX_RATE_RANGE_HZ[1]:g}] Hz")
    t.done()
    return LiveViewSettings(host=host, port=port, remote=remote, max_rate_hz=float(rate))


def resolve_live_view(settings: LiveViewSettings | None, cli_port: int | None,
                      default_port: int, *, if_free: bool = False) -> LiveViewRequest | None:
    """The view to serve, or None for none (port 0). ``cli_port``: ``--foxglove-port`` (None
    when not given); ``default_port``: the command's own (8765 for ``live`` and ``demo``, 0 for
    ``pipeline``), served only if free. ``if_free``: the command-line port is such a default,
    passed on by ``live``/``demo`` to their pipeline child. See the module docstring."""
    settings = settings or LiveViewSettings()
    if cli_port is not None:
        port, required = cli_port, not if_free
    elif settings.port is not None:
        port, required = settings.port, True
    else:
        port, required = default_port, False
    if port == 0:
        return None
    return LiveViewRequest(settings.host, port, settings.max_rate_hz, required)
