"""``bridgeid replay LOG``: a log re-identified in-process, or republished to a pipeline
(``--to ENDPOINT``)."""

from __future__ import annotations

import sys

from pipeline.app.outcome import reproduced_status
from pipeline.app.status_lines import print_site_notes


def run(args) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.core.site.config import load_site
    from replay.reidentify import compare_stages, describe_reproduction, reidentify

    _refuse_unused_replay_options(args)
    site = load_site(args.config) if args.config else None
    print_site_notes(site)
    if args.to is None:
        def progress(n, total):
            print(f"\rreplay: {n}/{total} messages ({n / max(total, 1):.0%})", end="",
                  file=sys.stderr, flush=True)

        re = reidentify(args.log, site, on_result=lambda r: print(format_result_line(r)),
                        progress=progress, diagnose=args.diagnose is not False)
        print(file=sys.stderr)
        diff = compare_stages(re.results, re.logged)
        print(f"replayed {re.messages} messages in-process: {len(re.results)} passage(s); "
              f"logged results reproduced: {describe_reproduction(diff)}")
        return reproduced_status(re.logged, diff)
    from pipeline.app.endpoints import command_line_settings
    from pipeline.core.errors import DeviceError
    from pipeline.core.transport import Publisher
    from replay.player import Player
    from replay.reader import open_log
    from replay.reidentify import log_site

    site = log_site(args.log, site)
    with open_log(args.log) as log:
        # (kind, key chunk) of the first sample topic: a channel's blocks or a device's frames
        raw = sorted((t.kind, t.channel) for t in log.metadata.topics.values()
                     if t.kind in ("raw", "frame"))
    with Publisher(command_line_settings(site, [], [args.to]), site.name) as pub:
        # A replay that reaches nobody did not do its job: wait for a subscriber, or refuse.
        wait = 10.0 if args.wait is None else args.wait
        if raw and not pub.wait_for_subscribers(*raw[0], timeout=wait):
            raise DeviceError(f"replay --to {args.to}: no pipeline subscribed to {raw[0][1]!r} "
                              f"within {wait:g} s; nothing was sent")
        speed = None if args.max else (1.0 if args.speed is None else args.speed)
        report = Player(args.log, pub, speed, progress=lambda p: print(
            f"\rreplay: {p.sent}/{p.total} messages, {p.elapsed_s:.1f} s", end="",
            file=sys.stderr, flush=True)).run()
    print(f"\nrepublished: {report}")
    return 0


def _refuse_unused_replay_options(args) -> None:
    """Options of one replay mode given to the other are refused, not ignored."""
    from pipeline.core.errors import ConfigError

    if args.to is None:
        unused = [o for o, given in (("--speed", args.speed is not None), ("--max", args.max),
                                     ("--wait", args.wait is not None)) if given]
        if unused:
            raise ConfigError(f"replay {args.log}: {', '.join(unused)} apply to republishing "
                              "(--to ENDPOINT), not to the in-process replay")
    elif args.diagnose is not None:
        raise ConfigError(f"replay {args.log}: --diagnose/--no-diagnose apply to the in-process "
                          "replay; with --to the receiving pipeline decides")
