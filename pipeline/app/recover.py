"""``bridgeid recover BROKEN FIXED``: a readable MCAP rebuilt from a log cut short."""

from __future__ import annotations


def run(args) -> int:
    from replay.recover import exit_status, recover

    rep = recover(args.broken, args.fixed)
    print(rep.line(args.fixed))
    return exit_status(rep)
