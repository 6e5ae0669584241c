"""The ``bridgeid`` command line: ``main(argv) -> int``; tests call it directly."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline import __version__
from pipeline.errors import BridgeidError


def _add_config(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--config", required=required, metavar="SITE.toml",
                   help="site configuration (TOML)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bridgeid",
        description="Identify a bridge's flexural stiffness EI from truck passages by the static "
                    "substitute (time-integrated equation of motion).")
    parser.add_argument("--version", action="version", version=f"bridgeid {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("identify", help="identify EI from a recorded passage (CSV or MCAP)")
    p.add_argument("data", metavar="DATA", help="CSV record or MCAP log")
    _add_config(p, required=False)
    p.add_argument("--json", metavar="OUT", help="write the JSON report here")
    p.add_argument("--window", nargs=2, type=float, metavar=("START", "END"),
                   help="integration window in s (default: onset to decay, found in the data)")

    p = sub.add_parser("simulate", help="simulate a test on a site and write it as CSV")
    _add_config(p)
    p.add_argument("--csv", metavar="OUT", required=True, help="write the record here")
    p.add_argument("--seed", type=int, help="override [simulation].seed")

    p = sub.add_parser("demo", help="the embedded default: simulated serial and CAN devices on "
                       "the seed's bridge, three truck passages through Zenoh, logged to MCAP")
    p.add_argument("--log-dir", default="recordings", help="where the MCAP log goes")
    p.add_argument("--offline", action="store_true",
                   help="no devices or Zenoh: simulate one passage and identify it in-process")

    p = sub.add_parser("live", help="acquire from the site's devices and identify every passage")
    _add_config(p)
    p.add_argument("--log-dir", default="recordings", help="where the MCAP logs go")
    p.add_argument("--timeout", type=float, help="stop after this many s")

    p = sub.add_parser("pipeline", help="the pipeline process alone: subscribe, log, identify")
    _add_config(p)
    p.add_argument("--listen", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", metavar="ENDPOINT", help="e.g. tcp/10.0.0.2:7447 (a router)")
    p.add_argument("--log-dir", help="where the MCAP logs go (default: no log)")
    p.add_argument("--passages", type=int, help="stop after this many results (drained)")
    p.add_argument("--timeout", type=float, help="stop after this many s")
    p.add_argument("--json-lines", action="store_true", help="machine-readable output")

    p = sub.add_parser("example", help="worked examples (the seed's five-span bridge)")
    p.add_argument("name", choices=["seed"], help="which example")

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("what", choices=["core"], help="which benchmark")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except BridgeidError as exc:
        print(f"bridgeid: error: {exc}", file=sys.stderr)
        return 2


def _cmd_identify(args) -> int:
    from pipeline.config import load_site
    from pipeline.csvdata import read_csv
    from pipeline.errors import ConfigError
    from pipeline.identify.integrals import Window
    from pipeline.identify.passage import identify_passage
    from pipeline.summary import format_identification

    if args.config is None:
        raise ConfigError("identify needs --config SITE.toml for a CSV record")
    site = load_site(args.config)
    rec = read_csv(args.data)
    window = Window(args.window[0], args.window[1]) if args.window else None
    result = identify_passage(site, rec.t, rec.channels, window=window)
    print(format_identification(site, result, source=args.data))
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return 0


def _cmd_simulate(args) -> int:
    from dataclasses import replace

    from pipeline.config import load_site
    from pipeline.csvdata import write_csv
    from pipeline.sim.scenario import parse_simulation, simulate_site

    site = load_site(args.config)
    opts = parse_simulation(site.simulation, site.path)
    if args.seed is not None:
        opts = replace(opts, seed=args.seed)
    rec = simulate_site(site, opts)
    write_csv(args.csv, rec.t, rec.channels)
    print(f"wrote {len(rec.t)} samples × {len(rec.channels)} channels to {args.csv} "
          f"(true EI = {rec.EI:.6e} N m²)")
    return 0


def _cmd_demo(args) -> int:
    if args.offline:
        from pipeline.demo import run_offline_demo

        return run_offline_demo()
    from pipeline.live import run_demo

    return run_demo(args.log_dir)


def _cmd_live(args) -> int:
    from pipeline.live import run_live

    return run_live(args.config, args.log_dir, args.timeout)


def _cmd_pipeline(args) -> int:
    from pipeline.config import load_site
    from pipeline.live import pipeline_settings, run_pipeline

    site = load_site(args.config)
    return run_pipeline(site, pipeline_settings(site, args.listen, args.connect),
                        log_dir=args.log_dir, passages=args.passages, timeout=args.timeout,
                        json_lines=args.json_lines)


def _cmd_example(args) -> int:
    from pipeline.examples.seed_bridge import main as seed_main

    return seed_main([])


def _cmd_bench(args) -> int:
    from pipeline.bench_core import main as bench_main

    return bench_main()


_COMMANDS = {"identify": _cmd_identify, "simulate": _cmd_simulate, "demo": _cmd_demo,
             "live": _cmd_live, "pipeline": _cmd_pipeline, "example": _cmd_example,
             "bench": _cmd_bench}


if __name__ == "__main__":
    sys.exit(main())
