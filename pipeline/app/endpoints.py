"""Zenoh settings of a command: ``--listen``/``--connect``/``--to`` on the command line, checked
by the rules of the site file's ``[zenoh]`` table."""

from __future__ import annotations

from pipeline.core.site.config import SiteConfig
from pipeline.core.site.transport import check_endpoints
from pipeline.core.transport import DEFAULT_HISTORY_S, ZenohSettings, parse_zenoh


def command_line_settings(site: SiteConfig, listen: list[str] | None,
                          connect: list[str] | None) -> ZenohSettings:
    """Peer settings from ``--listen``/``--connect``, validated by the rules of the site file's
    ``[zenoh]`` table (no wildcard address, ``<proto>/<host>:<port>``), keeping its
    ``history_s``."""
    table = {"listen": list(listen or []), "connect": list(connect or []),
             "history_s": site.zenoh.history_s if site.zenoh else DEFAULT_HISTORY_S}
    return parse_zenoh(table, "command line (--listen/--connect/--to)")


def pipeline_settings(site: SiteConfig, listen: list[str] | None,
                      connect: list[str] | None) -> ZenohSettings:
    """Zenoh settings of the pipeline process: the command line wins, then [zenoh], then the
    loopback default tcp/127.0.0.1:7447 (listening). Endpoints given on the command line obey
    the site file's rules and keep its ``[zenoh] history_s``."""
    if listen or connect:
        return command_line_settings(site, listen, connect)
    if site.zenoh is not None:
        check_endpoints(site.zenoh.mode, site.zenoh.listen, site.zenoh.connect, site.path)
        return site.zenoh
    return ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:7447",))
