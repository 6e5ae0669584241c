"""Dynamic response of the FE beam to moving axles: modal superposition with static correction.

    M q̈ + C q̇ + K q = f(t),   f(t) = Σ_k η_k P_k(t) N(s_k(t))ᵀ   (seed eq. 25)

The n lowest mass-normalised modes φₙ carry the dynamics, ÿₙ + 2ζωₙẏₙ + ωₙ²yₙ = φₙᵀf, each
integrated exactly for a load varying linearly between samples (first-order hold). The modes left
out respond quasi-statically, so their share is added as the exact static response minus its
modal part ("mode acceleration" correction):

    r_i(t) = Σₙ ψᵢₙ yₙ(t) + [ r_i,static(t) − Σₙ ψᵢₙ pₙ(t)/ωₙ² ]

with ψᵢₙ the sensor's reading of mode n and r_i,static the influence-line response. The time
integral of r_i is then exactly the static response to the time-integrated load (docs/method.md §1.6),
whatever the number of modes kept, which is what makes the simulator a fair ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal

from pipeline.sim.tracks import AxleTrack
from pipeline.structure.beam import Beam, Modes, StaticSolver, eigenmodes, hermite_shape
from pipeline.structure.influence import SensorSpec, influence_lines, sensor_load_vectors


@dataclass(frozen=True)
class Response:
    """Simulated sensor responses (true values, no sensor errors).

    t: s; values: sensor id -> array (m for displacement, 1 for strain); quasi_static: the same
    without dynamics (the static response to the instantaneous loads); modes: the modes used.
    """

    t: np.ndarray
    values: dict[str, np.ndarray]
    quasi_static: dict[str, np.ndarray]
    modes: Modes


def modal_filter(omega: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (b, a) taking samples of p(t) to samples of y(t) for ÿ + 2ζωẏ + ω²y = p,
    exact for p linear between samples (first-order hold), zero initial state."""
    A = np.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    D = np.array([[0.0]])
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((A, B, C, D), dt, method="foh")
    b, a = scipy.signal.ss2tf(Ad, Bd, Cd, Dd)
    return np.asarray(b[0]), np.asarray(a)


def choose_modes(beam: Beam, rate_hz: float, max_modes: int = 40) -> Modes:
    """Modes kept in the dynamics: those below 0.2·rate (well resolved by the sample rate)."""
    modes = eigenmodes(beam, max_modes)
    keep = modes.frequencies_hz < 0.2 * rate_hz
    keep[0] = True
    return Modes(modes.omega[keep], modes.shapes[:, keep])


def simulate_response(beam: Beam, sensors: list[SensorSpec], t: np.ndarray,
                      tracks: list[AxleTrack], *, damping_ratio: float = 0.02,
                      modes: Modes | None = None) -> Response:
    """Sensor responses on the uniform time grid t (s), starting at rest."""
    dt = float(t[1] - t[0])
    modes = modes or choose_modes(beam, 1.0 / dt)
    n_modes = len(modes.omega)
    # Modal loads pₙ(t) = Σ_k η_k P_k(t) φₙ(s_k(t)) and the static response at every sensor.
    p = np.zeros((n_modes, len(t)))
    lines = influence_lines(beam, sensors, StaticSolver.of(beam))
    static = {s.id: np.zeros(len(t)) for s in sensors}
    for tr in tracks:
        dofs, N = hermite_shape(beam, tr.s)
        load = tr.eta * tr.P
        phi_s = np.einsum("ij,ijn->in", N, modes.shapes[dofs])  # (n_t, n_modes)
        p += (phi_s * load[:, None]).T
        for line in lines:
            static[line.sensor.id] += load * line(beam, tr.s)
    Q, _ = sensor_load_vectors(beam, sensors)
    psi = Q.T @ modes.shapes  # (n_sensors, n_modes): reading of each mode at each sensor
    y = np.empty_like(p)
    for n in range(n_modes):
        b, a = modal_filter(modes.omega[n], damping_ratio, dt)
        y[n] = scipy.signal.lfilter(b, a, p[n])
    modal_static = psi @ (p / modes.omega[:, None] ** 2)
    dynamic = psi @ y
    values = {s.id: dynamic[i] + static[s.id] - modal_static[i] for i, s in enumerate(sensors)}
    return Response(t, values, static, modes)
