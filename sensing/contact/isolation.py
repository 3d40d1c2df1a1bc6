"""Model-based contact isolation and force estimation from observer residuals.

A point force ``f`` [N] at arc length ``s`` [m] of segment ``j`` enters the dynamics as
``tau_ext = J_c(q)^T f`` with ``J_c = d point / d q`` ``(2, n)`` [m/rad] (columns beyond ``j`` are
zero).  Every candidate contact ``c = (j, s)`` on a grid (:func:`contact_candidates`: ``K`` points
per segment, ``s = L_j k / K``, ``k = 1..K``; ``s = 0`` is the previous segment's end) is tried.

Misfit and evidence
-------------------
Per sample, with the residual whitened in space (``y = L^-1 x``, ``Sigma = L L^T`` the free-motion
covariance) the best force at ``c`` leaves the misfit ``|y|^2 - |P_A y|^2``, ``A = L^-1 J_c^T``
``(n, 2)`` and ``P_A`` the projection on its columns (the Mahalanobis distance of the residual from
what a force at ``c`` can produce).  Summed over an event's samples, these misfits would count the
same noise many times: the residual is low-passed.  They are therefore taken of the
*innovations* ``e_k = x_k - sum_i phi_i x_{k-i}`` of the noise model's AR filter
(:class:`~sensing.contact.noise.ResidualNoise`), whose samples are nearly independent with covariance
``s_e Sigma``; the filter is the same for every component, so for a contact whose point moves
little over the filter's few samples ``e_k`` is again of the form ``J_c^T f'`` plus white noise.
The innovations are summed over blocks of ``B`` samples (``block_s``, default 0.1 s) with one free
force per block (a force changes little in 0.1 s; a free force per sample would leave the model so
flexible that the deeper segments' small torques could never outweigh it):

    ``D_c = sum_b (|y_b|^2 - |P_A y_b|^2)``,  ``y_b = L^-1 (sum_{k in b} e_k) / sqrt(B s_e)``,

``-2 log`` likelihood (up to a constant) of contact ``c``.  Candidates are compared by
``S_c = D_c + 2 r_c N_b`` (Akaike; ``r_c`` = 2 force components, 1 on the first segment, whose
Jacobian has rank 1, ``N_b`` blocks): the segment is that of the best ``S``;
the *runner-up* is the best candidate on another segment and the *margin* ``S_runner - S_best``
(``2 log`` of the likelihood ratio), divided by the dispersion ``max(1, D_best / ((n - r) N_b))``
where the best contact leaves more misfit than the noise explains (quasi-likelihood: model error or
a force that changes within a block must not pass for evidence).  A margin below ``decision_margin`` (default 3: a ratio of
about 4.5, after the dispersion; chosen on 10 random set-ups of ``benchmarks/contact.py``, the
lowest margin whose decided events were right >= 90 %, and checked on other seeds) is reported as **undecidable**: the data cannot tell the two segments apart (a contact
near the joint of two segments, or too weak a component on the deeper one).  The arc range lists
the arcs of the chosen segment within the same margin.

Two contacts
------------
The best pair of candidates (four force components per sample) is fitted too; when the best single
contact leaves a misfit beyond its noise (``D_best`` more than 3 standard deviations above its
chi-square expectation ``(n - r) N_b``) and the pair lowers ``S`` by ``pair_margin`` (default 20) or
more, in units of the pair's own dispersion (a pair that only spreads model error over four force
components gains little once divided by it), the event is flagged as two simultaneous contacts and
both points and forces are reported.

Force
-----
At the chosen point, ``f_k`` is the weighted least-squares force of ``x_k`` (not the innovations:
the force itself, low-passed as the residual is) with the singular values of ``A`` below ``rcond``
x the largest dropped: the force along a direction the curvatures barely feel (a push along the
backbone) is not observable and is reported as 0.  The observable directions (right singular
vectors of ``A``, base frame) and the per-sample standard deviation along each (``1 / s_i`` [N])
come with the estimate; ``cond(J_c)`` is the plain geometric conditioning.

The compiled helpers (:func:`chain_terms`, :func:`point_jacobian`, :func:`whiten_columns`,
:func:`fit_force`) are shared with the online detector (:mod:`sensing.contact.online`); the tests
check them against :meth:`sysid.model.planar.PlanarPCC.jacobian`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from sysid.checks import as_array
from sysid.errors import ParameterError, ShapeError
from sysid.model.params import ArmParams
from sysid.simulate import kernels as kern

__all__ = [
    "contact_candidates",
    "candidate_ranks",
    "candidate_jacobians",
    "chain_terms",
    "point_jacobian",
    "whiten_columns",
    "forward_solve",
    "fit_force",
    "Isolation",
    "isolate",
    "block_sums",
    "ForceTrack",
    "force_track",
    "ARCS_PER_SEGMENT",
    "DECISION_MARGIN",
    "PAIR_MARGIN",
    "RCOND",
]

ARCS_PER_SEGMENT = 8
"""Default candidate points per segment."""

DECISION_MARGIN = 3.0
"""Default ``2 log`` likelihood ratio below which two segments count as undecidable."""

PAIR_MARGIN = 20.0
"""Default gain in ``S`` a second contact must bring to be reported."""

RCOND = 0.05
"""Default relative singular-value cut of the force estimate."""

_JIT = {"cache": True, "nogil": True}
_TINY = 1e-7  # relative singular value treated as zero in the misfits (rank deficiency, round-off)


# ============================================================================= candidates
def contact_candidates(params: ArmParams, arcs_per_segment: int = ARCS_PER_SEGMENT) -> np.ndarray:
    """The candidate grid ``(G, 2)``: rows ``(segment (0-based), s [m])``, ``s = L_j k / K``, ``k = 1..K``."""
    if not (isinstance(arcs_per_segment, int | np.integer) and 1 <= arcs_per_segment <= 64):
        raise ParameterError(f"arcs_per_segment: expected 1..64 points per segment, got {arcs_per_segment!r}")
    k = np.arange(1, int(arcs_per_segment) + 1) / float(arcs_per_segment)
    rows = [(j, float(length) * kk) for j, length in enumerate(params.lengths) for kk in k]
    return np.asarray(rows, dtype=np.float64)


def candidate_ranks(candidates: np.ndarray) -> np.ndarray:
    """Force components each candidate's Jacobian can resolve: 1 on the first segment, else 2."""
    return np.where(np.asarray(candidates)[:, 0] < 0.5, 1, 2).astype(np.int64)


# ============================================================================= compiled kinematics
@njit(**_JIT)
def chain_terms(q, lengths, wk) -> None:  # pragma: no cover - compiled
    """Per-sample chain terms into ``wk (>= 5, n)``.

    Rows: 0 ``theta_j`` (tangent angle at the end of segment ``j``), 1-2 the end point ``p_j``
    [m], 3-4 ``d e_j / d q_j`` (the chord ``e_j = L_j S(q_j/2) exp(i(theta_{j-1} + q_j/2))`` of
    segment ``j`` differentiated by its own curvature) [m/rad].
    """
    n = q.shape[0]
    th = 0.0
    px = 0.0
    py = 0.0
    for j in range(n):
        x = 0.5 * q[j]
        sx = math.sin(x)
        cx = math.cos(x)
        s0, s1, _ = kern.sinc3(x, sx, cx)
        length = lengths[j]
        phi = th + x
        cp = math.cos(phi)
        sp = math.sin(phi)
        # d/dq_j [L S(x) e^{i phi}] with x = q_j/2, phi = theta_{j-1} + x: L (S'/2 + i S/2) e^{i phi}
        ar = 0.5 * length * s1
        ai = 0.5 * length * s0
        wk[3, j] = ar * cp - ai * sp
        wk[4, j] = ar * sp + ai * cp
        px += length * s0 * cp
        py += length * s0 * sp
        th += q[j]
        wk[0, j] = th
        wk[1, j] = px
        wk[2, j] = py


@njit(**_JIT)
def point_jacobian(q, lengths, seg, s, wk, jac) -> tuple[float, float]:  # pragma: no cover - compiled
    """Backbone point of segment ``seg`` at arc length ``s`` and its Jacobian into ``jac (2, n)``.

    Needs :func:`chain_terms` of the same ``q`` in ``wk``.  Columns ``k < seg``:
    ``d e_k/d q_k + i (point - p_k)`` (segment ``k`` bends and turns everything beyond it); column
    ``seg``: ``s beta (S'(x) + i S(x)) exp(i(theta_{seg-1} + x))``, ``beta = s / (2 L)``,
    ``x = q_seg beta``; zeros beyond (:func:`sysid.model.kinematics.backbone_terms`).
    """
    n = q.shape[0]
    length = lengths[seg]
    beta = s / (2.0 * length)
    x = q[seg] * beta
    sx = math.sin(x)
    cx = math.cos(x)
    s0, s1, _ = kern.sinc3(x, sx, cx)
    th0 = wk[0, seg - 1] if seg > 0 else 0.0
    x0 = wk[1, seg - 1] if seg > 0 else 0.0
    y0 = wk[2, seg - 1] if seg > 0 else 0.0
    phi = th0 + x
    cp = math.cos(phi)
    sp = math.sin(phi)
    pxv = x0 + s * s0 * cp
    pyv = y0 + s * s0 * sp
    for k in range(n):
        if k < seg:
            jac[0, k] = wk[3, k] - (pyv - wk[2, k])
            jac[1, k] = wk[4, k] + (pxv - wk[1, k])
        elif k == seg:
            g = s * beta
            jac[0, k] = g * (s1 * cp - s0 * sp)
            jac[1, k] = g * (s1 * sp + s0 * cp)
        else:
            jac[0, k] = 0.0
            jac[1, k] = 0.0
    return pxv, pyv


@njit(**_JIT)
def forward_solve(chol, x, out) -> None:  # pragma: no cover - compiled
    """``out = chol^-1 x`` for a lower-triangular ``chol (n, n)``."""
    n = x.shape[0]
    for i in range(n):
        acc = x[i]
        for k in range(i):
            acc -= chol[i, k] * out[k]
        out[i] = acc / chol[i, i]


@njit(**_JIT)
def whiten_columns(chol, jac, a) -> None:  # pragma: no cover - compiled
    """``a (n, 2) = chol^-1 jac^T`` for ``jac (2, n)``."""
    n = jac.shape[1]
    for c in range(2):
        for i in range(n):
            acc = jac[c, i]
            for k in range(i):
                acc -= chol[i, k] * a[k, c]
            a[i, c] = acc / chol[i, i]


@njit(**_JIT)
def fit_force(a, y, rcond, f, ev) -> float:  # pragma: no cover - compiled
    """Least-squares fit ``y ~ a f`` for ``a (n, 2)``; returns the misfit ``|y|^2 - |P_a y|^2``.

    The misfit uses every direction above ``1e-12`` of the largest singular value (rank
    deficiency: the first segment); the force ``f (2,)`` only those above ``rcond`` (the rest is
    set to zero).  ``ev (6,)`` receives ``s_1, s_2`` (singular values of ``a``) and the right
    singular vectors ``v_1, v_2`` (columns, base frame).
    """
    n = y.shape[0]
    m00 = 0.0
    m01 = 0.0
    m11 = 0.0
    b0 = 0.0
    b1 = 0.0
    yy = 0.0
    for i in range(n):
        m00 += a[i, 0] * a[i, 0]
        m01 += a[i, 0] * a[i, 1]
        m11 += a[i, 1] * a[i, 1]
        b0 += a[i, 0] * y[i]
        b1 += a[i, 1] * y[i]
        yy += y[i] * y[i]
    # eigen-decomposition of the 2 x 2 normal matrix [[m00, m01], [m01, m11]]
    tr = 0.5 * (m00 + m11)
    df = 0.5 * (m00 - m11)
    rad = math.sqrt(df * df + m01 * m01)
    l1 = tr + rad
    l2 = max(tr - rad, 0.0)
    if rad > 0.0:
        ang = 0.5 * math.atan2(2.0 * m01, m00 - m11)
    else:
        ang = 0.0
    v1x = math.cos(ang)
    v1y = math.sin(ang)
    v2x = -v1y
    v2y = v1x
    ev[0] = math.sqrt(l1)
    ev[1] = math.sqrt(l2)
    ev[2] = v1x
    ev[3] = v1y
    ev[4] = v2x
    ev[5] = v2y
    f[0] = 0.0
    f[1] = 0.0
    if l1 <= 0.0:
        return yy
    c1 = v1x * b0 + v1y * b1
    c2 = v2x * b0 + v2y * b1
    proj = c1 * c1 / l1
    f[0] = c1 / l1 * v1x
    f[1] = c1 / l1 * v1y
    if l2 > _TINY * _TINY * l1:
        proj += c2 * c2 / l2
        if l2 >= rcond * rcond * l1:
            f[0] += c2 / l2 * v2x
            f[1] += c2 / l2 * v2y
    return max(yy - proj, 0.0)


@njit(**_JIT)
def _jacobians_batch(q, lengths, cands, out) -> None:  # pragma: no cover - compiled
    n = q.shape[1]
    wk = np.zeros((5, n))
    jac = np.zeros((2, n))
    for k in range(q.shape[0]):
        chain_terms(q[k], lengths, wk)
        for c in range(cands.shape[0]):
            point_jacobian(q[k], lengths, int(cands[c, 0]), cands[c, 1], wk, jac)
            out[k, c] = jac


@njit(**_JIT)
def _misfits_batch(q, y, lengths, cands, chol, out) -> None:  # pragma: no cover - compiled
    """Summed misfits ``out (G,)`` of whitened innovations ``y (N, n)`` (already ``chol^-1 e``)."""
    n = q.shape[1]
    wk = np.zeros((5, n))
    jac = np.zeros((2, n))
    a = np.zeros((n, 2))
    f = np.zeros(2)
    ev = np.zeros(6)
    for c in range(cands.shape[0]):
        out[c] = 0.0
    for k in range(q.shape[0]):
        chain_terms(q[k], lengths, wk)
        for c in range(cands.shape[0]):
            point_jacobian(q[k], lengths, int(cands[c, 0]), cands[c, 1], wk, jac)
            whiten_columns(chol, jac, a)
            out[c] += fit_force(a, y[k], 0.0, f, ev)


@njit(**_JIT)
def _project_out(basis, nb, v, tol) -> int:  # pragma: no cover - compiled
    """Gram-Schmidt: remove from ``v`` its components on ``basis[:, :nb]``; append it if it keeps norm."""
    n = v.shape[0]
    for _ in range(2):  # twice: re-orthogonalisation keeps the basis orthonormal to round-off
        for b in range(nb):
            d = 0.0
            for i in range(n):
                d += basis[i, b] * v[i]
            for i in range(n):
                v[i] -= d * basis[i, b]
    nrm = 0.0
    for i in range(n):
        nrm += v[i] * v[i]
    nrm = math.sqrt(nrm)
    if nrm <= tol or nb >= n:
        return nb
    for i in range(n):
        basis[i, nb] = v[i] / nrm
    return nb + 1


@njit(**_JIT)
def _pair_misfits_batch(q, y, lengths, cands, chol, pairs, out) -> None:  # pragma: no cover - compiled
    """Summed misfits ``out (P,)`` of the pairs ``pairs (P, 2)`` of candidates (four force components)."""
    n = q.shape[1]
    g = cands.shape[0]
    wk = np.zeros((5, n))
    jac = np.zeros((2, n))
    a_all = np.zeros((g, n, 2))
    basis = np.zeros((n, 4))
    v = np.zeros(n)
    for p in range(pairs.shape[0]):
        out[p] = 0.0
    for k in range(q.shape[0]):
        chain_terms(q[k], lengths, wk)
        for c in range(g):
            point_jacobian(q[k], lengths, int(cands[c, 0]), cands[c, 1], wk, jac)
            whiten_columns(chol, jac, a_all[c])
        yy = 0.0
        for i in range(n):
            yy += y[k, i] * y[k, i]
        for p in range(pairs.shape[0]):
            nb = 0
            scale = 0.0
            for w in range(2):
                c = pairs[p, w]
                for col in range(2):
                    for i in range(n):
                        scale = max(scale, abs(a_all[c, i, col]))
            for w in range(2):
                c = pairs[p, w]
                for col in range(2):
                    for i in range(n):
                        v[i] = a_all[c, i, col]
                    nb = _project_out(basis, nb, v, 1e-7 * max(scale, 1e-300))
            proj = 0.0
            for b in range(nb):
                d = 0.0
                for i in range(n):
                    d += basis[i, b] * y[k, i]
                proj += d * d
            out[p] += max(yy - proj, 0.0)


def candidate_jacobians(params: ArmParams, q: Any, candidates: Any) -> np.ndarray:
    """Jacobians of every candidate point, ``(N, G, 2, n)`` [m/rad], for ``q (N, n)`` [rad] (compiled)."""
    n = params.n_segments
    q = np.ascontiguousarray(as_array("q", q, (None, n)), dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    cands = np.ascontiguousarray(candidates, dtype=np.float64)
    out = np.zeros((q.shape[0], cands.shape[0], 2, n))
    _jacobians_batch(q, np.ascontiguousarray(params.lengths, dtype=np.float64), cands, out)
    return out


# ============================================================================= isolation
@dataclass(frozen=True, eq=False)
class Isolation:
    """Where a contact acts, from one event's samples (module notes).

    Attributes
    ----------
    best : int
        Index of the best candidate (row of ``candidates``).
    runner_up : int
        Best candidate on another segment (-1 for a one-segment arm).
    margin : float
        ``S_runner_up - S_best`` (``2 log`` likelihood ratio; ``inf`` without a runner-up).
    decided : bool
        ``margin >= decision_margin``.
    arc_range_m : (float, float)
        Arcs of the chosen segment within ``decision_margin`` of the best [m].
    pair : (int, int) or None
        The best pair when it beats the best single contact by ``pair_margin``.
    pair_gain : float
        ``S_best - S_pair`` of the best pair.
    scores : (G,)
        ``S_c`` of every candidate.
    misfit_per_dof : float
        ``D_best / ((n - r) N)``: about 1 when one contact explains the residual to its noise.
    n_samples : int
        Samples used.
    """

    best: int
    runner_up: int
    margin: float
    decided: bool
    arc_range_m: tuple[float, float]
    pair: tuple[int, int] | None
    pair_gain: float
    scores: np.ndarray
    misfit_per_dof: float
    n_samples: int


def block_sums(q: np.ndarray, e: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sums of ``e (N, n)`` over consecutive blocks of ``block`` samples (the last may be shorter),
    with ``q`` at each block's last sample and the block lengths: ``(q_b, e_b, length_b)``."""
    n_s = e.shape[0]
    starts = np.arange(0, n_s, max(1, int(block)))
    ends = np.minimum(starts + max(1, int(block)), n_s)
    eb = np.add.reduceat(e, starts, axis=0)
    return q[ends - 1], eb, (ends - starts).astype(np.float64)


def isolate(
    params: ArmParams,
    q: Any,
    innovations: Any,
    chol: Any,
    innovation_ratio: float,
    candidates: Any,
    *,
    block: int = 1,
    decision_margin: float = DECISION_MARGIN,
    pair_margin: float = PAIR_MARGIN,
    pair_top: int = 6,
) -> Isolation:
    """Isolate one event's contact from its samples.

    Parameters
    ----------
    params
        The arm (segment lengths).
    q : (N, n) [rad]
        Configuration at the event's samples.
    innovations : (N, n) [N m]
        The residual's innovations ``e_k`` (offset removed, AR-filtered; module notes).
    chol : (n, n)
        Lower Cholesky factor of the free-motion covariance ``Sigma`` [N m].
    innovation_ratio
        ``s_e``: innovation covariance / ``Sigma``.
    candidates : (G, 2)
        :func:`contact_candidates`.
    decision_margin, pair_margin
        See the module notes.
    block
        Innovations are summed over blocks of this many samples, one free force per block
        (module notes).
    pair_top
        Pairs are formed from the best ``pair_top`` single candidates with every other one.

    Returns
    -------
    Isolation
    """
    n = params.n_segments
    q = np.ascontiguousarray(q, dtype=np.float64)
    e = np.ascontiguousarray(innovations, dtype=np.float64)
    cands = np.ascontiguousarray(candidates, dtype=np.float64)
    chol = np.ascontiguousarray(chol, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != n or e.shape != q.shape or q.shape[0] == 0:
        raise ShapeError(f"isolate: q and innovations must be (N >= 1, {n}) alike, got {q.shape}, {e.shape}")
    n_samples = q.shape[0]
    q, e, blen = block_sums(q, e, block)
    q = np.ascontiguousarray(q)
    n_s = q.shape[0]  # blocks: one free force each
    y = (np.linalg.solve(chol, e.T) / np.sqrt(blen)).T.copy()  # each block sum has covariance len s_e Sigma
    lengths = np.ascontiguousarray(params.lengths, dtype=np.float64)
    d = np.zeros(cands.shape[0])
    _misfits_batch(q, y, lengths, cands, chol, d)
    d /= innovation_ratio
    ranks = candidate_ranks(cands)
    scores = d + 2.0 * ranks * n_s
    best = int(np.argmin(scores))
    seg = cands[:, 0].astype(int)
    dof0 = max((n - ranks[best]) * n_s, 1)
    # quasi-likelihood: where the best contact leaves more misfit than the noise explains (model
    # error, a force changing within a block), the likelihood ratios shrink by that dispersion
    disp = max(1.0, float(d[best]) / dof0)
    other = seg != seg[best]
    runner = int(np.flatnonzero(other)[np.argmin(scores[other])]) if other.any() else -1
    margin = float(scores[runner] - scores[best]) / disp if runner >= 0 else math.inf
    on_seg = np.flatnonzero((seg == seg[best]) & (scores <= scores[best] + decision_margin * disp))
    arcs = cands[on_seg, 1]
    # the best pair of distinct points (neighbours on one segment are nearly the same contact)
    order = np.argsort(scores)[: max(1, int(pair_top))]
    pairs = []
    step = np.diff(cands[:, 1]).clip(min=0).max() if cands.shape[0] > 1 else 0.0
    for i in order:
        for j in range(cands.shape[0]):
            if j == i or (seg[j] == seg[i] and abs(cands[j, 1] - cands[i, 1]) <= 1.01 * step):
                continue
            pairs.append((min(int(i), j), max(int(i), j)))
    pair = None
    gain = -math.inf
    if pairs:
        pa = np.unique(np.asarray(pairs, dtype=np.int64), axis=0)
        dp = np.zeros(pa.shape[0])
        _pair_misfits_batch(q, y, lengths, cands, chol, pa, dp)
        sp = dp / innovation_ratio + 2.0 * np.minimum(ranks[pa[:, 0]] + ranks[pa[:, 1]], n) * n_s
        k = int(np.argmin(sp))
        dof_p = (n - min(int(ranks[pa[k, 0]] + ranks[pa[k, 1]]), n)) * n_s
        disp_p = max(1.0, float(dp[k]) / innovation_ratio / dof_p) if dof_p > 0 else disp
        gain = float(scores[best] - sp[k]) / disp_p
        # a second contact only where one contact leaves a misfit beyond its noise (3 sd of chi-square)
        # and the pair explains it (its own dispersion scales the gain)
        if gain >= pair_margin and d[best] > dof0 + 3.0 * math.sqrt(2.0 * dof0):
            pair = (int(pa[k, 0]), int(pa[k, 1]))
    dof = dof0
    return Isolation(best=best, runner_up=runner, margin=margin, decided=bool(margin >= decision_margin),
                     arc_range_m=(float(arcs.min()), float(arcs.max())), pair=pair, pair_gain=gain,
                     scores=scores, misfit_per_dof=float(d[best] / dof), n_samples=int(n_samples))


# ============================================================================= forces
@dataclass(frozen=True, eq=False)
class ForceTrack:
    """Force estimates at one contact point over an event's samples (module notes).

    Attributes
    ----------
    force : (N, 2) [N]
        Per sample, base frame (unobservable components 0).
    singular : (N, 2)
        Singular values of the whitened Jacobian ``A`` [1/N per sample noise].
    directions : (N, 2, 2)
        Right singular vectors (rows: first, second direction; base frame).
    observable : (N, 2) bool
        Whether each direction is kept (singular value >= ``rcond`` x the largest).
    condition : (N,)
        ``cond(J_c)`` (``inf`` where rank deficient).
    point : (N, 2) [m]
        The contact point, base frame.
    """

    force: np.ndarray
    singular: np.ndarray
    directions: np.ndarray
    observable: np.ndarray
    condition: np.ndarray
    point: np.ndarray


def force_track(params: ArmParams, q: Any, x: Any, chol: Any, segment: int, arc_length: float, *,
                rcond: float = RCOND) -> ForceTrack:
    """Weighted least-squares force at ``(segment, arc_length)`` for every sample.

    Parameters
    ----------
    params
        The arm.
    q : (N, n) [rad]
        Configuration.
    x : (N, n) [N m]
        Residual minus the free-motion offset.
    chol : (n, n)
        Lower Cholesky factor of the free-motion covariance.
    segment, arc_length
        The contact point (0-based segment, [m]).
    rcond
        Relative singular-value cut (module notes).

    Returns
    -------
    ForceTrack
    """
    from sysid.model.planar import PlanarPCC

    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    model = PlanarPCC(params)
    jac = model.jacobian(q, int(segment), float(arc_length))  # (N, 2, n)
    a = np.linalg.solve(np.asarray(chol, dtype=np.float64), np.swapaxes(jac, -1, -2))  # (N, n, 2)
    y = np.linalg.solve(np.asarray(chol, dtype=np.float64), x.T).T
    u, sv, vt = np.linalg.svd(a, full_matrices=False)
    keep = sv >= max(float(rcond), 1e-12) * sv[:, :1]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    coef = np.einsum("nik,ni->nk", u, y) * inv
    force = np.einsum("nkj,nk->nj", vt, coef)
    svj = np.linalg.svd(jac, compute_uv=False)
    tiny = svj[:, -1] <= 1e-12 * svj[:, 0]
    cond = np.where(tiny, np.inf, svj[:, 0] / np.where(tiny, 1.0, svj[:, -1]))
    return ForceTrack(force=force, singular=sv, directions=vt, observable=keep, condition=cond,
                      point=model.point(q, int(segment), float(arc_length)))
