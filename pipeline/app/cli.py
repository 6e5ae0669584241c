"""The ``bridgeid`` command line: ``main(argv) -> int``; tests call it directly."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from pipeline import __version__
from pipeline.core.errors import BridgeidError
from pipeline.core.threads import blas_threads_from_env


def _add_config(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--config", required=required, metavar="SITE.toml",
                   help="site configuration (TOML)")


def _add_endpoints(p: argparse.ArgumentParser, *, listen_required: bool = False,
                   listen_help: str = "endpoint to listen on, e.g. tcp/127.0.0.1:7447",
                   connect_help: str = "endpoint to connect to, e.g. tcp/10.0.0.2:7447 (a router)"
                   ) -> None:
    """``--listen`` and ``--connect``, each repeatable: explicit Zenoh endpoints
    ``<proto>/<host>:<port>``, validated by the rules of the site file's ``[zenoh]`` table (no
    wildcard address), never a default configuration."""
    p.add_argument("--listen", action="append", required=listen_required, metavar="ENDPOINT",
                   help=listen_help + " (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=connect_help + " (repeatable)")


def _port(text: str) -> int:
    """A TCP port 0..65535 (argparse type)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535 (0: no view), got {port}")
    return port


def _add_foxglove(p: argparse.ArgumentParser,
                  default: str = "[live_view] port, else 8765 if free") -> None:
    """``--foxglove-port N``: the Foxglove live view (pipeline/service/live_view.py)."""
    p.add_argument("--foxglove-port", type=_port, metavar="N",
                   help="serve the Foxglove live view on 127.0.0.1:N (or the site's "
                        f"[live_view] host); 0: no view. Default: {default} (a port you "
                        "choose must be free, else exit 2)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bridgeid",
        description="Identify a bridge's flexural stiffness EI from truck passages by the static "
                    "substitute (time-integrated equation of motion).")
    parser.add_argument("--version", action="version", version=f"bridgeid {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    _add_offline_commands(sub)
    _add_run_commands(sub)
    _add_host_commands(sub)
    return parser


def _add_offline_commands(sub) -> None:
    """Commands on records and logs: identify, simulate, replay, recover."""
    p = sub.add_parser("identify", help="identify EI from a recorded passage (CSV or MCAP)")
    p.add_argument("data", metavar="DATA", help="CSV record or MCAP log")
    _add_config(p, required=False)
    p.add_argument("--json", metavar="OUT", help="write the JSON report here")
    p.add_argument("--window", nargs=2, type=float, metavar=("START", "END"),
                   help="integration window in s (default: onset to decay, found in the data)")
    p.add_argument("--tail", type=float, default=0.0, metavar="S",
                   help="with --window: average the running integral over its last S seconds")
    p.add_argument("--diagnose", action=argparse.BooleanOptionalAction, default=True,
                   help="close the loop: residuals, effect library, EI before/after (default on)")
    p.add_argument("--report", metavar="DIR", help="write a Markdown report with figures here")
    p.add_argument("--strict", action="store_true",
                   help="exit 3 when a result carries a plausibility warning (EI more than 10× "
                        "from the design, a W0 the declared loads cannot give)")

    p = sub.add_parser("series", help="identify every passage of a campaign (CSV records "
                       "and MCAP logs listed in a manifest) and fit the environmental trend")
    p.add_argument("manifest", metavar="PASSAGES.csv",
                   help="one row per passage: file, start, vehicle[, T]")
    _add_config(p)
    p.add_argument("--json", metavar="OUT", help="write the JSON report here")
    p.add_argument("--report", metavar="DIR", help="write a Markdown report with figures here")
    p.add_argument("--diagnose", action=argparse.BooleanOptionalAction, default=True,
                   help="close the loop on every passage (default on)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: one per core; 1: in this process)")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the passages on this Dask distributed scheduler, e.g. "
                        "tcp://10.0.0.5:8786")
    p.add_argument("--T-ref", dest="T_ref", type=float, default=20.0, metavar="°C",
                   help="reference temperature of the trend (default 20)")

    p = sub.add_parser("simulate", help="start simulated devices for a site's [[devices]] (pty "
                       "paths and CAN channels printed) to rehearse `live`, or write a CSV")
    _add_config(p)
    p.add_argument("--csv", metavar="OUT", help="write a simulated record here instead")
    p.add_argument("--seed", type=int, help="override [simulation].seed")
    p.add_argument("--pace", type=float, default=1.0, help="× real time (default 1)")

    p = sub.add_parser("replay", help="replay an MCAP log: re-identify in-process, or republish")
    p.add_argument("log", metavar="LOG.mcap")
    _add_config(p, required=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, help="× real time when republishing (default 1)")
    g.add_argument("--max", action="store_true", help="as fast as possible")
    p.add_argument("--to", metavar="ENDPOINT",
                   help="republish over Zenoh to a pipeline listening here (default: feed the "
                        "pipeline in-process)")
    p.add_argument("--wait", type=float,
                   help="with --to: s to wait for a subscriber before refusing (default 10)")
    p.add_argument("--diagnose", action=argparse.BooleanOptionalAction,
                   help="in-process: close the loop on each passage as the live pipeline did "
                        "(default on; off compares the identifications only)")

    p = sub.add_parser("recover", help="rebuild a readable MCAP from a log cut short (SIGKILL)")
    p.add_argument("broken", metavar="BROKEN.mcap")
    p.add_argument("fixed", metavar="FIXED.mcap")


def _add_run_commands(sub) -> None:
    """Runs on one machine: demo, live, the pipeline process alone."""
    p = sub.add_parser("demo", help="the embedded default: simulated serial and CAN devices on "
                       "the seed's bridge, three truck passages through Zenoh, logged to MCAP")
    p.add_argument("--log-dir", default="recordings", help="where the MCAP log goes")
    p.add_argument("--offline", action="store_true",
                   help="no devices or Zenoh: simulate one passage and identify it in-process")
    _add_foxglove(p)

    p = sub.add_parser("live", help="acquire from the site's devices and identify every passage")
    _add_config(p)
    p.add_argument("--log-dir", default="recordings", help="where the MCAP logs go")
    p.add_argument("--timeout", type=float, help="stop after this many s")
    _add_foxglove(p)

    p = sub.add_parser("pipeline", help="the pipeline process alone: subscribe, log, identify")
    _add_config(p)
    _add_endpoints(p)
    p.add_argument("--log-dir", help="where the MCAP logs go (default: no log)")
    p.add_argument("--passages", type=int, help="stop after this many results (drained)")
    p.add_argument("--timeout", type=float, help="stop after this many s")
    p.add_argument("--json-lines", action="store_true", help="machine-readable output")
    p.add_argument("--diagnose", action=argparse.BooleanOptionalAction, default=True,
                   help="close the loop after each passage (default on)")
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)  # stop when it is gone
    _add_foxglove(p, default="[live_view] port, else none")
    # from live/demo: their default port, served only if free (pipeline/app/view.py)
    p.add_argument("--foxglove-if-free", action="store_true", help=argparse.SUPPRESS)


def _add_host_commands(sub) -> None:
    """Processes of a multi-host deployment and long runs: acquire, router, soak, example."""
    p = sub.add_parser("acquire", help="the acquisition process alone: the site's devices "
                       "(simulated ones fed with simulated passages) published over Zenoh to a "
                       "pipeline or router elsewhere")
    _add_config(p)
    _add_endpoints(p, listen_help="endpoint to listen on (peer mode)",
                   connect_help="router or pipeline endpoint, e.g. tcp/10.77.0.1:7447")
    p.add_argument("--mode", choices=["client", "peer"], default="client")
    p.add_argument("--passages", type=int, help="override [simulation].passages")
    p.add_argument("--pace", type=float, help="simulated devices: × real time")
    p.add_argument("--results", type=int, help="results to wait for (default: passages)")
    p.add_argument("--timeout", type=float, default=120.0, help="give up after this many s")
    p.add_argument("--wait-subscriber", type=float, default=20.0,
                   help="s to wait for a subscriber before publishing")

    p = sub.add_parser("router", help="a Zenoh router between acquisition and pipeline hosts")
    _add_endpoints(p, listen_required=True,
                   listen_help="endpoint to listen on, e.g. tcp/10.77.0.1:7447",
                   connect_help="another router to connect to")

    p = sub.add_parser("soak", help="simulated passages at 10× real time through the whole "
                       "product, the pipeline's memory watched")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--minutes", type=float, help="wall-clock duration (passages derived)")
    g.add_argument("--passages", type=int, default=6)
    p.add_argument("--pace", type=float, help="× real time (default 10)")
    p.add_argument("--diagnose", action="store_true",
                   help="close the loop on every passage too (a diagnosis takes seconds: at 10× "
                        "real time it falls behind a passage every 7 s)")

    p = sub.add_parser("example", help="worked examples (the seed's five-span bridge)")
    p.add_argument("name", choices=["seed"], help="which example")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = os.environ.get("BRIDGEID_LOG_LEVEL")  # e.g. INFO: what the stages do, on stderr
    if level:
        logging.basicConfig(level=level.upper(), stream=sys.stderr,
                            format="%(asctime)s %(process)d %(name)s %(levelname)s %(message)s")
    try:
        blas_threads_from_env()  # e.g. 1: no spinning BLAS threads (pipeline/core/threads.py)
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
    from replay.reidentify import compare_results, reidentify

    unused = [opt for opt, given in (("--window", args.window), ("--tail", args.tail),
                                     ("--report", args.report)) if given]
    if unused:
        raise ConfigError(f"identify {args.data}: {', '.join(unused)} apply to a CSV record, "
                          "not to a log (its passages are found and identified as when it was "
                          "recorded)")
    site = load_site(args.config) if args.config else None
    re = reidentify(args.data, site, on_result=lambda r: print(format_result_line(r)),
                    diagnose=args.diagnose)
    diff = compare_results(re.results, re.logged)
    if re.logged:
        print(f"{len(re.results)} passage(s) re-identified from {re.messages} messages; logged "
              f"results reproduced: {'yes' if diff == 0 else f'no (max rel. diff {diff:.3g})'}")
    if args.json:
        Path(args.json).write_text(json.dumps(re.results, indent=2) + "\n")
    status = _reproduced_status(re.logged, diff)
    warned = _warned_status(args, [w for r in re.results for w in r.get("warnings", [])])
    return status or warned


def _reproduced_status(logged: list, diff: float) -> int:
    """Exit status of a re-identification: 1 when the log's own results are not reproduced
    (a different software version, a damaged log, a site file that is not the recorded one)."""
    if logged and diff != 0:
        print("bridgeid: the logged results were not reproduced", file=sys.stderr)
        return 1
    return 0


def _cmd_replay(args) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.core.config import load_site
    from replay.reidentify import compare_results, reidentify

    _refuse_unused_replay_options(args)
    site = load_site(args.config) if args.config else None
    if args.to is None:
        def progress(n, total):
            print(f"\rreplay: {n}/{total} messages ({n / max(total, 1):.0%})", end="",
                  file=sys.stderr, flush=True)

        re = reidentify(args.log, site, on_result=lambda r: print(format_result_line(r)),
                        progress=progress, diagnose=args.diagnose is not False)
        print(file=sys.stderr)
        diff = compare_results(re.results, re.logged)
        print(f"replayed {re.messages} messages in-process: {len(re.results)} passage(s); "
              f"logged results reproduced: {'yes' if diff == 0 else f'no ({diff:.3g})'}")
        return _reproduced_status(re.logged, diff)
    from pipeline.app.live import command_line_settings
    from pipeline.core.errors import DeviceError
    from pipeline.core.transport import Publisher
    from replay.player import Player
    from replay.reader import open_log
    from replay.reidentify import log_site

    site = log_site(args.log, site)
    with open_log(args.log) as log:
        raw = sorted(t.channel for t in log.metadata.topics.values() if t.kind == "raw")
    with Publisher(command_line_settings(site, [], [args.to]), site.name) as pub:
        # A replay that reaches nobody did not do its job: wait for a subscriber, or refuse.
        wait = 10.0 if args.wait is None else args.wait
        if raw and not pub.wait_for_subscribers("raw", raw[0], timeout=wait):
            raise DeviceError(f"replay --to {args.to}: no pipeline subscribed to {raw[0]!r} "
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
