"""Euler–Bernoulli beam by Hermite finite elements: continuous spans, rigid or elastic supports.

Degrees of freedom per node: deflection w (m, positive downward) and slope θ = dw/dx (rad).
Hermite cubic elements give exact nodal values for loads at nodes (or consistent loads) on
prismatic elements, and since the static field between loaded points is exactly cubic, their
interpolation is exact too: influence lines computed here carry no discretisation error when
the sensor positions are nodes (docs/method.md §1.5).

The stiffness is kept banded (half-bandwidth 3 in the natural node order) and solved with
``scipy.linalg.solveh_banded``; a dense matrix is never formed for static solves.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import Support

#: Half-bandwidth of K in node order (w₀, θ₀, w₁, θ₁, …): an element couples 4 consecutive dofs.
_HALF_BAND = 3


@dataclass(frozen=True)
class Beam:
    """A meshed beam. Build it with :func:`build_beam`.

    Attributes
    ----------
    nodes : numpy.ndarray
        Node coordinates, m, strictly increasing, from 0 to the total length.
    EI : numpy.ndarray
        Flexural rigidity per element, N·m² (len = len(nodes) − 1).
    mass : numpy.ndarray
        Mass per unit length per element, kg/m.
    supports : tuple of Support
        The supports (k_v in N/m, k_r in N·m/rad; None: rigid, or free to rotate).
    support_nodes : tuple of int
        Their node indices.
    free : numpy.ndarray
        Indices of the free dofs into the 2·n_nodes dofs (w, θ per node).
    """

    nodes: np.ndarray
    EI: np.ndarray
    mass: np.ndarray
    supports: tuple[Support, ...]
    support_nodes: tuple[int, ...]
    free: np.ndarray = field(repr=False)  # indices of the free dofs into the 2·n_nodes dofs

    @property
    def length(self) -> float:
        """The total length, m."""
        return float(self.nodes[-1] - self.nodes[0])

    @property
    def n_dof(self) -> int:
        """The number of dofs, 2 per node (deflection m, slope rad)."""
        return 2 * len(self.nodes)

    def node_index(self, x: float) -> int:
        """The index of the node at a position.

        Parameters
        ----------
        x : float
            m.

        Returns
        -------
        int

        Raises
        ------
        ValueError
            x is not a node (beyond 1e-9 of the length, or of 1 m).
        """
        i = int(np.argmin(np.abs(self.nodes - x)))
        if abs(self.nodes[i] - x) > 1e-9 * max(1.0, self.length):
            raise ValueError(f"x = {x} m is not a node of the mesh")
        return i

    def element_of(self, s) -> np.ndarray:
        """The element containing each position.

        Parameters
        ----------
        s : float or array_like
            Positions, m.

        Returns
        -------
        numpy.ndarray
            Element indices; −1 where s is off the beam.
        """
        s = np.asarray(s, dtype=float)
        e = np.searchsorted(self.nodes, s, side="right") - 1
        e = np.clip(e, 0, len(self.nodes) - 2)
        off = (s < self.nodes[0]) | (s > self.nodes[-1])
        return np.where(off, -1, e)

    def with_EI(self, EI: np.ndarray) -> Beam:
        """The same mesh with other element rigidities.

        Parameters
        ----------
        EI : numpy.ndarray
            Per element, N·m².

        Returns
        -------
        Beam
        """
        return Beam(self.nodes, np.asarray(EI, float), self.mass, self.supports,
                    self.support_nodes, self.free)

    def with_supports(self, supports: tuple[Support, ...]) -> Beam:
        """The same mesh with other support stiffnesses at the same positions.

        Parameters
        ----------
        supports : tuple of Support
            One per support, at the same x (m).

        Returns
        -------
        Beam

        Raises
        ------
        ValueError
            The supports' positions differ from the beam's.
        """
        if [s.x for s in supports] != [s.x for s in self.supports]:
            raise ValueError("with_supports keeps the support positions")
        return Beam(self.nodes, self.EI, self.mass, tuple(supports), self.support_nodes,
                    _free_dofs(len(self.nodes), supports, self.support_nodes))


def _free_dofs(n_nodes: int, supports, support_nodes) -> np.ndarray:
    fixed = {2 * i for s, i in zip(supports, support_nodes) if s.k_v is None}
    return np.array([d for d in range(2 * n_nodes) if d not in fixed], dtype=int)


def build_beam(
    spans: list[float] | np.ndarray,
    EI: float | np.ndarray,
    mass_per_length: float,
    supports: list[Support] | None = None,
    *,
    max_element: float | None = None,
    elements_per_span: int | None = None,
    points: list[float] | np.ndarray = (),
    segment_EI: list[tuple[float, float, float]] = (),
) -> Beam:
    """Mesh a continuous beam.

    Parameters
    ----------
    spans : list of float or numpy.ndarray
        Span lengths, m.
    EI : float or numpy.ndarray
        One value for all, or one per span, N·m².
    mass_per_length : float
        kg/m.
    supports : list of Support, optional
        One per span end (len(spans) + 1); default rigid pins.
    max_element : float, optional
        The longest element, m; overrides ``elements_per_span``.
    elements_per_span : int, optional
        Mesh density; default 10 elements per span.
    points : list of float or numpy.ndarray
        Extra positions that must be nodes (sensors, pulse positions, segment ends), m.
    segment_EI : list of (float, float, float)
        (x_start m, x_end m, EI N·m²) overrides for segments (damage, haunches).

    Returns
    -------
    Beam

    Raises
    ------
    ConfigError
        Spans not positive, supports not one per span end or not at the span ends, a point
        outside the structure, EI not a scalar or one per span, or EI not positive.
    """
    spans = np.asarray(spans, dtype=float)
    if spans.ndim != 1 or len(spans) == 0 or np.any(spans <= 0):
        raise ConfigError(f"spans must be positive lengths, got {spans.tolist()}")
    ends = np.concatenate([[0.0], np.cumsum(spans)])
    if supports is None:
        supports = [Support(float(x)) for x in ends]
    if len(supports) != len(ends):
        raise ConfigError(f"{len(spans)} spans need {len(ends)} supports, got {len(supports)}")
    for s, xe in zip(supports, ends):
        if abs(s.x - xe) > 1e-6:
            raise ConfigError(f"support at x = {s.x} m does not sit at a span end ({xe} m)")
    total = ends[-1]
    mandatory = set(np.round(ends, 9))
    for p in points:
        if p < -1e-9 or p > total + 1e-9:
            raise ConfigError(f"point x = {p} m is outside the structure [0, {total}] m")
        mandatory.add(round(float(p), 9))
    for a, b, _ in segment_EI:
        mandatory.update((round(float(a), 9), round(float(b), 9)))
    key = np.array(sorted(mandatory))
    nodes = [key[0]]
    for a, b in itertools.pairwise(key):
        span_len = spans[min(np.searchsorted(ends, a, side="right") - 1, len(spans) - 1)]
        if max_element is not None:
            h = max_element
        else:
            h = span_len / (elements_per_span or 10)
        n = max(1, int(np.ceil((b - a) / h - 1e-9)))
        nodes.extend(np.linspace(a, b, n + 1)[1:])
    nodes = np.asarray(nodes)
    mid = 0.5 * (nodes[:-1] + nodes[1:])
    span_of_el = np.clip(np.searchsorted(ends, mid, side="right") - 1, 0, len(spans) - 1)
    EI_arr = np.asarray(EI, dtype=float)
    if EI_arr.ndim == 0:
        el_EI = np.full(len(mid), float(EI_arr))
    elif EI_arr.shape == (len(spans),):
        el_EI = EI_arr[span_of_el].copy()
    else:
        raise ConfigError(f"EI must be a scalar or one value per span, got shape {EI_arr.shape}")
    for a, b, value in segment_EI:
        el_EI[(mid > a) & (mid < b)] = value
    if np.any(el_EI <= 0):
        raise ConfigError("EI must be positive")
    support_nodes = tuple(int(np.argmin(np.abs(nodes - s.x))) for s in supports)
    return Beam(nodes, el_EI, np.full(len(mid), float(mass_per_length)), tuple(supports),
                support_nodes, _free_dofs(len(nodes), supports, support_nodes))


def _element_blocks(lengths: np.ndarray, factors: np.ndarray, kind: str) -> np.ndarray:
    """Stack of 4×4 element matrices, shape (n_el, 4, 4)."""
    L = lengths[:, None, None]
    if kind == "K":
        base = np.array([[12, 6, -12, 6], [6, 4, -6, 2], [-12, -6, 12, -6], [6, 2, -6, 4]], float)
        powers = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
        return factors[:, None, None] * base * L ** powers / L**3
    base = np.array([[156, 22, 54, -13], [22, 4, 13, -3], [54, 13, 156, -22], [-13, -3, -22, 4]],
                    float)
    powers = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
    return factors[:, None, None] * base * L ** powers * L / 420.0


def _assemble_sparse(beam: Beam, blocks: np.ndarray) -> scipy.sparse.csr_matrix:
    n_el = len(beam.nodes) - 1
    dofs = 2 * np.arange(n_el)[:, None] + np.arange(4)[None, :]
    rows = np.repeat(dofs, 4, axis=1).ravel()
    cols = np.tile(dofs, (1, 4)).ravel()
    return scipy.sparse.csr_matrix((blocks.ravel(), (rows, cols)), shape=(beam.n_dof, beam.n_dof))


def stiffness_matrix(beam: Beam) -> scipy.sparse.csr_matrix:
    """The global stiffness matrix on all dofs, springs included, rigid supports not yet
    removed.

    Parameters
    ----------
    beam : Beam

    Returns
    -------
    scipy.sparse.csr_matrix
        (n_dof, n_dof): N/m, N, N·m/rad by dof pair.
    """
    K = _assemble_sparse(beam, _element_blocks(np.diff(beam.nodes), beam.EI, "K")).tolil()
    for s, i in zip(beam.supports, beam.support_nodes):
        if s.k_v is not None:
            K[2 * i, 2 * i] += s.k_v
        if s.k_r is not None:
            K[2 * i + 1, 2 * i + 1] += s.k_r
    return K.tocsr()


def mass_matrix(beam: Beam) -> scipy.sparse.csr_matrix:
    """The global consistent mass matrix on all dofs.

    Parameters
    ----------
    beam : Beam

    Returns
    -------
    scipy.sparse.csr_matrix
        (n_dof, n_dof), kg (and kg·m, kg·m² on rotations).
    """
    return _assemble_sparse(beam, _element_blocks(np.diff(beam.nodes), beam.mass, "M"))


def _upper_banded(K_free: scipy.sparse.csr_matrix, u: int) -> np.ndarray:
    """Upper banded storage for solveh_banded: ab[u + i − j, j] = K[i, j], i ≤ j."""
    n = K_free.shape[0]
    ab = np.zeros((u + 1, n))
    for k in range(u + 1):
        ab[u - k, k:] = K_free.diagonal(k)
    return ab


@dataclass(frozen=True)
class StaticSolver:
    """Cholesky-factored banded stiffness of one beam; solves K q = f for many load vectors.

    Rigid supports are eliminated (those dofs stay zero); f and q are on all 2·n_nodes dofs.
    Build it with :meth:`of`.
    """

    beam: Beam
    cho: np.ndarray = field(repr=False)

    @classmethod
    def of(cls, beam: Beam) -> StaticSolver:
        """Factor the beam's stiffness.

        Parameters
        ----------
        beam : Beam

        Returns
        -------
        StaticSolver

        Raises
        ------
        ConfigError
            The structure is a mechanism (singular stiffness): check the supports.
        """
        K = stiffness_matrix(beam)[beam.free][:, beam.free]
        ab = _upper_banded(K.tocsr(), _HALF_BAND)
        try:
            cho = scipy.linalg.cholesky_banded(ab, lower=False)
        except np.linalg.LinAlgError as exc:
            raise ConfigError(
                "the structure is a mechanism (stiffness matrix singular): check the supports"
            ) from exc
        return cls(beam, cho)

    def solve(self, f: np.ndarray) -> np.ndarray:
        """Solve K q = f.

        Parameters
        ----------
        f : numpy.ndarray
            Nodal loads, (n_dof,) or (n_dof, k): N on deflections, N·m on slopes (or their
            time integrals, N·s and N·m·s).

        Returns
        -------
        numpy.ndarray
            q = K⁻¹ f, the same shape: m and rad (or m·s and rad·s), zero at rigid supports.
        """
        f = np.asarray(f, dtype=float)
        q = np.zeros_like(f)
        q[self.beam.free] = scipy.linalg.cho_solve_banded((self.cho, False), f[self.beam.free])
        return q


# --- Hermite interpolation --------------------------------------------------------------------

def hermite_shape(beam: Beam, s) -> tuple[np.ndarray, np.ndarray]:
    """Consistent load weights of a unit point load at each position.

    f = Σ N ⊗ dofs is the exact consistent load vector, and N · q[dofs] the Hermite
    interpolation of the nodal field q at s.

    Parameters
    ----------
    beam : Beam
    s : float or array_like
        Positions, m.

    Returns
    -------
    dofs : numpy.ndarray
        (n, 4) int indices into the dof vector.
    N : numpy.ndarray
        (n, 4) shape-function values (1 on deflections, m on slopes); zero where s is off the
        beam.
    """
    s = np.atleast_1d(np.asarray(s, dtype=float))
    e = beam.element_of(s)
    on = e >= 0
    e = np.where(on, e, 0)
    x1 = beam.nodes[e]
    L = beam.nodes[e + 1] - x1
    xi = np.clip((s - x1) / L, 0.0, 1.0)
    N = np.stack([
        1 - 3 * xi**2 + 2 * xi**3,
        L * (xi - 2 * xi**2 + xi**3),
        3 * xi**2 - 2 * xi**3,
        L * (-(xi**2) + xi**3),
    ], axis=1)
    N[~on] = 0.0
    dofs = 2 * e[:, None] + np.arange(4)[None, :]
    return dofs, N


def path_response(beam: Beam, s: np.ndarray, load: np.ndarray, X: np.ndarray,
                  shapes: tuple | None = None) -> np.ndarray:
    """Σ load·N(s)·X at each sample of a load path: the reading of nodal fields under a
    moving load.

    The shapes are evaluated only where the load is on the beam (a long record holds it there
    briefly).

    Parameters
    ----------
    beam : Beam
    s : numpy.ndarray
        The load's position per sample, m.
    load : numpy.ndarray
        The load per sample, N.
    X : numpy.ndarray
        (n_dof, k) nodal fields.
    shapes : tuple, optional
        :func:`path_shapes` of this ``s``, when the caller kept them (the same path read with
        other fields).

    Returns
    -------
    numpy.ndarray
        (n, k): N times the fields' unit; zero where s is off the beam.
    """
    out = np.zeros((len(s), X.shape[1]))
    near, dofs, N = path_shapes(beam, s) if shapes is None else shapes
    out[near] = np.einsum("ij,ijk->ik", N * load[near, None], X[dofs])
    return out


def path_shapes(beam: Beam, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shape functions of a load path, as :func:`path_response` uses them.

    Parameters
    ----------
    beam : Beam
    s : numpy.ndarray
        Positions per sample, m.

    Returns
    -------
    near : numpy.ndarray
        Indices of the samples on the beam.
    dofs, N : numpy.ndarray
        Their :func:`hermite_shape`.
    """
    near = np.nonzero((s >= beam.nodes[0]) & (s <= beam.nodes[-1]))[0]
    dofs, N = hermite_shape(beam, s[near])
    return near, dofs, N


def interpolate(beam: Beam, q: np.ndarray, s) -> np.ndarray:
    """The Hermite interpolation of a nodal field: exact for static fields.

    Parameters
    ----------
    beam : Beam
    q : numpy.ndarray
        Nodal dofs (deflection and slope), (n_dof,).
    s : float or array_like
        Positions, m.

    Returns
    -------
    numpy.ndarray
        The field at s, in the deflection dofs' unit (m for a displacement field).
    """
    dofs, N = hermite_shape(beam, s)
    return np.einsum("ij,ij->i", N, q[dofs])


def consistent_load(beam: Beam, s, weights) -> np.ndarray:
    """Σⱼ weightⱼ · (consistent load vector of a unit load at sⱼ), on all dofs.

    Parameters
    ----------
    beam : Beam
    s : float or array_like
        Positions, m.
    weights : float or array_like
        The load at each, N (or N·s for a load integral).

    Returns
    -------
    numpy.ndarray
        (n_dof,): the weights' unit on deflections, times m on slopes.
    """
    dofs, N = hermite_shape(beam, s)
    w = np.broadcast_to(np.asarray(weights, dtype=float), (N.shape[0],))
    return np.bincount(dofs.ravel(), weights=(N * w[:, None]).ravel(), minlength=beam.n_dof)


def uniform_load(beam: Beam, a: float | None = None, b: float | None = None) -> np.ndarray:
    """The consistent load vector of a unit uniform load (1 N/m) from a to b, exact.

    Per element of length L: [L/2, L²/12, L/2, −L²/12]. This is ∫ N(s) ds, the load integral of a
    constant unit axle load crossing the whole structure at unit speed.

    Parameters
    ----------
    beam : Beam
    a, b : float, optional
        The loaded stretch, m, both nodes; default the whole beam.

    Returns
    -------
    numpy.ndarray
        (n_dof,): N on deflections, N·m on slopes.

    Raises
    ------
    ValueError
        a or b is not a node.
    """
    a = beam.nodes[0] if a is None else a
    b = beam.nodes[-1] if b is None else b
    for x in (a, b):
        beam.node_index(x)  # the span of a uniform load must start and end on nodes
    L = np.diff(beam.nodes)
    mid = 0.5 * (beam.nodes[:-1] + beam.nodes[1:])
    inside = (mid > a) & (mid < b)
    blocks = np.stack([L / 2, L**2 / 12, L / 2, -(L**2) / 12], axis=1) * inside[:, None]
    dofs = 2 * np.arange(len(L))[:, None] + np.arange(4)[None, :]
    return np.bincount(dofs.ravel(), weights=blocks.ravel(), minlength=beam.n_dof)


def integrate_field(beam: Beam, q: np.ndarray) -> float:
    """∫ q(s) ds over the beam of the Hermite-interpolated field, exact: uniform_load · q.

    Parameters
    ----------
    beam : Beam
    q : numpy.ndarray
        Nodal dofs, (n_dof,).

    Returns
    -------
    float
        The field's unit times m.
    """
    return float(uniform_load(beam) @ q)


# --- Modes -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Modes:
    """Mass-normalised eigenmodes: K φ = ω² M φ, φᵀ M φ = 1.

    Attributes
    ----------
    omega : numpy.ndarray
        Angular frequencies, rad/s, shape (n,), increasing.
    shapes : numpy.ndarray
        (n_dof, n) on all dofs (zeros at rigid supports), signed so that their deflections
        sum positive.
    """

    omega: np.ndarray
    shapes: np.ndarray

    @property
    def frequencies_hz(self) -> np.ndarray:
        """ω / 2π, Hz."""
        return self.omega / (2 * np.pi)


def eigenmodes(beam: Beam, n_modes: int) -> Modes:
    """The lowest eigenmodes (shift-invert Lanczos on the sparse K, M; dense for small
    models), reproducible from call to call.

    Parameters
    ----------
    beam : Beam
    n_modes : int
        How many; at most the number of free dofs.

    Returns
    -------
    Modes
    """
    K = stiffness_matrix(beam)[beam.free][:, beam.free].tocsc()
    M = mass_matrix(beam)[beam.free][:, beam.free].tocsc()
    n_free = K.shape[0]
    n_modes = min(n_modes, n_free)
    if n_modes >= n_free - 1 or n_free < 200:
        lam, vec = scipy.linalg.eigh(K.toarray(), M.toarray(), subset_by_index=[0, n_modes - 1])
    else:
        # A fixed starting vector: ARPACK's default is random, which makes the modes (and all
        # that uses them) differ in the last digits from one call to the next.
        v0 = np.linspace(1.0, 2.0, n_free)
        lam, vec = scipy.sparse.linalg.eigsh(K, k=n_modes, M=M, sigma=0.0, which="LM", v0=v0)
        order = np.argsort(lam)
        lam, vec = lam[order], vec[:, order]
    # Normalise exactly against M (eigsh's normalisation is to within its tolerance).
    vec = vec / np.sqrt(np.einsum("ij,ij->j", vec, M @ vec))
    shapes = np.zeros((beam.n_dof, n_modes))
    shapes[beam.free] = vec
    # Sign convention: positive deflection-weighted sum, so shapes are reproducible.
    signs = np.sign(shapes[0::2].sum(axis=0) + 1e-300 * np.arange(1, n_modes + 1))
    signs[signs == 0] = 1.0
    return Modes(np.sqrt(np.maximum(lam, 0.0)), shapes * signs)
