"""``bridgeid identify RECORD…``: a record (any DAQ format, one file or several) or an MCAP log
identified (and the loop closed)."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.app.outcome import reproduced_status, warned_status


def run(args) -> int:
    from pipeline.app.passage import analyse
    from pipeline.core.daqfiles import read_record
    from pipeline.core.errors import ConfigError, DataError, IdentifiabilityError
    from pipeline.core.site.config import load_site
    from pipeline.core.timestamps import iso
    from pipeline.identification.integrals import Window

    data = [str(d) for d in args.data]
    logs = [d for d in data if d.endswith(".mcap")]
    if logs:
        if len(data) > 1:
            raise ConfigError(f"identify {' '.join(data)}: an MCAP log is identified alone "
                              f"(it holds its own passages), not with other records")
        args.data = data[0]
        return _identify_log(args)
    if args.config is None:
        raise ConfigError("identify needs --config SITE.toml for a record")
    site = load_site(args.config)
    if args.vehicle is not None:
        site = one_vehicle(site, args.vehicle)
    data = _records(data, site.imports.files, args.config)
    source = " + ".join(data)
    rec = read_record(data, site.imports)
    for note in (*site.notes, *rec.notes):
        print(f"note: {note}")
    window = Window(args.window[0], args.window[1], args.tail) if args.window else None
    # Axle hits (h: columns) give the vehicles' speeds and entry times, for the identification
    # and the loop alike.
    try:
        done = analyse(site, rec.t, rec.channels, window=window,
                       diagnose=bool(args.diagnose or args.report), hit_times=rec.hits)
    except (DataError, IdentifiabilityError) as exc:
        # A record no bridge can have, or one the site does not fit: name the record.
        raise type(exc)(f"{source}: {exc}") from exc
    print(done.text(source=source))
    report = done.to_json()
    if rec.start is not None:
        # The instant of the record's t = 0, as a campaign's results carry theirs.
        report["time"] = iso(rec.start)
        print(f"record start: {report['time']} (t = 0)")
    if args.report:
        from pipeline.loop.report import write_report

        print(f"report: {write_report(done.diag, done.ident, args.report, title=source)}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return warned_status(args, done.ident.warnings)


def _records(data: list[str], files: tuple[str, ...], config: str) -> list[str]:
    """The records named on the command line, else the site's ``[import] files`` (relative to
    the site file)."""
    from pipeline.core.errors import ConfigError

    if data and files:
        raise ConfigError(f"{config}: import.files names the records, and so does the command "
                          f"line ({' '.join(data)}): give them in one place")
    if data:
        return data
    if not files:
        raise ConfigError("identify needs a record: DATA on the command line, or "
                          f"import.files in {config}")
    here = Path(config).parent
    return [str(here / f) for f in files]


def one_vehicle(site, vehicle_id: str):
    """The site restricted to the vehicle ``vehicle_id`` (one passage of a campaign whose site
    file declares every lorry), as ``bridgeid series`` does for a manifest row.

    Raises
    ------
    ConfigError
        No ``[[vehicles]]`` with that id: the message lists the known ones.
    """
    from dataclasses import replace

    from pipeline.core.errors import ConfigError

    chosen = tuple(v for v in site.vehicles if v.id == vehicle_id)
    if not chosen:
        known = ", ".join(v.id for v in site.vehicles) or "none"
        raise ConfigError(f"--vehicle {vehicle_id}: no [[vehicles]] with that id in {site.path} "
                          f"(declared: {known})")
    return replace(site, vehicles=chosen)


def _identify_log(args) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.core.errors import ConfigError
    from pipeline.core.site.config import load_site
    from replay.reidentify import compare_stages, describe_reproduction, reidentify

    unused = [opt for opt, given in (("--window", args.window), ("--tail", args.tail),
                                     ("--report", args.report), ("--vehicle", args.vehicle))
              if given]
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
    else:  # said, not left silent: a log of no passage is not one of passages identified
        print(f"{len(re.results)} passage(s) re-identified from {re.messages} messages; the log "
              "holds no results to compare")
    if args.json:
        Path(args.json).write_text(json.dumps(re.results, indent=2) + "\n")
    status = reproduced_status(re.logged, diff, re.results, re.backwards)
    warned = warned_status(args, [w for r in re.results for w in r.get("warnings", [])])
    return status or warned
