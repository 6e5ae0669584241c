"""The loop's stiffness matrix, fast: K(θ) = Σ_e EI_e K_e + support springs assembled straight
into upper banded storage and factorised by banded Cholesky (docs/method.md §7.1), since the fit
refactorises it at every model evaluation.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from pipeline.core.errors import DataError
from pipeline.structure.beam import Beam

_U = 3  # half-bandwidth of the Hermite beam stiffness in node order


class BandedStiffness:
    """Fast assembly and Cholesky factorisation of K(θ) = Σ_e EI_e K_e + springs, in the upper
    banded storage of ``scipy.linalg.solveh_banded``. Rigid dofs are replaced by identity rows
    (exact elimination: the solution is zero there when the right-hand side is)."""

    def __init__(self, beam: Beam):
        self.n_dof = beam.n_dof
        self.support_nodes = beam.support_nodes
        L = np.diff(beam.nodes)
        n_el = len(L)
        k = np.array([[12, 6, -12, 6], [6, 4, -6, 2], [-12, -6, 12, -6], [6, 2, -6, 4]], float)
        powers = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
        blocks = k[None] * L[:, None, None] ** powers[None] / L[:, None, None] ** 3
        a_idx, b_idx = np.triu_indices(4)
        self._vals = blocks[:, a_idx, b_idx]  # (n_el, 10) for unit EI
        cols = 2 * np.arange(n_el)[:, None] + b_idx[None]
        rows = _U + a_idx[None] - b_idx[None]
        self._flat = (rows * self.n_dof + cols).ravel()

    def factor(self, EI_el: np.ndarray, k_v: list, k_r: list):
        """Cholesky factor of K for element rigidities EI_el (N m²) and the support springs."""
        ab = np.bincount(self._flat, weights=(self._vals * EI_el[:, None]).ravel(),
                         minlength=(_U + 1) * self.n_dof).reshape(_U + 1, self.n_dof)
        rigid = []
        for node, kv, kr in zip(self.support_nodes, k_v, k_r):
            if kv is None:
                rigid.append(2 * node)
            else:
                ab[_U, 2 * node] += kv
            if kr is not None and math.isinf(kr):
                rigid.append(2 * node + 1)  # clamped: the rotation is eliminated exactly
            elif kr is not None:
                ab[_U, 2 * node + 1] += kr
        for d in rigid:
            ab[:, d] = 0.0
            for j in range(d, min(d + _U + 1, self.n_dof)):
                ab[_U - (j - d), j] = 0.0
            ab[_U, d] = 1.0
        try:
            cho = scipy.linalg.cholesky_banded(ab, lower=False, check_finite=False)
        except np.linalg.LinAlgError as exc:
            raise DataError("the model is a mechanism (singular stiffness)") from exc
        return cho, np.array(rigid, dtype=int)

    @staticmethod
    def solve(factor, rhs: np.ndarray) -> np.ndarray:
        cho, rigid = factor
        rhs = np.array(rhs, dtype=float, copy=True)
        if len(rigid):
            rhs[rigid] = 0.0
        return scipy.linalg.cho_solve_banded((cho, False), rhs, check_finite=False)
