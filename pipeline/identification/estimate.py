"""Estimators: one EI from several sensors, FE multi-parameter least squares, the modal series,
the second-moment estimator, and inverse-variance combination of passages.

All pure functions on passage integrals; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from pipeline.core.errors import IdentifiabilityError
from pipeline.structure.beam import Beam, Modes, StaticSolver, Support, stiffness_matrix
from pipeline.structure.influence import SensorSpec, sensor_load_vectors

#: The 1/c convexity correction is applied once the bias it removes, (σ_c/c)²·EI, exceeds this
#: fraction of σ_EI = (σ_c/c)·EI, i.e. once σ_c/c exceeds it: below, it is immaterial (a 1 %
#: relative noise on W₀ biases EI by 0.01 σ), and well-measured passages are left untouched.
BIAS_CORRECTION_MIN_REL = 0.01


@dataclass(frozen=True)
class ScalarEstimate:
    """One EI from several sensors (:func:`single_ei`).

    Attributes
    ----------
    EI, EI_std : float
        EI and its standard uncertainty, N·m².
    chi2 : float
        The fit's χ².
    dof : int
        Its degrees of freedom, n − 1 for n sensors.
    bias_correction : float
        N·m², already included in EI; 0 when not applied.
    """

    EI: float
    EI_std: float
    chi2: float
    dof: int
    bias_correction: float = 0.0


def single_ei(A: np.ndarray, W: np.ndarray, W_std: np.ndarray,
              A_std: np.ndarray | None = None) -> ScalarEstimate:
    """One EI from several sensors: weighted least squares for the flexibility c = 1/EI in
    Wᵢ = Aᵢ·c (docs/method.md §3.2).

    The variance of each residual is σ_Wᵢ² + c² σ_Aᵢ² (noise in measured loads), iterated
    twice. EI = (1/ĉ)(1 − r̂² + 3r̂⁴) with r̂ = σ_c/ĉ removes 1/c's convexity bias to O(r⁶)
    (docs/method.md §5.4); it is applied from r̂ ≥ ``BIAS_CORRECTION_MIN_REL``. σ_EI = σ_c/c².

    Parameters
    ----------
    A : numpy.ndarray
        Per sensor, the response integral predicted at EI = 1 N·m² (N·m²·m·s, or N·m²·s for
        strain).
    W : numpy.ndarray
        The measured response integrals, m·s (or s).
    W_std : numpy.ndarray
        Their standard uncertainties, same unit.
    A_std : numpy.ndarray, optional
        The standard uncertainties of A (measured loads); default 0.

    Returns
    -------
    ScalarEstimate
        EI, EI_std in N·m² (EI_std 0 for noise-free data).
    """
    A = np.asarray(A, float)
    W = np.asarray(W, float)
    W_std = np.asarray(W_std, float)
    A_std = np.zeros_like(A) if A_std is None else np.asarray(A_std, float)
    c = float(np.sum(A * W) / np.sum(A * A))
    for _ in range(2):
        var = W_std**2 + c**2 * A_std**2
        if np.all(var == 0):
            var = np.ones_like(var)  # noise-free data: plain least squares, σ = 0
            c = float(np.sum(A * W) / np.sum(A * A))
            return ScalarEstimate(1.0 / c, 0.0, 0.0, len(A) - 1)
        var = np.where(var > 0, var, np.min(var[var > 0]))
        wts = 1.0 / var
        c = float(np.sum(wts * A * W) / np.sum(wts * A * A))
    c_std = float(1.0 / np.sqrt(np.sum(wts * A * A)))
    chi2 = float(np.sum(wts * (W - A * c) ** 2))
    rel = abs(c_std / c)
    correction = (-rel**2 + 3.0 * rel**4) / c if rel >= BIAS_CORRECTION_MIN_REL else 0.0
    return ScalarEstimate(1.0 / c + correction, c_std / c**2, chi2, len(A) - 1, correction)


def combine(values: np.ndarray, stds: np.ndarray) -> tuple[float, float]:
    """The inverse-variance weighted mean and its standard uncertainty.

    Parameters
    ----------
    values : numpy.ndarray
        The estimates (any one unit).
    stds : numpy.ndarray
        Their standard uncertainties, same unit.

    Returns
    -------
    mean : float
    std : float
        1/√Σσᵢ⁻². With any σᵢ ≤ 0: the plain mean and 0.
    """
    values = np.asarray(values, float)
    stds = np.asarray(stds, float)
    if np.any(stds <= 0):
        return float(np.mean(values)), 0.0
    w = 1.0 / stds**2
    return float(np.sum(w * values) / np.sum(w)), float(1.0 / np.sqrt(np.sum(w)))


def modal_series_ei(modes: Modes, sensor_vector: np.ndarray, R0: np.ndarray, corr: float,
                    W: float, n_terms: list[int]) -> dict[int, float]:
    """Seed eq. (18) on the FE model (EI = 1 modes), cut after N eigenfunctions
    (docs/method.md §3.4):

        W₀ = (1/EI) Σₙ ψₙ (φₙᵀR₀) / μₙ,  μₙ = ωₙ²(EI = 1),  ψₙ = sensor reading of mode n.

    Parameters
    ----------
    modes : Modes
        Eigenmodes of the beam at EI = 1 (ω in rad/s).
    sensor_vector : numpy.ndarray
        The sensor's reading vector Q over the dofs.
    R0 : numpy.ndarray
        The nodal load integral, N·s (N·m·s on rotations).
    corr : float
        The clamped-end strain term (0 for displacement).
    W : float
        The measured response integral, m·s (or s for strain).
    n_terms : list of int
        The numbers of modes N.

    Returns
    -------
    dict of int to float
        N → EI_N, N·m², for N not above the number of modes computed.
    """
    mu = modes.omega**2
    terms = (sensor_vector @ modes.shapes) * (modes.shapes.T @ R0) / mu
    cum = np.cumsum(terms)
    return {n: float((cum[n - 1] + corr) / W) for n in n_terms if n <= len(mu)}


# --- FE multi-parameter identification (seed §5, eq. 29) -------------------------------------

@dataclass(frozen=True)
class Parameter:
    """One stiffness parameter of :func:`fit_parameters` (docs/method.md §4.1).

    Attributes
    ----------
    name : str
    kind : str
        ``"EI_group"`` (scales the EI of the elements in ``elements``, N·m²), ``"k_v"``
        (N/m) or ``"k_r"`` (N·m/rad) of support ``index``, ``"eta"`` (lateral factor, 1).
    value : float
        The initial value, in ``unit``.
    index : int
        The support, for k_v and k_r.
    elements : tuple of int
        The elements, for EI_group.
    unit : str
    """

    name: str
    kind: str
    value: float
    index: int = -1
    elements: tuple[int, ...] = ()
    unit: str = "N m^2"


@dataclass(frozen=True)
class FitResult:
    """The result of :func:`fit_parameters` (SI units: each parameter's own).

    Attributes
    ----------
    names : tuple of str
    values, stds : numpy.ndarray
        The estimates and their standard uncertainties.
    cov : numpy.ndarray
        Their covariance.
    residuals : numpy.ndarray
        The weighted residuals (W − predicted)/σ, flattened.
    chi2 : float
    dof : int
        Equations minus parameters.
    singular_values : numpy.ndarray
        Of the weighted Jacobian in log parameters (identifiability).
    condition : float
        Their ratio, largest over smallest.
    predicted : numpy.ndarray
        The predicted integrals at the solution, (n_sensors, n_passages).
    """

    names: tuple[str, ...]
    values: np.ndarray
    stds: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    chi2: float
    dof: int
    singular_values: np.ndarray
    condition: float
    predicted: np.ndarray


def apply_parameters(beam: Beam, params: list[Parameter], values: np.ndarray) -> tuple[Beam, float]:
    """Set parameters on a beam.

    Parameters
    ----------
    beam : Beam
    params : list of Parameter
    values : numpy.ndarray
        One value per parameter, in its unit.

    Returns
    -------
    beam : Beam
        The beam with the EI groups (keeping the element ratios inside each group) and the
        support springs set.
    eta : float
        η, 1 unless a parameter sets it.
    """
    EI = beam.EI.copy()
    supports = list(beam.supports)
    eta = 1.0
    for p, v in zip(params, values):
        if p.kind == "EI_group":
            idx = np.asarray(p.elements)
            # Keep the element ratios inside the group (segments of known relative stiffness).
            EI[idx] = beam.EI[idx] / beam.EI[idx].max() * v
        elif p.kind == "k_v":
            s = supports[p.index]
            supports[p.index] = Support(s.x, v, s.k_r)
        elif p.kind == "k_r":
            s = supports[p.index]
            supports[p.index] = Support(s.x, s.k_v, v)
        elif p.kind == "eta":
            eta = v
    out = beam.with_EI(EI)
    if any(p.kind in ("k_v", "k_r") for p in params):
        out = out.with_supports(tuple(supports))
    return out, eta


def predict_integrals(beam: Beam, sensors: list[SensorSpec], R0: np.ndarray,
                      corr: np.ndarray) -> np.ndarray:
    """The predicted response integrals Qᵀ K⁻¹ R₀ + z/EI_e · corr.

    Parameters
    ----------
    beam : Beam
    sensors : list of SensorSpec
    R0 : numpy.ndarray
        (n_dof, n_passages) nodal load integrals, N·s (N·m·s on rotations).
    corr : numpy.ndarray
        (n_sensors, n_passages) clamped-end terms (zero for displacement sensors).

    Returns
    -------
    numpy.ndarray
        (n_sensors, n_passages): m·s for displacement, s for strain.
    """
    Q, meta = sensor_load_vectors(beam, sensors)
    q = StaticSolver.of(beam).solve(R0)
    scale = np.array([m[2] for m in meta])[:, None]
    return Q.T @ q + scale * corr


def fit_parameters(beam: Beam, sensors: list[SensorSpec], params: list[Parameter],
                   R0: np.ndarray, corr: np.ndarray, W: np.ndarray, W_std: np.ndarray,
                   *, cond_limit: float = 1e8) -> FitResult:
    """Weighted non-linear least squares for the parameters (in log space, so all stay positive)
    with covariance (JᵀJ)⁻¹ from the weighted Jacobian at the solution.

    docs/method.md §4.2–4.4.

    Parameters
    ----------
    beam : Beam
    sensors : list of SensorSpec
    params : list of Parameter
        The parameters with their initial values (> 0).
    R0, corr : numpy.ndarray
        As :func:`predict_integrals`.
    W, W_std : numpy.ndarray
        (n_sensors, n_passages) measured integrals and their standard uncertainties (m·s, or
        s for strain).
    cond_limit : float
        The largest condition number of the weighted Jacobian accepted.

    Returns
    -------
    FitResult

    Raises
    ------
    IdentifiabilityError
        Fewer equations than parameters, or a weighted Jacobian whose condition number exceeds
        ``cond_limit`` (at the start or the solution), naming the parameters in the unresolved
        direction.
    """
    W = np.atleast_2d(W)
    W_std = np.atleast_2d(W_std)
    R0 = R0.reshape(beam.n_dof, -1)
    corr = corr.reshape(len(sensors), -1)
    sigma = np.where(W_std > 0, W_std, np.abs(W).max() * 1e-9 + 1e-300)
    n_eq = W.size
    names = tuple(p.name for p in params)
    if n_eq < len(params):
        raise IdentifiabilityError(
            f"{len(params)} parameters ({', '.join(names)}) cannot be identified from {n_eq} "
            f"equations ({len(sensors)} sensor(s) × {W.shape[1]} passage(s)); add sensors")
    x0 = np.log([p.value for p in params])

    def residual(x):
        b, eta = apply_parameters(beam, params, np.exp(x))
        return ((eta * predict_integrals(b, sensors, R0, corr) - W) / sigma).ravel()

    def jac(x):
        # Exact derivatives, not finite differences: a difference quotient divides the solver's
        # rounding (≈ cond(K)·ε) by the step, a noise floor (~1e-6 relative) that makes an exact
        # confounding such as EI with eta look conditioned (~1e6 < cond_limit).
        return log_jacobian(beam, sensors, params, np.exp(x), R0, corr) / sigma.reshape(-1, 1)

    _check_rank(jac(x0), names, cond_limit)
    sol = scipy.optimize.least_squares(residual, x0, jac=jac, method="trf", x_scale=1.0,
                                       xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
    J = jac(sol.x)
    s = _check_rank(J, names, cond_limit)
    cov_log = np.linalg.inv(J.T @ J)
    vals = np.exp(sol.x)
    cov = cov_log * np.outer(vals, vals)
    r = residual(sol.x)
    b, eta = apply_parameters(beam, params, vals)
    predicted = eta * predict_integrals(b, sensors, R0, corr)
    return FitResult(names, vals, np.sqrt(np.diag(cov)), cov, r, float(r @ r),
                     n_eq - len(params), s, float(s[0] / s[-1]), predicted)


def log_jacobian(beam: Beam, sensors: list[SensorSpec], params: list[Parameter],
                 values: np.ndarray, R0: np.ndarray, corr: np.ndarray) -> np.ndarray:
    """The exact Jacobian ∂(predicted integrals)/∂(log parameter) (docs/method.md §4.2).

    With q = K⁻¹R₀ and predicted = η (Qᵀq + z/EI_e·corr): an EI group scales its elements'
    stiffness K_g, so ∂q/∂log v = −K⁻¹K_g q (and the strain term of a gauge in the group scales
    as 1/v); a support spring k adds k·e eᵀ, so ∂q/∂log k = −K⁻¹(k q_d e_d); η multiplies all.

    Parameters
    ----------
    beam : Beam
    sensors : list of SensorSpec
    params : list of Parameter
    values : numpy.ndarray
        The parameters' values, in their units.
    R0, corr : numpy.ndarray
        As :func:`predict_integrals`.

    Returns
    -------
    numpy.ndarray
        (n_sensors·n_passages, n_params), in the integrals' units (m·s or s) per unit log.
    """
    b, eta = apply_parameters(beam, params, values)
    R0 = R0.reshape(b.n_dof, -1)
    corr = corr.reshape(len(sensors), -1)
    solver = StaticSolver.of(b)
    Q, meta = sensor_load_vectors(b, sensors)
    q = solver.solve(R0)
    strain = np.array([m[2] for m in meta])[:, None] * corr
    gauge_el = np.array([m[0] if m[2] else -1 for m in meta])
    no_springs = tuple(Support(s.x) for s in b.supports)
    cols = []
    for p, v in zip(params, values):
        if p.kind == "eta":
            d = eta * (Q.T @ q + strain)
        elif p.kind == "EI_group":
            EI_g = np.zeros_like(b.EI)
            idx = np.asarray(p.elements, dtype=int)
            EI_g[idx] = b.EI[idx]
            K_g = stiffness_matrix(b.with_EI(EI_g).with_supports(no_springs))
            dq = -solver.solve(K_g @ q)
            in_g = np.isin(gauge_el, idx)[:, None]
            d = eta * (Q.T @ dq - np.where(in_g, strain, 0.0))
        else:  # k_v / k_r of support p.index
            dof = 2 * b.support_nodes[p.index] + (1 if p.kind == "k_r" else 0)
            f = np.zeros_like(q)
            f[dof] = v * q[dof]
            d = eta * (Q.T @ -solver.solve(f))
        cols.append(d.ravel())
    return np.stack(cols, axis=1)


def _check_rank(J: np.ndarray, names: tuple[str, ...], cond_limit: float) -> np.ndarray:
    """Singular values of J; raises IdentifiabilityError when J is (numerically) rank-deficient."""
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    if s[0] == 0 or s[-1] < s[0] / cond_limit:
        v = Vt[-1]
        involved = [f"{n} ({v_:+.2f})" for n, v_ in zip(names, v) if abs(v_) > 0.1]
        cond = np.inf if s[-1] == 0 else s[0] / s[-1]
        raise IdentifiabilityError(
            f"parameters not identifiable from these sensors: the combination "
            f"{', '.join(involved)} leaves the measured integrals unchanged (Jacobian condition "
            f"number {cond:.3g} > {cond_limit:.0e}); add sensors in other spans or fix some of "
            f"these parameters")
    return s


# --- Second-moment estimator (seed eqs. 23a, 24) ----------------------------------------------

def load_autocorrelation(P: np.ndarray, max_lag: int) -> np.ndarray:
    """The load's autocorrelation K_PP(τ), the time average of P(t)P(t+τ) over the record
    (seed eq. 24, docs/method.md §3.5; a stationary, ergodic load).

    Parameters
    ----------
    P : numpy.ndarray
        One measured load history, N, uniformly sampled.
    max_lag : int
        The largest lag, samples.

    Returns
    -------
    numpy.ndarray
        K_PP at lags 0..max_lag samples, N².

    Raises
    ------
    ValueError
        ``max_lag`` outside [0, len(P) − 1].
    """
    P = np.asarray(P, float)
    n = len(P)
    if not 0 <= max_lag < n:
        # Lags ≥ n have no sample pairs (the normalisation would divide by zero).
        raise ValueError(f"max_lag must be in [0, {n - 1}] for {n} samples, got {max_lag}")
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    F = np.fft.rfft(P, nfft)
    acf = np.fft.irfft(F * np.conj(F), nfft)[: max_lag + 1]
    return acf / (n - np.arange(max_lag + 1))


def second_moment_ei(W0: np.ndarray, g: np.ndarray, K_pp: np.ndarray) -> tuple[float, float]:
    """Seed eq. (23a) discretised: EI² = gᵀ K_PP g / E[W₀²] (docs/method.md §3.5).

    Parameters
    ----------
    W0 : numpy.ndarray
        The passage integrals of the ensemble, m·s.
    g : numpy.ndarray
        (n,) weights cⱼ·g(x₀, s(tⱼ)) for EI = 1 along the common path.
    K_pp : numpy.ndarray
        The load autocorrelation at lags 0..n−1, N² (:func:`load_autocorrelation`), read as
        the Toeplitz K_PP(τ₁ − τ₂).

    Returns
    -------
    EI : float
        N·m².
    EI_std : float
        N·m², from the spread of W₀² over the ensemble; NaN for one passage.
    """
    W0 = np.asarray(W0, float)
    n = len(g)
    lags = min(len(K_pp), n)
    # gᵀ K g = Σ_τ K(τ)·r_g(τ)·(2 − δ_τ0), r_g the autocorrelation of g.
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    G = np.fft.rfft(g, nfft)
    r_g = np.fft.irfft(G * np.conj(G), nfft)[:lags]
    quad = K_pp[0] * r_g[0] + 2.0 * float(np.sum(K_pp[1:lags] * r_g[1:lags]))
    m2 = float(np.mean(W0**2))
    EI = float(np.sqrt(quad / m2))
    if len(W0) > 1:
        m2_std = float(np.std(W0**2, ddof=1) / np.sqrt(len(W0)))
        EI_std = 0.5 * EI * m2_std / m2
    else:
        EI_std = float("nan")
    return EI, EI_std
