"""The ``bridgeid`` command line: ``main(argv) -> int``; tests call it directly."""

from __future__ import annotations

import importlib
import logging
import os
import sys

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
        return _run(args.command, args)
    except BridgeidError as exc:
        print(f"bridgeid: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        # Ctrl-C where no stop handler is installed: every `finally` has run on the way here
        # (logs closed, children stopped); one line, the shell's exit status for SIGINT.
        print(f"bridgeid {args.command}: interrupted", file=sys.stderr)
        return 130


#: command -> the module under pipeline/app/ that runs it (``run(args) -> int``), imported when
#: the command is run, so one command's dependencies do not load for another's.
_COMMANDS = ("identify", "simulate", "demo", "live", "pipeline", "example", "replay", "recover",
             "acquire", "router", "soak", "series")


def _run(command: str, args) -> int:
    return importlib.import_module(f"pipeline.app.{command}").run(args)


if __name__ == "__main__":
    sys.exit(main())
