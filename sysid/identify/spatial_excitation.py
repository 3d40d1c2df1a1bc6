"""Excitation of spatial arms for identification: a common-pressure record and predicted standard errors.

The elongation damping ``beta_e`` is the weakest entry of :func:`~sysid.identify.spatial_fit.identify_spatial_arm`
on records of single-chamber steps, bending directions and random pressures: a segment's elongation
modes (7-18 Hz on a SoPrA-like trunk) lie above the chambers' double pole (~50 ms), so they ring
little, and a chamber's pressure mostly bends the segment.  A segment's *common* pressure (all its
chambers together) drives ``dL`` alone with three times a chamber's force.
:func:`common_pressure_squares` gives such a record: square waves between 0 and ``pmax`` on every
segment's chambers together, each segment with its own hold so that the segments drift in and out
of phase (a fixed phase would leave their elongations collinear).

:func:`predicted_standard_errors` says before recording how well a set of records determines each
fitted entry at a given arm: the Cramer-Rao bound of the output error, ``(J^T W J)^-1`` with ``J``
the forward-difference Jacobian of the simulated ``q`` in the fit's coordinates (log stiffness,
damping, gains, time constants: the standard errors are relative) and ``W`` the inverse noise
variance per coordinate, summed over the records (Fisher information adds over independent
records).  It is the covariance the output error reaches with white Gaussian mocap noise and the
right model; the fit's HAC sandwich intervals estimate the same from the residuals.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sysid.errors import NotIdentifiableError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.identify.spatial_output import SpatialLayout, SpatialOutputError, check_loads
from sysid.model.spatial_params import SpatialArmParams
from sysid.simulate.spatial import KnownLoad

__all__ = ["common_pressure_squares", "predicted_standard_errors"]


def common_pressure_squares(params: SpatialArmParams, t: Any, pmax: float, *, tip_hold: float = 0.1,
                            hold_step: float = 0.05) -> np.ndarray:
    """Commands of a common-pressure record: every segment's chambers together, square waves.

    Segment ``i`` (0 at the base, ``n - 1`` at the tip) holds ``0`` and ``pmax`` alternately for
    ``tip_hold + hold_step (n - 1 - i)`` s each, starting at 0 at ``t = 0``.  The defaults (100 ms at
    the tip, 50 ms longer per segment towards the base) ring a SoPrA-like trunk's elongation modes
    through the chambers' lag: added to ``benchmarks/fit_spatial.py``'s fitting records (single
    chamber steps, bending directions, random pressures) they brought the predicted standard error
    of the tip segment's elongation damping from 11 % to 2.5 % (its first seed-0 2-segment arm)
    and from 5.1 % to 1.2 % (the seed-1 3-segment arm); the same record with 0.4-s holds gave
    4.7 % and 2.2 %.

    Parameters
    ----------
    params
        The arm (chamber actuation: ``params.actuation.segment`` groups the command columns).
    t : (N,) [s]
        Sample times.
    pmax
        The high level [command unit, e.g. bar].
    tip_hold, hold_step
        The tip segment's hold and the lengthening per segment towards the base [s].

    Returns
    -------
    (N, m)
        Commands, one column per actuator in the arm's order.
    """
    if params.actuation.kind != "chamber":
        raise ParameterError(f"common_pressure_squares: a common pressure needs chamber actuation, the arm has "
                             f"{params.actuation.kind!r}")
    if not (np.isfinite(pmax) and pmax > 0):
        raise ParameterError(f"pmax: expected a positive pressure [command unit], got {pmax!r}")
    if not (np.isfinite(tip_hold) and tip_hold > 0 and np.isfinite(hold_step) and hold_step >= 0):
        raise ParameterError(f"tip_hold, hold_step: expected > 0 and >= 0 [s], got {tip_hold!r}, {hold_step!r}")
    tt = np.asarray(t, dtype=np.float64)
    if tt.ndim != 1:
        raise ShapeError(f"t: expected (N,) sample times [s], got shape {tt.shape}")
    n = params.n_segments
    hold = tip_hold + hold_step * (n - 1 - np.arange(n))
    # 1e-9: a sample on a switching time (up to round-off) takes the new level
    level = pmax * (np.floor(tt[:, None] / hold[None, :] + 1e-9).astype(int) % 2)
    return level[:, np.asarray(params.actuation.segment) - 1].astype(np.float64)


def predicted_standard_errors(params: SpatialArmParams, experiments: Sequence[Experiment], *,
                              noise_std: Any = None, gamma_mode: str = "chamber",
                              loads: Sequence[Sequence[KnownLoad]] | None = None, rtol: float = 1e-5,
                              diff_step: float = 1e-3, workers: int | None = None) -> dict[str, float]:
    """Cramer-Rao standard errors of the output-error fit's entries at ``params`` for these records.

    Only the records' ``t`` and ``u`` are used (and their noise, see ``noise_std``): planned records
    may carry any ``q`` of the right shape.  Each record is simulated from rest under its first
    command (as the fit does) at ``params`` and at one forward step per coordinate.

    Parameters
    ----------
    params
        The arm at which the bound is taken (e.g. a prior, or the truth in a benchmark).
    experiments
        The records.
    noise_std : (3n,) [m], optional
        Mocap noise standard deviation per coordinate (``dx, dy, dL`` per segment); default: each
        record's ``source["measurement_var"]``.
    gamma_mode
        The fit's time-constant layout (``"chamber"``, ``"segment"`` or ``"shared"``).
    loads
        Known loads per record (default none).
    rtol
        Simulation tolerance (absolute ``1e-2 rtol`` [m]).
    diff_step
        Forward-difference step in the log coordinates.
    workers
        Simulation threads (None: the CPU count).

    Returns
    -------
    dict
        Entry name (as :attr:`SpatialFitResult.free`, without a dead time) -> standard error of
        its log, i.e. relative (0.02 = 2 %).

    Raises
    ------
    ParameterError
        No noise given and a record without ``source["measurement_var"]``, or a non-positive noise.
    NotIdentifiableError
        The records leave a combination of the entries undetermined (singular information).
    """
    exps = list(experiments)
    nq = params.n_q
    if not exps:
        raise ParameterError("experiments: none given; pass the planned records (t, u)")
    if noise_std is not None:
        sd = np.broadcast_to(np.asarray(noise_std, dtype=np.float64), (nq,))
        sds = [sd] * len(exps)
    else:
        sds = []
        for e in exps:
            v = e.source.get("measurement_var")
            if v is None:
                raise ParameterError(f"experiment {e.name!r}: no source['measurement_var']; pass noise_std "
                                     "(the mocap noise std per coordinate [m])")
            sds.append(np.sqrt(np.broadcast_to(np.asarray(v, dtype=np.float64), (nq,))))
    for s in sds:
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ParameterError(f"noise_std: expected ({nq},) positive noise std per coordinate [m]")
    lds = check_loads(loads, len(exps), params) if loads is not None else [[] for _ in exps]
    layout = SpatialLayout.for_settings(params, gamma_mode, fit_dead_time=False,
                                        gamma_bounds=(1e-6, 1e6), dead_time_bounds=(0.0, 0.0))
    x = layout.pack(params)
    info = np.zeros((x.size, x.size))
    for e, s, ld in zip(exps, sds, lds):
        if e.q.shape[1] != nq or e.u.shape[1] != params.n_actuators:
            raise ShapeError(f"experiment {e.name!r}: expected q (N, {nq}) and u (N, {params.n_actuators})")
        oe = SpatialOutputError(layout, [e], [ld], rtol=rtol, atol=1e-2 * rtol, workers=workers,
                                diff_step=diff_step, weights=1.0 / s)
        _, jac = oe.residual_and_jacobian(x)
        info += jac.T @ jac
    scale = np.sqrt(np.diag(info))
    if np.any(scale <= 0):
        bad = [layout.names[k] for k in np.flatnonzero(scale <= 0)]
        raise NotIdentifiableError(f"these records do not move q with {', '.join(bad)}; excite them")
    norm = info / np.outer(scale, scale)
    if np.linalg.cond(norm) > 1e12:
        raise NotIdentifiableError("these records leave a combination of the entries undetermined (singular "
                                   "information); add records that excite every chamber")
    cov = np.linalg.inv(norm) / np.outer(scale, scale)
    return {nm: float(np.sqrt(max(cov[k, k], 0.0))) for k, nm in enumerate(layout.names)}
