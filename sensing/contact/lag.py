"""The causal state estimate's lag, predicted by the identified model and taken out of the residual.

In free motion with the right parameters the momentum residual of the exact state is zero; what
is left is what the state estimate gets wrong.  Most of that is measurement noise (the calibrated
``Sigma`` of :mod:`sensing.contact.noise`), but the causal Kalman filter of
:mod:`sensing.mocap.estimate` (a white-jerk model per coordinate, blind to the commands) also lags
behind every command step: for some 0.1 s after a step the estimate's ``q`` and ``q'`` trail the
arm, and the residual, through ``K q`` and the differenced momentum, shows a coherent excursion of
a few noise standard deviations on every segment, the brief marginal alarms of fast motion.

That error is (nearly) deterministic: the filter is linear with fixed settings, so its error on a
trajectory is the filter's response to that trajectory's shape.  The arm's response to the known
commands is predicted by the identified model (an open-loop simulation from the stretch's first
state), the same causal filter (same measurement and process variances, same sample times) is run
on the predicted configuration, and the residual of that filtered prediction is the lag artefact
``r_lag(t)``: the residual the observer would show in free motion with a perfect model and no
noise.  :func:`lag_artefact` computes it; the detector then works on ``r - r_lag``.  Every step is
causal (simulation, filter and observer use the past only), so an online observer can run it beside
itself (one model step per sample).  During a contact the real arm leaves the predicted path; the
artefact is then that of the free motion the commands would have given, which, at a few noise
standard deviations and only around command steps, shifts a contact's residual by that much.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sysid.errors import ParameterError
from sysid.model.params import ArmParams

__all__ = ["lag_artefact"]


def lag_artefact(params: ArmParams, t: Any, t_u: Any, u: Any, q0: Any, qd0: Any, *, gain: Any,
                 measurement_var: Any, process_var: Any, observer: str = "momentum",
                 model: str = "white_jerk") -> np.ndarray:
    """The residual the causal state estimate's lag leaves in free motion, ``(N, n)`` [N m].

    Parameters
    ----------
    params
        The identified arm (simulated open loop, and the observer's model).
    t : (N,) [s]
        The stretch's sample times (``t[0]``: the observer's start).
    t_u : (M,) [s], u : (M, m) [command unit]
        Commands on the same clock (held before the first).
    q0, qd0 : (n,) [rad], [rad/s]
        State at ``t[0]`` (the estimate's; the arm at rest: ``qd0 = 0``).
    gain
        Observer gain ``K_O`` [1/s].
    measurement_var, process_var : (n,)
        The causal Kalman filter's settings of the stretch (:mod:`sensing.mocap.estimate`; an
        :class:`~sensing.mocap.estimate.Experiment`'s ``source``).
    observer
        ``"momentum"`` or ``"quasi-static"``.
    model
        The filter's process model.

    Returns
    -------
    (N, n)
        ``r_lag``: the observer residual of the filtered model prediction (the prediction's own
        residual, integration error, is ~1e-5 of it).
    """
    from sensing.contact.observer import MomentumObserver, QuasiStaticObserver
    from sensing.mocap.estimate import kalman_states
    from sysid.simulate.integrator import simulate

    if observer not in ("momentum", "quasi-static"):
        raise ParameterError(f"lag artefact: observer 'momentum' or 'quasi-static' expected, got {observer!r}")
    t = np.ascontiguousarray(np.ravel(np.asarray(t, dtype=np.float64)))
    t_u = np.ravel(np.asarray(t_u, dtype=np.float64))
    u = np.asarray(u, dtype=np.float64).reshape(t_u.size, -1)
    # commands from the stretch's start: the value held at t[0], then the later changes
    k0 = max(int(np.searchsorted(t_u, t[0], side="right")) - 1, 0)
    later = t_u > t[0]
    tu_s = np.concatenate([[t[0]], t_u[later]])
    u_s = np.concatenate([u[k0:k0 + 1], u[later]], axis=0)
    # the actuators' filter state at t[0]: settled at the held command (the observer assumes the same)
    filter0 = np.repeat(u_s[0][:, None], 2, axis=1)
    sim = simulate(params, tu_s, u_s, float(t[-1]), t_out=t, q0=np.asarray(q0, dtype=np.float64),
                   qd0=np.asarray(qd0, dtype=np.float64), filter0=filter0, derived=False)
    est = kalman_states(t, sim.q, smooth=False, model=model,  # type: ignore[arg-type]
                        measurement_var=measurement_var, process_var=process_var)
    if observer == "momentum":
        return MomentumObserver(params, gain).run(t, est.q, est.qd, t_u, u).tau_ext
    return QuasiStaticObserver(params, gain).run(t, est.q, t_u, u).tau_ext
