"""Identify EI (and further stiffness parameters) from one recorded passage or pulse test.

This is the function behind ``bridgeid identify``, the live pipeline and replay: all three call
:func:`identify_passage` on the same arrays, so their results agree exactly.

Steps (docs/method.md §1–6): choose the window (onset to decay, unless given); fit each channel's
baseline on the quiet data before the event; integrate every response channel (W₀) and the load
(R₀, measured or declared); solve the static substitute for the parameters with weighted least
squares; propagate the noise measured in the quiet window into every estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core.errors import DataError, IdentifiabilityError
from pipeline.core.site.config import SiteConfig
from pipeline.identification.calibration import ei_calibration_std, with_calibration
from pipeline.identification.deck import DeckLine, deck_lines
from pipeline.identification.estimate import (
    Parameter,
    fit_parameters,
    modal_series_ei,
    single_ei,
)
from pipeline.identification.findings import Finding, findings
from pipeline.identification.integrals import (
    ChannelIntegral,
    Window,
    integrate_channel,
    window_weights,
)
from pipeline.identification.load_noise import load_uncertainty, pulse_support
from pipeline.identification.loads import (
    AxleHistory,
    LoadIntegral,
    load_integral,
    passage_histories,
)
from pipeline.identification.plausibility import (
    check_load_is_seen,
    check_physical_range,
    plausibility_warnings,
)
from pipeline.identification.window import MIN_QUIET, find_window, load_times, response_channels
from pipeline.structure.beam import StaticSolver, eigenmodes
from pipeline.structure.influence import influence_lines, sensor_load_vectors
from pipeline.structure.site_model import site_beam

MODAL_TERMS = (1, 2, 4, 6, 10, 20, 50)


@dataclass(frozen=True)
class SensorResult:
    """One sensor's share of an identification.

    Attributes
    ----------
    id : str
        The sensor's id in the site file.
    x : float
        The sensor's position, m.
    quantity : str
        What it measures (displacement or strain).
    channel : str
        The record's column it was read from (``w:…`` or ``e:…``).
    W0, W0_std : float
        The response integral ∫w dt, m·s (displacement), or ∫ε dt, s (strain), and its
        standard uncertainty including the sensor's calibration.
    A, A_std : float
        The same integral predicted for EI = 1 N·m² (N·m² · m·s, or N·m² · s), and its
        standard uncertainty from the loads.
    EI, EI_std : float
        This sensor's own EI = A / W₀, N·m², and its standard uncertainty.
    """

    id: str
    x: float
    quantity: str
    channel: str
    W0: float  # m s (displacement) or s (strain)
    W0_std: float
    A: float  # the same integral predicted for EI = 1 (N m² · m s)
    A_std: float
    EI: float
    EI_std: float


@dataclass(frozen=True)
class Identification:
    """The result of one identification, as returned by :func:`identify_passage` (SI units).

    Attributes
    ----------
    EI, EI_std : float
        The reference EI, N·m² (the design EI's scale factor applied to the whole structure,
        or the first EI group), and its standard uncertainty.
    method : str
        How it was estimated (closed-form static substitute, or FE least squares with the
        parameters' names).
    window : Window
        The integration window, s.
    per_sensor : list of SensorResult
        Every response channel's integral and own EI.
    modal_series : dict of int to float
        EI, N·m², from the modal series cut after N modes (empty when not computed).
    params : dict of str to (float, float, str)
        Every fitted parameter: (value, standard uncertainty, unit).
    chi2 : float
        The weighted least squares' χ².
    dof : int
        Its degrees of freedom.
    notes : list of str
        What the identification did that the reader should know.
    load_sources : dict of str to str
        Per axle or pulse id, where its load and position came from.
    f1_hz : float
        The FE model's fundamental frequency at the design EI (without one: at a first
        pass's EI), Hz; it sets the decay window.
    findings : list of Finding
        Declared versus measured quantities.
    warnings : list of str
        Implausible results; empty when plausible.
    deck : list of DeckLine
        Gauge lines across the width (empty without).
    bias_correction : float
        N·m², included in EI: the second-order correction of 1/c's convexity bias.
    EI_std_calibration : float
        N·m², included in EI_std: its share from the sensors' calibration.
    """

    EI: float
    EI_std: float
    method: str
    window: Window
    per_sensor: list[SensorResult]
    modal_series: dict[int, float]
    params: dict[str, tuple[float, float, str]] = field(default_factory=dict)
    chi2: float = 0.0
    dof: int = 0
    notes: list[str] = field(default_factory=list)
    load_sources: dict[str, str] = field(default_factory=dict)
    f1_hz: float = 0.0
    findings: list[Finding] = field(default_factory=list)  # declared vs measured
    #: implausible results (EI far from the design, a W₀ the loads cannot give): see
    #: pipeline.identification.plausibility; stable strings, empty when plausible
    warnings: list[str] = field(default_factory=list)
    deck: list[DeckLine] = field(default_factory=list)  # gauge lines across the width
    #: N m², included in EI: the second-order correction of 1/c's convexity bias (single_ei;
    #: 0 where σ_EI/EI < 1 %, and for the FE least squares, which does not apply it)
    bias_correction: float = 0.0
    #: N m², included in EI_std: its share from the sensors' calibration (gain_std), which a
    #: series does not average down (pipeline/identification/calibration.py)
    EI_std_calibration: float = 0.0

    def to_json(self) -> dict:
        """The JSON report.

        Returns
        -------
        dict
            EI, EI_std (N·m², with ``EI_unit``), method, window (s), per_sensor,
            modal_series, params, chi2, dof, f1_hz, load_sources, notes, findings, warnings
            (a list of str, empty when the result is plausible), and ``deck`` when there
            are gauge lines.
        """
        return {
            "EI": self.EI,
            "EI_std": self.EI_std,
            "EI_std_calibration": self.EI_std_calibration,
            "EI_unit": "N m^2",
            "bias_correction": self.bias_correction,
            "method": self.method,
            "window": {"start": self.window.start, "end": self.window.end,
                       "tail": self.window.tail, "timed_out": self.window.timed_out},
            "per_sensor": [{"id": s.id, "x": s.x, "quantity": s.quantity, "channel": s.channel,
                            "W0": s.W0, "W0_std": s.W0_std, "EI": s.EI, "EI_std": s.EI_std}
                           for s in self.per_sensor],
            "modal_series": {str(n): v for n, v in self.modal_series.items()},
            "params": {k: {"value": v, "std": sd, "unit": u}
                       for k, (v, sd, u) in self.params.items()},
            "chi2": self.chi2,
            "dof": self.dof,
            "f1_hz": self.f1_hz,
            "load_sources": self.load_sources,
            "notes": self.notes,
            "findings": [f.to_json() for f in self.findings],
            "warnings": list(self.warnings),
            **({"deck": [d.to_json() for d in self.deck]} if self.deck else {}),
        }


_MODES: dict[tuple[int, int], tuple] = {}


def cached_modes(beam, n_modes: int):
    """``eigenmodes(beam, n_modes)``, remembered per beam object (the site's beams are cached
    and immutable).

    Parameters
    ----------
    beam : Beam
    n_modes : int

    Returns
    -------
    Modes
        As :func:`pipeline.structure.beam.eigenmodes` returns them.
    """
    key = (id(beam), n_modes)
    hit = _MODES.get(key)
    if hit is None or hit[0] is not beam:
        if len(_MODES) > 64:
            _MODES.clear()
        hit = (beam, eigenmodes(beam, n_modes))
        _MODES[key] = hit
    return hit[1]


def fundamental_frequency(site: SiteConfig, EI: float) -> float:
    """The FE model's fundamental frequency.

    Parameters
    ----------
    site : SiteConfig
    EI : float
        The reference stiffness, N·m².

    Returns
    -------
    float
        f₁, Hz.
    """
    return float(cached_modes(site_beam(site, EI), 1).frequencies_hz[0])


def _build_parameters(site: SiteConfig, beam) -> list[Parameter]:
    """Parameters from identify.parameters, with initial values from the design."""
    EI0 = site.structure.EI_design or 1.0
    mid = 0.5 * (beam.nodes[:-1] + beam.nodes[1:])
    out: list[Parameter] = []
    for name in site.identify.parameters:
        if name == "EI":
            out.append(Parameter("EI", "EI_group", EI0, elements=tuple(range(len(mid)))))
        elif name == "EI_span":
            ends = site.structure.span_ends
            for i in range(len(site.structure.spans)):
                idx = np.nonzero((mid > ends[i]) & (mid < ends[i + 1]))[0]
                out.append(Parameter(f"EI_span{i + 1}", "EI_group", EI0,
                                     elements=tuple(int(j) for j in idx)))
        elif name == "EI_segment":
            taken = np.zeros(len(mid), bool)
            for k, g in enumerate(site.structure.segments):
                idx = np.nonzero((mid > g.x_start) & (mid < g.x_end))[0]
                taken[idx] = True
                out.append(Parameter(f"EI_segment{k + 1}", "EI_group", g.EI,
                                     elements=tuple(int(j) for j in idx)))
            rest = np.nonzero(~taken)[0]
            out.insert(0, Parameter("EI", "EI_group", EI0, elements=tuple(int(j) for j in rest)))
        elif name == "eta":
            out.append(Parameter("eta", "eta", 1.0, unit="1"))
        else:
            kind, _, idx = name.partition(":")
            s = site.structure.supports[int(idx)]
            current = s.k_v if kind == "k_v" else s.k_r
            guess = current or (1e9 if kind == "k_v" else 1e10)
            out.append(Parameter(name, kind, guess, index=int(idx),
                                 unit="N/m" if kind == "k_v" else "N m/rad"))
    return out


def _records_reversed(beam, lines, responses, channels, quiet) -> list[bool]:
    """Per response channel: does the record's largest excursion from its quiet baseline point
    against the largest response of its influence line? A reversed channel does; a record
    whose declared passage is misplaced (a speed in km/h read as m/s) does not."""
    xs = np.linspace(float(beam.nodes[0]), float(beam.nodes[-1]), 401)
    out = []
    for ln, (_, name) in zip(lines, responses):
        il = ln(beam, xs)
        y = np.asarray(channels[name], dtype=float)
        d = y - float(np.median(y[quiet]))
        out.append(bool(np.sign(d[np.argmax(np.abs(d))]) == -np.sign(il[np.argmax(np.abs(il))])))
    return out


def identify_passage(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray], *,
                     window: Window | None = None,
                     modal_terms: tuple[int, ...] = MODAL_TERMS) -> Identification:
    """Identify the site's parameters from one passage (or pulse test) recorded as
    (t, channels).

    EI = A / W₀ per sensor, combined over sensors by weighted least squares
    (docs/method.md §3.2, §5.4), or the FE least squares over ``identify.parameters`` (§4).

    Parameters
    ----------
    site : SiteConfig
        The site: structure, sensors, vehicles or pulses, identification settings.
    t : numpy.ndarray
        Sample times, s, strictly increasing.
    channels : dict of str to numpy.ndarray
        Columns on ``t``: ``w:`` displacements (m) and/or ``e:`` strains, optional ``F:``
        loads (N) and ``x:`` positions (m).
    window : Window, optional
        The integration window, s; default: found in the data
        (:func:`pipeline.identification.window.find_window`).
    modal_terms : tuple of int
        The numbers of modes at which to cut the modal-series comparison; ``()`` for none.

    Returns
    -------
    Identification

    Raises
    ------
    DataError
        A sample beyond its physical limit, no response channel of a configured sensor,
        nothing loading the structure, too few quiet samples before the window, or a
        declared vehicle on the structure outside the window.
    IdentifiabilityError
        The response integrals do not show the load (flat, noise only, the wrong sign, an
        implausible EI), or ``identify.parameters`` has no EI parameter.
    """
    t = np.asarray(t, dtype=float)
    notes: list[str] = []
    responses = response_channels(site, channels)
    check_physical_range(t, channels)
    window, f1 = _window_and_f1(site, t, channels, window)
    if window.timed_out:
        notes.append("the response did not decay within the record or identify.max_duration: "
                     "the window was cut and W0 carries a truncation error")
    w = window_weights(t, window)
    quiet = (t >= window.start - site.identify.pre_window) & (t < window.start)
    if quiet.sum() < MIN_QUIET:
        raise DataError(f"only {int(quiet.sum())} quiet samples before the window start "
                        f"{window.start:.3f} s; need ≥ {MIN_QUIET}")

    beam = site_beam(site, 1.0)  # relative stiffness: EI = 1 × design ratios
    sensors = [s for s, _ in responses]
    integrals: list[ChannelIntegral] = [
        integrate_channel(t, channels[name], w, window, quiet, channel=name)
        for _, name in responses]
    lines = influence_lines(beam, sensors, StaticSolver.of(beam))

    # Loads: pulses (force integral, baseline-corrected) and vehicles (measured or declared).
    point_loads, pulse_std = [], {}
    for p in site.pulses:
        F = channels[p.channel]
        fi = integrate_channel(t, F, w * pulse_support(t, F, quiet), window, quiet,
                               channel=p.channel)
        point_loads.append((p.x, fi.W))
        pulse_std[p.id] = (p.x, fi.W_std)
    histories = _check_coverage(site, t, window, passage_histories(site, t, channels), notes)
    loads: LoadIntegral = load_integral(beam, histories, w, lines, point_loads=point_loads)
    load_sources = {h.id: f"{h.load_source}, {h.position_source}" for h in histories}
    load_sources.update({p.id: f"channel {p.channel}" for p in site.pulses})

    W = np.array([ci.W for ci in integrals])
    gain_std = np.array([sen.gain_std for sen in sensors])
    W_std = with_calibration(W, np.array([ci.W_std for ci in integrals]), gain_std)
    A = np.array([ln.u @ loads.R0 + ln.corr_scale * loads.corr.get(ln.sensor.id, 0.0)
                  for ln in lines])
    A_std = load_uncertainty(beam, lines, histories, pulse_std, w, t, quiet, channels)

    check_load_is_seen([name for _, name in responses], W, W_std, A,
                       reversed_records=lambda: _records_reversed(beam, lines, responses,
                                                                  channels, quiet))

    rigid = all(s.k_v is None and s.k_r is None for s in site.structure.supports)
    EI, EI_std, chi2, dof, method, params, bias = _estimate(site, beam, sensors, loads, A, A_std,
                                                            W, W_std, rigid, notes)
    calibration = 0.0
    if np.any(gain_std > 0):
        if method.startswith("static substitute, influence lines"):
            calibration = ei_calibration_std(EI, A, W, W_std, A_std, gain_std)
        else:
            notes.append("EI_std includes the sensors' calibration (gain_std); the FE least "
                         "squares does not separate its share (EI_std_calibration 0)")
    per_sensor = [_sensor_result(sen, name, ci, a, a_sd, sd)
                  for (sen, name), ci, a, a_sd, sd in zip(responses, integrals, A, A_std, W_std)]
    modal = {}
    if modal_terms and site.identify.parameters == ("EI",) and rigid:
        modal = modal_series(beam, sensors, loads, W, W_std, A_std, modal_terms)
    warnings = plausibility_warnings(EI, site.structure.EI_design,
                                     [(s.channel, s.EI) for s in per_sensor])
    deck, deck_notes = deck_lines(site, per_sensor)
    return Identification(EI, EI_std, method, window, per_sensor, modal, params, chi2, dof,
                          notes + deck_notes, load_sources, f1, findings(site, t, channels),
                          warnings, deck, bias, calibration)


def _window_and_f1(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                   window: Window | None) -> tuple[Window, float]:
    """The integration window (given, or found in the data) and the fundamental frequency, Hz,
    at the design EI (without one: at the EI of a first pass to the end of the record)."""
    EI_guess = site.structure.EI_design
    if EI_guess is None:
        # Without a design EI the fundamental period is unknown: a first pass to the end of the
        # record gives EI, hence f₁, hence the decay window of the second pass.
        first = identify_passage(
            site, t, channels, window=Window(float(load_times(site, t, channels)[0]) - min(
                0.5, 0.1 * site.identify.pre_window), float(t[-1]), min(2.0, 0.1 * (
                    t[-1] - t[0]))), modal_terms=()) if window is None else None
        EI_guess = first.EI if first is not None else 1.0
    f1 = fundamental_frequency(site, EI_guess)
    return (window if window is not None else find_window(site, t, channels, f1)), f1


def _estimate(site: SiteConfig, beam, sensors, loads: LoadIntegral, A, A_std, W, W_std,
              rigid: bool, notes: list[str]):
    """(EI, EI_std, chi2, dof, method, params, bias_correction): one EI in closed form
    (docs/method.md §3.2, its 1/c bias corrected, §5.4), or the FE least squares over the
    declared parameters (§4; bias_correction 0)."""
    params_spec = site.identify.parameters
    bias = 0.0
    if params_spec == ("EI",) and rigid:
        est = single_ei(A, W, W_std, A_std)
        EI, EI_std, chi2, dof, bias = est.EI, est.EI_std, est.chi2, est.dof, est.bias_correction
        method = "static substitute, influence lines" + (
            " (point pulse)" if site.pulses and not site.vehicles else "")
        params = {"EI": (EI, EI_std, "N m^2")}
    else:
        specs = _build_parameters(site, beam)
        R0 = loads.R0[:, None]
        corr = np.array([loads.corr.get(s.id, 0.0) for s in sensors])[:, None]
        W_eff = np.sqrt(W_std**2 + (A_std * W / np.where(A != 0, A, 1.0)) ** 2)
        fit = fit_parameters(beam_with_design_scale(beam, site), sensors, specs, R0, corr,
                             W[:, None], W_eff[:, None])
        params = {n: (float(v), float(sd), p.unit)
                  for n, v, sd, p in zip(fit.names, fit.values, fit.stds, specs)}
        first_ei = next((n for n in fit.names if n.startswith("EI")), None)
        if first_ei is None:
            raise IdentifiabilityError("identify.parameters must include an EI parameter")
        EI, EI_std = params[first_ei][0], params[first_ei][1]
        chi2, dof = fit.chi2, fit.dof
        method = "static substitute, FE least squares (" + ", ".join(fit.names) + ")"
        if not rigid and params_spec == ("EI",):
            notes.append("elastic supports declared: EI fitted with the FE model, springs fixed")
    return EI, EI_std, chi2, dof, method, params, bias


def _sensor_result(sen, name: str, ci: ChannelIntegral, a: float, a_sd: float,
                   w_sd: float) -> SensorResult:
    """One sensor's own EI = A / W₀ and its σ (W₀ and A independent; ``w_sd``: σ of W₀ with
    the sensor's calibration)."""
    ei_i = a / ci.W if ci.W != 0 else np.inf
    rel = np.sqrt((w_sd / ci.W) ** 2 + (a_sd / a) ** 2) if ci.W and a else np.inf
    return SensorResult(sen.id, sen.x, sen.quantity, name, ci.W, float(w_sd), a, a_sd,
                        float(ei_i), float(abs(ei_i) * rel))


def beam_with_design_scale(beam, site: SiteConfig):
    """The relative beam rescaled to the design EI, so fitted EIs start at the design value.

    Parameters
    ----------
    beam : Beam
        The beam at relative stiffness (EI = 1 × the design ratios).
    site : SiteConfig

    Returns
    -------
    Beam
        The same beam with EI scaled by ``site.structure.EI_design`` (N·m²; 1 when none).
    """
    return beam.with_EI(beam.EI * (site.structure.EI_design or 1.0))


def modal_series(beam, sensors, loads: LoadIntegral, W, W_std, A_std,
                 modal_terms) -> dict[int, float]:
    """EI from the seed's modal series (eq. 18) cut after N modes, combined over sensors as
    the exact estimate is, for comparison with the exact influence-line result.

    Parameters
    ----------
    beam : Beam
        The relative beam (EI = 1 × the design ratios).
    sensors : list of Sensor
    loads : LoadIntegral
        The nodal load integrals R₀ (N·s, N·m·s on rotations) and corrections.
    W, W_std, A_std : numpy.ndarray
        Per sensor: response integral (m·s or s), its σ, and the σ of the predicted
        integral A.
    modal_terms : iterable of int
        Numbers of modes N.

    Returns
    -------
    dict of int to float
        N → EI, N·m², for every N not above the beam's number of modes.
    """
    n_max = max(modal_terms)
    modes = cached_modes(beam, n_max)
    Q, meta = sensor_load_vectors(beam, sensors)
    per_n = {n: [] for n in modal_terms if n <= len(modes.omega)}
    for j, sen in enumerate(sensors):
        corr = meta[j][2] * loads.corr.get(sen.id, 0.0)
        series = modal_series_ei(modes, Q[:, j], loads.R0, corr, 1.0, list(per_n))
        for n, values in per_n.items():
            values.append(series[n])
    return {n: single_ei(np.array(a), W, W_std, A_std).EI for n, a in per_n.items()}


def _check_coverage(site: SiteConfig, t: np.ndarray, window: Window,
                    histories: list[AxleHistory], notes: list[str]) -> list[AxleHistory]:
    """A declared-speed vehicle must be on the structure only inside the window; the histories
    to integrate.

    The closed form (a constant load over the whole structure) is the complete crossing, and
    W is the running integral averaged over the tail: a vehicle that leaves in the tail (the
    detector's decay hold, where the response is already quiet) is integrated on the samples
    with the tail's weights instead, as W is, so R₀ and W stay the same integral. One still on
    the structure at the window's end, or on it before the start, is refused."""
    L = site.structure.length
    out = list(histories)
    for v in site.vehicles:
        ids = {a.id for a in v.axles}
        if not any(h.s is None for h in histories if h.id in ids):
            continue
        t_in = v.entry_time
        t_out = v.entry_time + (L + v.length) / v.speed
        if t_in < window.start or t_out > window.end:
            raise DataError(
                f"vehicle {v.id}: declared on the structure from {t_in:.2f} s to "
                f"{t_out:.2f} s, outside the integration window [{window.start:.2f}, "
                f"{window.end:.2f}] s (check entry_time and speed, or the record length)")
        if t_out > window.end - window.tail:
            offset = {a.id: a.offset for a in v.axles}
            out = [replace(h, s=v.speed * (t - t_in) - offset[h.id], speed=None,
                           position_source="declared speed, on the samples")
                   if h.id in ids and h.s is None else h for h in out]
            notes.append(f"vehicle {v.id} leaves at {t_out:.2f} s, in the averaged tail "
                         f"[{window.end - window.tail:.2f}, {window.end:.2f}] s: its load is "
                         "integrated on the samples with the tail's weights, as the response")
    return out
