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


def reproduced_status(logged: list, diff: dict[str, float], new: list | None = None,
                      backwards: str = "") -> int:
    """Exit status of a re-identification: 1 when the log's own results are not reproduced
    (a different software version, a damaged log, a site file that is not the recorded one),
    with why on stderr: each result that differs (``new``: the recomputed results) and, when
    the log's sample times run backwards (``backwards``, from
    :class:`replay.reidentify.BackwardsTimes`), where and by how much."""
    from replay.reidentify import explain_differences, reproduced

    if backwards:
        print(f"bridgeid: WARNING: {backwards}", file=sys.stderr)
    if logged and not reproduced(diff):
        print("bridgeid: the logged results were not reproduced"
              + (" (the sample times run backwards, see above)" if backwards else ""),
              file=sys.stderr)
        for why in explain_differences(new or [], logged) if new is not None else ():
            print(f"bridgeid:   {why}", file=sys.stderr)
        return 1
    return 0
