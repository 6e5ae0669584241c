"""bridgeid from Python: the few calls a notebook needs, each as the command line does it.

:func:`read_record` reads a record as ``bridgeid identify`` does, :func:`identify` measures the
vehicles from axle hits (if any) and identifies the passage, :func:`diagnose` closes the loop
on it, and :func:`simulate_passage` writes a simulated passage over a site, to try the rest on.
They are re-exported by the package's face, :mod:`pipeline`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pipeline.app.passage import PassageAnalysis, analyse
from pipeline.core.csvdata import Record, write_csv
from pipeline.core.errors import DataError
from pipeline.core.site.config import SiteConfig
from pipeline.identification.integrals import Window
from pipeline.identification.record import Identification
from pipeline.loop.diagnose import Diagnosis
from pipeline.sim.scenario import Recording, simulate_site


def read_record(path: str | Path | Sequence[str | Path],
                site: SiteConfig | None = None) -> Record:
    """Read a recorded passage (bridgeid's CSV, a DAQ's text export, TOA5, TDMS, MDF4,
    Parquet, Arrow or HDF5) into SI channels.

    Parameters
    ----------
    path : str or Path, or a sequence of them
        The record; several files of one passage are merged on their time stamps
        (docs/daq-files.md).
    site : SiteConfig, optional
        The site whose ``[import]`` table maps a DAQ export's columns; None: bridgeid's own
        column names only.

    Returns
    -------
    Record
        ``t`` (s), ``channels`` (SI units), ``notes`` (what was read from where, columns
        ignored) and ``start`` (the instant of t = 0, UTC, where the file says it).

    Raises
    ------
    DataError
        A file that is not a record, naming the file, row and column.
    """
    from pipeline.core.daqfiles import read_record as read_any

    return read_any(path, site.imports if site is not None else None)


def identify(site: SiteConfig, record: Record, *,
             window: tuple[float, float] | None = None) -> PassageAnalysis:
    """Identify EI from one passage by the static substitute (docs/method.md §2).

    Parameters
    ----------
    site : SiteConfig
        The bridge, its sensors and the declared vehicles.
    record : Record
        The passage, as :func:`read_record` gives it.
    window : (float, float), optional
        The integration window (s); default: found from the response's decay.

    Returns
    -------
    PassageAnalysis
        ``EI`` and ``EI_std`` (N·m²), the identification (``ident``) and the axle-hit
        measurement (``hits``, None without ``h:`` columns).

    Raises
    ------
    DataError, IdentifiabilityError
        A record no bridge can have, or one the site's parameters cannot be identified from.
    """
    win = Window(window[0], window[1]) if window is not None else None
    return analyse(site, record.t, record.channels, window=win, diagnose=False,
                   hit_times=record.hits)


def diagnose(site: SiteConfig, record: Record,
             identified: PassageAnalysis | Identification) -> Diagnosis:
    """Close the loop on an identified passage: residuals, effects, EI before and after.

    Parameters
    ----------
    site : SiteConfig
        The site; when ``identified`` is a :class:`PassageAnalysis`, its own site (the vehicles
        as the axle hits measured them) is used instead.
    record : Record
        The passage that was identified.
    identified : PassageAnalysis or Identification
        What :func:`identify` returned.

    Returns
    -------
    Diagnosis
        ``EI_before``, ``EI_after``, ``EI_std`` (N·m²), the accepted effects, ``unexplained``;
        :meth:`Diagnosis.summary` words it.

    Raises
    ------
    DataError
        A record over the loop's budget of samples.
    """
    from pipeline.loop.diagnose import diagnose as close_loop
    from pipeline.loop.record_budget import budget_note

    if isinstance(identified, PassageAnalysis):
        site, ident = identified.site, identified.ident
    else:
        ident = identified
    note = budget_note(len(record.t))
    if note:
        raise DataError(note)
    return close_loop(site, record.t, record.channels, ident)


def simulate_passage(site: SiteConfig, path: str | Path, *, seed: int | None = None) -> Recording:
    """Simulate the site's vehicles crossing it (``[simulation]``) and write the record as CSV.

    Parameters
    ----------
    site : SiteConfig
        The site to simulate, with its vehicles and ``[simulation]`` options.
    path : str or Path
        Where to write the record (bridgeid's CSV).
    seed : int, optional
        The noise seed; default the site's ``[simulation] seed``.

    Returns
    -------
    Recording
        The simulated record, with the true ``EI`` (N·m²).
    """
    from dataclasses import replace

    opts = site.simulation if seed is None else replace(site.simulation, seed=seed)
    rec = simulate_site(site, opts)
    write_csv(path, rec.t, rec.channels)
    return rec
