"""The live view in the pipeline process, as the commands start it and talk about it.

``bridgeid live`` and ``bridgeid demo`` resolve the view (:func:`~pipeline.core.site.live_view.
resolve_live_view`) and hand it to their pipeline child as ``--foxglove-port N`` (with
``--foxglove-if-free`` for their default port). The child serves it before it opens its log and
tells the parent on stdout: ``VIEW <url>``, ``VIEW-OFF <why>`` (the default port was taken: the
run goes on without it), or ``ERROR <why>`` and exit status 2 (a port the user chose is taken).
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.core.site.config import SiteConfig
from pipeline.core.site.live_view import LiveViewRequest

VIEW_FAILED = object()  # start_view's answer when the parent has been told (ERROR line)
LAYOUT = "docs/foxglove-layout.json"


def child_view_args(view: LiveViewRequest | None) -> list[str]:
    """The pipeline child's options for ``view`` (None: ``--foxglove-port 0``)."""
    if view is None:
        return ["--foxglove-port", "0"]
    return ["--foxglove-port", str(view.port), *([] if view.required else
                                                  ["--foxglove-if-free"])]


def start_view(site: SiteConfig, request: LiveViewRequest | None,
               say: Callable[[str], None], json_lines: bool):
    """The pipeline process's live view (a started LiveView), None (off, or its default port
    taken: a ``VIEW-OFF`` line), or VIEW_FAILED (a chosen port taken, ``ERROR`` line said, with
    ``json_lines``; without, LiveViewError is raised). Says ``VIEW <url>`` once serving."""
    from pipeline.service.live_view import LiveView, LiveViewError

    if request is None:
        return None
    try:
        view = LiveView.start(site, request)
    except LiveViewError as exc:
        if not request.required:
            say(f"VIEW-OFF {exc}; going on without it (--foxglove-port N: another port, 0: none)")
            return None
        why = f"{exc} (chosen with --foxglove-port or [live_view] port; 0: no view)"
        if json_lines:
            say(f"ERROR {why}")
            return VIEW_FAILED
        raise LiveViewError(why) from exc
    say(f"VIEW {view.url}")
    return view


def view_notice(line: str) -> str:
    """The terminal line of a child's VIEW / VIEW-OFF line."""
    if line.startswith("VIEW "):
        return (f"bridgeid: live view on {line[5:]} (Foxglove: open connection → Foxglove "
                f"WebSocket; layout {LAYOUT})")
    return f"bridgeid: live view off: {line.removeprefix('VIEW-OFF ')}"
