"""The ``bridgeid`` command line: ``main(argv) -> int``; tests call it directly."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

from pipeline.app.cli_parser import build_parser
from pipeline.core.errors import BridgeidError
from pipeline.core.threads import configure_blas_threads


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = os.environ.get("BRIDGEID_LOG_LEVEL")  # e.g. INFO: what the stages do, on stderr
    if level:
        logging.basicConfig(level=level.upper(), stream=sys.stderr,
                            format="%(asctime)s %(process)d %(name)s %(levelname)s %(message)s")
    try:
        configure_blas_threads()  # one BLAS thread unless asked: pipeline/core/threads.py
        return _COMMANDS[args.command](args)
    except BridgeidError as exc:
        print(f"bridgeid: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl-C where no stop handler is installed: every `finally` has run on the way here
        # (logs closed, children stopped); one line, the shell's exit status for SIGINT.
        print(f"bridgeid {args.command}: interrupted", file=sys.stderr)
        return 130


def _cmd_identify(args) -> int:
    from pipeline.app.passage import analyse
    from pipeline.core.config import load_site
    from pipeline.core.csvdata import read_csv
    from pipeline.core.errors import ConfigError, DataError, IdentifiabilityError
    from pipeline.identify.integrals import Window

    if str(args.data).endswith(".mcap"):
        return _identify_log(args)
    if args.config is None:
        raise ConfigError("identify needs --config SITE.toml for a CSV record")
    site = load_site(args.config)
    rec = read_csv(args.data, site.imports)
    for note in rec.notes:
        print(f"note: {note}")
    window = Window(args.window[0], args.window[1], args.tail) if args.window else None
    # Axle hits (h: columns) give the vehicles' speeds and entry times, for the identification
    # and the loop alike.
    try:
        done = analyse(site, rec.t, rec.channels, window=window,
                       diagnose=bool(args.diagnose or args.report))
    except (DataError, IdentifiabilityError) as exc:
        # A record no bridge can have, or one the site does not fit: name the record.
        raise type(exc)(f"{args.data}: {exc}") from exc
    print(done.text(source=args.data))
    report = done.to_json()
    if args.report:
        from pipeline.loop.report import write_report

        print(f"report: {write_report(done.diag, done.ident, args.report, title=args.data)}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return _warned_status(args, done.ident.warnings)


#: Exit status of `identify --strict` when a result carries a plausibility warning.
EXIT_WARNING = 3


def _warned_status(args, warnings: list[str]) -> int:
    """0, or EXIT_WARNING under --strict when there are warnings (repeated on stderr, loud)."""
    for w in warnings:
        print(f"bridgeid: WARNING: {w}", file=sys.stderr)
    return EXIT_WARNING if warnings and args.strict else 0


def _identify_log(args) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.core.config import load_site
    from pipeline.core.errors import ConfigError
    from replay.reidentify import compare_stages, describe_reproduction, reidentify

    unused = [opt for opt, given in (("--window", args.window), ("--tail", args.tail),
                                     ("--report", args.report)) if given]
    if unused:
        raise ConfigError(f"identify {args.data}: {', '.join(unused)} apply to a CSV record, "
                          "not to a log (its passages are found and identified as when it was "
                          "recorded)")
    site = load_site(args.config) if args.config else None
    re = reidentify(args.data, site, on_result=lambda r: print(format_result_line(r)),
                    diagnose=args.diagnose)
    diff = compare_stages(re.results, re.logged)
    if re.logged:
        print(f"{len(re.results)} passage(s) re-identified from {re.messages} messages; logged "
              f"results reproduced: {describe_reproduction(diff)}")
    if args.json:
        Path(args.json).write_text(json.dumps(re.results, indent=2) + "\n")
    status = _reproduced_status(re.logged, diff)
    warned = _warned_status(args, [w for r in re.results for w in r.get("warnings", [])])
    return status or warned


def _reproduced_status(logged: list, diff: dict[str, float]) -> int:
    """Exit status of a re-identification: 1 when the log's own results are not reproduced
    (a different software version, a damaged log, a site file that is not the recorded one)."""
    from replay.reidentify import reproduced

    if logged and not reproduced(diff):
        print("bridgeid: the logged results were not reproduced", file=sys.stderr)
        return 1
    return 0


def _cmd_replay(args) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.core.config import load_site
    from replay.reidentify import compare_stages, describe_reproduction, reidentify

    _refuse_unused_replay_options(args)
    site = load_site(args.config) if args.config else None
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
        return _reproduced_status(re.logged, diff)
    from pipeline.app.live import command_line_settings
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


def _cmd_recover(args) -> int:
    from replay.recover import exit_status, recover

    rep = recover(args.broken, args.fixed)
    print(rep.line(args.fixed))
    return exit_status(rep)


def _cmd_series(args) -> int:
    from pipeline.app.series import run_series

    return run_series(args.manifest, args.config, json_out=args.json, report=args.report,
                      diagnose=args.diagnose, workers=args.workers, scheduler=args.scheduler,
                      T_ref=args.T_ref)


def _cmd_simulate(args) -> int:
    from dataclasses import replace

    from pipeline.core.config import load_site
    from pipeline.core.csvdata import write_csv
    from pipeline.sim.scenario import simulate_site

    site = load_site(args.config)
    opts = site.simulation
    if args.seed is not None:
        opts = replace(opts, seed=args.seed)
    if args.csv is None:
        from pipeline.app.rehearse import rehearse

        return rehearse(site, opts, pace=args.pace)
    rec = simulate_site(site, opts)
    write_csv(args.csv, rec.t, rec.channels)
    print(f"wrote {len(rec.t)} samples × {len(rec.channels)} channels to {args.csv} "
          f"(true EI = {rec.EI:.6e} N m²)")
    return 0


def _cmd_demo(args) -> int:
    if args.offline:
        from pipeline.app.demo import run_offline_demo
        from pipeline.core.errors import ConfigError

        if args.foxglove_port:
            raise ConfigError("demo --offline runs in-process without the pipeline process: "
                              "no live view to serve (drop --foxglove-port)")

        return run_offline_demo()
    from pipeline.app.live import run_demo

    return run_demo(args.log_dir, foxglove_port=args.foxglove_port)


def _cmd_live(args) -> int:
    from pipeline.app.live import run_live

    return run_live(args.config, args.log_dir, args.timeout, foxglove_port=args.foxglove_port)


def _cmd_pipeline(args) -> int:
    from pipeline.app.live import pipeline_settings, run_pipeline
    from pipeline.core.config import load_site
    from pipeline.core.live_view_settings import resolve_live_view

    site = load_site(args.config)
    return run_pipeline(site, pipeline_settings(site, args.listen, args.connect),
                        log_dir=args.log_dir, passages=args.passages, timeout=args.timeout,
                        json_lines=args.json_lines, diagnose=args.diagnose,
                        parent_pid=args.parent_pid,
                        view=resolve_live_view(site.live_view, args.foxglove_port, 0,
                                               if_free=args.foxglove_if_free))


def _cmd_acquire(args) -> int:
    from pipeline.app.live import StopSignals
    from pipeline.app.run_sim import run

    # SIGTERM/SIGINT stop the devices and close the session; then one line, 128 + signal.
    with StopSignals() as signals:
        rc = run(args, signals.event)
    return signals.exit_status("acquire", None) or rc


def _cmd_router(args) -> int:
    from pipeline.app.router import router_settings, run_router

    return run_router(router_settings(args.listen, args.connect))


def _cmd_soak(args) -> int:
    from pipeline.app.soak import run_soak

    return run_soak(args.minutes, args.passages, args.pace, args.diagnose)


def _cmd_example(args) -> int:
    from pipeline.app.examples.seed_bridge import main as seed_main

    return seed_main([])


_COMMANDS = {"identify": _cmd_identify, "simulate": _cmd_simulate, "demo": _cmd_demo,
             "live": _cmd_live, "pipeline": _cmd_pipeline, "example": _cmd_example,
             "replay": _cmd_replay, "recover": _cmd_recover, "acquire": _cmd_acquire,
             "router": _cmd_router, "soak": _cmd_soak, "series": _cmd_series}


if __name__ == "__main__":
    sys.exit(main())
