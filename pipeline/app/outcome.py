"""Exit statuses shared by the commands that judge a result: warnings under ``--strict``, logged
results not reproduced."""

from __future__ import annotations

import sys

#: Exit status of `identify --strict` when a result carries a plausibility warning.
EXIT_WARNING = 3


def warned_status(args, warnings: list[str]) -> int:
    """0, or EXIT_WARNING under --strict when there are warnings (repeated on stderr, loud)."""
    for w in warnings:
        print(f"bridgeid: WARNING: {w}", file=sys.stderr)
    return EXIT_WARNING if warnings and args.strict else 0


def reproduced_status(logged: list, diff: dict[str, float]) -> int:
    """Exit status of a re-identification: 1 when the log's own results are not reproduced
    (a different software version, a damaged log, a site file that is not the recorded one)."""
    from replay.reidentify import reproduced

    if logged and not reproduced(diff):
        print("bridgeid: the logged results were not reproduced", file=sys.stderr)
        return 1
    return 0
