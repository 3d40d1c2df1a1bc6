"""Contact observer speed: one online update, and a whole recording offline, against numpy.

The arm is 001's five-segment arm; the input a simulated 1 kHz run with random step commands at
66.7 Hz (:func:`sysid.simulate.integrator.random_steps`).

* online: :meth:`sensing.contact.observer.MomentumObserver.step` per sample (commands pushed as they
  come: the actuator filter, the model terms and the residual update), in microseconds per
  update (target <= 50 us); baseline in the same process: the per-sample numpy evaluation of the
  same terms with :class:`sysid.model.planar.PlanarPCC` (``inertia``, ``coriolis``, ``gravity``,
  ``actuation``, one call each per sample), i.e. what a numpy online step would cost before
  any filtering or bookkeeping;
* offline: :meth:`~sensing.contact.observer.MomentumObserver.run` over the whole run (efforts through
  :func:`sysid.identify.actuator.filter_commands`), in samples per second; baseline: the batch numpy
  evaluation of the same terms over the whole run (vectorised ``PlanarPCC`` calls).

Prints figures and ratios; asserts nothing.  Run: ``python benchmarks/observer.py [--seconds 60]``.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from sensing.contact.observer import MomentumObserver
from sysid.model.params import arm_001
from sysid.model.planar import PlanarPCC
from sysid.simulate.integrator import random_steps, simulate


def numpy_terms(model: PlanarPCC, q: np.ndarray, qd: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``p = B qd`` and ``beta = tau + C^T qd - G - K q - D qd`` with the numpy model."""
    b = model.inertia(q)
    c = model.coriolis(q, qd)
    p = np.einsum("...ij,...j->...i", b, qd)
    beta = (model.actuation(q, e) + np.einsum("...ji,...j->...i", c, qd) - model.gravity(q)
            - model.stiffness_torque(q) - model.damping_torque(qd))
    return p, beta


def _online(obs: MomentumObserver, sim, t_u: np.ndarray, u: np.ndarray) -> float:
    obs.reset(sim.t[0], sim.q[0], sim.qd[0], u0=u[0])
    iu = 1
    t, q, qd = sim.t, sim.q, sim.qd
    t0 = time.perf_counter()
    for k in range(1, t.size):
        while iu < t_u.size and t_u[iu] <= t[k]:
            obs.push_command(t_u[iu], u[iu])
            iu += 1
        obs.step(t[k], q[k], qd[k])
    return (time.perf_counter() - t0) / (t.size - 1)


def _numpy_per_sample(model: PlanarPCC, sim, n: int) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        numpy_terms(model, sim.q[k], sim.qd[k], sim.effort[k])
    return (time.perf_counter() - t0) / n


def _best(fn, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        gc.collect()
        out.append(fn())
    return min(out)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the simulated run [s]")
    ap.add_argument("--repeat", type=int, default=3, help="timing repetitions (best is reported)")
    args = ap.parse_args(argv)
    params = arm_001()
    t_u, u = random_steps(args.seconds, 66.7, 0.5, -700, 700, 5, seed=1)
    sim = simulate(params, t_u, u, output_rate_hz=1000.0)
    n = sim.t.size
    obs = MomentumObserver(params, gain=30.0)
    model = PlanarPCC(params)
    # warm-up: compile (or load) the kernels and the numpy paths
    obs.run(sim.t[:100], sim.q[:100], sim.qd[:100], t_u, u)
    _online(obs, type(sim)(**{**sim.__dict__, "t": sim.t[:50], "q": sim.q[:50], "qd": sim.qd[:50]}), t_u, u)
    numpy_terms(model, sim.q[0], sim.qd[0], sim.effort[0])

    n_np = min(n, 5000)
    us_step = 1e6 * _best(lambda: _online(obs, sim, t_u, u), args.repeat)
    us_np = 1e6 * _best(lambda: _numpy_per_sample(model, sim, n_np), args.repeat)

    def offline() -> float:
        t0 = time.perf_counter()
        obs.run(sim.t, sim.q, sim.qd, t_u, u)
        return time.perf_counter() - t0

    def numpy_batch() -> float:
        t0 = time.perf_counter()
        numpy_terms(model, sim.q, sim.qd, sim.effort)
        return time.perf_counter() - t0

    t_off = _best(offline, args.repeat)
    t_np = _best(numpy_batch, args.repeat)
    print(f"arm 001 (5 segments), {args.seconds:g} s at 1 kHz = {n} samples, commands at 66.7 Hz")
    print(f"online  MomentumObserver.step          : {us_step:8.2f} us/update  (target <= 50 us)")
    print(f"baseline numpy PlanarPCC terms/sample  : {us_np:8.2f} us/sample  (terms only)")
    print(f"  ratio step / numpy per sample        : {us_step / us_np:8.3f}")
    print(f"offline MomentumObserver.run           : {n / t_off:12,.0f} samples/s  ({t_off * 1e3:.1f} ms)")
    print(f"baseline numpy PlanarPCC terms (batch) : {n / t_np:12,.0f} samples/s  ({t_np * 1e3:.1f} ms, terms only)")
    print(f"  ratio run / numpy batch (time)       : {t_off / t_np:8.3f}")
    return {"online_us": us_step, "numpy_us": us_np, "offline_samples_per_s": n / t_off,
            "numpy_batch_samples_per_s": n / t_np}


if __name__ == "__main__":
    main()
