"""Run several ``bridgeid`` command lines in one process (the interpreter and its imports paid
once), each as ``main(argv)`` with its own captured stdout and stderr.

    python tests/support/cli_batch.py < cases.json   # [[argv...], ...] -> one JSON line each

Each output line: ``{"rc", "out", "err", "seconds"}``. An exception that escapes ``main`` is what
the real command line would print as a traceback: it is reported as ``rc = "traceback"`` with
the exception in ``err`` (tests/test_hostile_inputs.py runs this under ``RLIMIT_AS``).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
import traceback


def main() -> int:
    from pipeline.app.cli import main as cli_main

    for argv in json.load(sys.stdin):
        out, err = io.StringIO(), io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc: int | str = cli_main(argv)
            except SystemExit as exc:  # argparse refusing an option
                rc = exc.code if isinstance(exc.code, int) else 2
            except BaseException:  # noqa: BLE001 - the traceback is the finding
                rc = "traceback"
                err.write("Traceback (most recent call last):\n" + traceback.format_exc())
        print(json.dumps({"rc": rc, "out": out.getvalue(), "err": err.getvalue(),
                          "seconds": time.perf_counter() - t0}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
