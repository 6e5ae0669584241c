"""other_traffic's start grid (pipeline/loop/effects.py): the residual's derivative in the
load of a unit axle entering at each (entry time, speed) node, the columns its starting points
are chosen from."""

from __future__ import annotations

import math

import numpy as np

from pipeline.structure.beam import path_response

__all__ = ["grid_columns"]


def grid_columns(p, nodes: list[tuple[float, float]], U: np.ndarray) -> np.ndarray:
    """Jacobian columns of other_traffic's start grid, (n_s (1 + n_td), n_nodes): the residual's
    derivative in the load of a unit axle entering at te (s) at v (m/s), W₀ rows then the time
    rows sensor-major (quasi-static: U the sensor fields). Each node's response is gathered
    where its axle is on the beam and read there by T's columns (pipeline.loop.readout); without
    a usable readout it is filtered at full rate, a chunk of nodes at a time (all at once would
    hold n_t × n_s × n_grid floats: over a GB for a minute at 200 Hz)."""
    n_s = p.n_sensors
    ones = np.ones(len(p.t))
    if p.readout.usable:
        J = np.zeros((n_s * (1 + p.n_td), len(nodes)))
        for g, read in _grid_reads(p, nodes, U):
            J[:n_s, g] = -read[:, 0] / p.W_std
            J[n_s:, g] = -(read[:, 1:] / p.sigma_td[:, None]).ravel()
        return J
    blocks = []
    for k in range(0, len(nodes), 32):
        R = np.stack([path_response(p.beam, v * (p.t - te), ones, U)
                      for te, v in nodes[k:k + 32]], axis=2)  # (n_t, n_s, chunk)
        blocks.append(np.concatenate([
            -np.einsum("t,tsg->sg", p.weights, R) / p.W_std[:, None],
            -(p.lowpass_columns(R)[p.td_index] / p.sigma_td[None, :, None]).transpose(
                1, 0, 2).reshape(-1, R.shape[2])], axis=0))
    return np.concatenate(blocks, axis=1)


def _grid_reads(p, nodes: list[tuple[float, float]], U: np.ndarray):
    """(node index, T-read (n_s, 1 + n_td)) of each grid node's unit axle that is on the beam
    inside the record. The nodes of one speed whose entries differ by whole steps of the read
    grid (every sample, or every m-th with the readout's coarse step m) are time shifts of one
    response: it is evaluated once per speed, on the read grid (extended beyond the record) of
    a whole crossing, and each node reads its shifted rows; any other node is evaluated on its
    own, on the read grid. A crossing the record's ends cut is read on the coarse grid too,
    through the coarse samples beyond them (its path is known there)."""
    ends = p.beam.nodes[[0, -1]]
    ro = p.readout
    m = ro.coarse_step
    # With a coarse step, every crossing is read on every m-th sample through T C
    # (pipeline/loop/readout.py), with the coarse samples beyond the record's ends: a grid
    # node's path is known there. Row j + off of read_t is read-grid sample j.
    read_t, off = (ro.coarse_outside, 1) if m > 1 else (ro.Tt, 0)
    t0, dt = float(p.t[0]), p.dt
    by_speed: dict[float, list[tuple[int, float]]] = {}
    for g, (te, v) in enumerate(nodes):
        by_speed.setdefault(v, []).append((g, te))
    for v, group in by_speed.items():
        te0 = group[0][1]
        # the crossing of the first node on the read grid (steps of m samples), extended by
        # the interpolation's reach, and beyond the record where it runs out of it
        j0 = math.floor((te0 + ends[0] / v - t0) / (m * dt)) - 2
        j1 = math.ceil((te0 + ends[1] / v - t0) / (m * dt)) + 3
        base = path_response(p.beam, v * (t0 + np.arange(j0, j1) * m * dt - te0),
                             np.ones(j1 - j0), U)  # (j1 − j0, n_s), 0 off the beam
        for g, te in group:
            on = _on_beam(p.t, v, te, ends)
            if not len(on):
                continue
            k = (te - te0) / (m * dt)
            if abs(k - round(k)) > 1e-6:  # not a shift of the first node: on its own
                j = np.arange(on[0] // m - 1, on[-1] // m + 3) if m > 1 else on
                r = path_response(p.beam, v * (t0 + j * m * dt - te), np.ones(len(j)), U)
                yield g, r.T @ read_t[j[0] + off:j[-1] + 1 + off]
                continue
            a, b = j0 + round(k), j1 + round(k)
            lo, hi = max(a, -off), min(b, len(read_t) - off)
            if hi > lo:
                yield g, base[lo - a:hi - a].T @ read_t[lo + off:hi + off]


def _on_beam(t: np.ndarray, v: float, te: float, ends: np.ndarray) -> np.ndarray:
    """The samples k of ``t`` where ends[0] ≤ v (t_k − te) ≤ ends[1] (t uniform and rising),
    found from the times of entry and exit, then settled on the comparison itself."""
    n, t0, dt = len(t), float(t[0]), float(t[1] - t[0]) if len(t) > 1 else 1.0
    a = min(max(math.ceil((te + ends[0] / v - t0) / dt), 0), n)
    b = min(max(math.floor((te + ends[1] / v - t0) / dt) + 1, 0), n)
    while a > 0 and v * (t[a - 1] - te) >= ends[0]:
        a -= 1
    while a < n and v * (t[a] - te) < ends[0]:
        a += 1
    while b < n and v * (t[b] - te) <= ends[1]:
        b += 1
    while b > a and v * (t[b - 1] - te) > ends[1]:
        b -= 1
    return np.arange(a, max(a, b))

