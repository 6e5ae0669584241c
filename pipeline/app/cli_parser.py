"""The ``bridgeid`` command line's arguments: every subcommand and its options
(:func:`build_parser`); :mod:`pipeline.app.cli` runs them."""

from __future__ import annotations

import argparse

from pipeline.core.version import __version__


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
    p = sub.add_parser("identify", help="identify EI from a recorded passage (a record in any "
                       "DAQ format, or an MCAP log)")
    p.add_argument("data", metavar="DATA", nargs="*",
                   help="the passage's record(s): CSV, TOA5, TDMS, MDF4, Parquet, Arrow, HDF5 "
                        "(several files are merged on their time stamps; default: the site's "
                        "[import] files), or one MCAP log")
    _add_config(p, required=False)
    p.add_argument("--json", metavar="OUT", help="write the JSON report here")
    p.add_argument("--window", nargs=2, type=float, metavar=("START", "END"),
                   help="integration window in s (default: onset to decay, found in the data)")
    p.add_argument("--tail", type=float, default=0.0, metavar="S",
                   help="with --window: average the running integral over its last S seconds")
    p.add_argument("--diagnose", action=argparse.BooleanOptionalAction, default=True,
                   help="close the loop: residuals, effect library, EI before/after (default on)")
    p.add_argument("--report", metavar="DIR", help="write a Markdown report with figures here")
    p.add_argument("--vehicle", metavar="ID",
                   help="the [[vehicles]] id that crossed in this CSV record (a campaign's site "
                        "file declares all its lorries; the site is restricted to this one)")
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
    # from live/demo: the user's site file that --config is a copy of (its paths resolve there)
    p.add_argument("--site-path", help=argparse.SUPPRESS)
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
