"""A simulated contact experiment with known truth, recorded the way a lab records it.

:func:`wall_and_pulses` builds a scenario for a planar PCC arm: the arm is repeatedly driven into
a wall (penalty normal stiffness and damping, regularised Coulomb friction; :class:`sysid.simulate.contact.Wall`)
and, between the wall contacts, known point-force pulses act at segment ends
(:class:`sysid.simulate.contact.PointForcePulse`) while the arm moves under random step commands.
:func:`simulate_scenario` runs it with :func:`sysid.simulate.integrator.simulate` and extracts the true
contact events; :func:`scenario_recording` turns the run into a lab-like
:class:`~sensing.io.recording.Recording` (motion-capture poses with noise from
:func:`sensing.mocap.synthetic.mocap_recording`, the commands as logged) with the ground truth as extra
channels; :func:`write_scenario` writes it as MCAP and CSV with a manifest and the true events.

Ground-truth channels (all on the truth clock, ``truth_rate_hz``):

=================================  =======  ==========================================
channel                            unit     content
=================================  =======  ==========================================
``/truth/q``, ``/truth/qd``        rad      curvatures and their rates
``/truth/tau_ext``                 N m      generalised external torque ``sum J^T f``
``/truth/contact/<k>/force``       N        force of contact ``k`` (fx, fy), base frame
``/truth/contact/<k>/point``       m        position of contact point ``k`` (x, y)
=================================  =======  ==========================================

Contacts are numbered in the order of ``ScenarioRun.sim.contact_labels``: the pulses first, then
the wall's contact point.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Recording
from sysid.errors import DataError, ParameterError
from sysid.fileio import atomic_dir
from sysid.model.params import ArmParams
from sysid.simulate.contact import PointForcePulse, Wall

__all__ = [
    "ContactScenario",
    "TrueContact",
    "ScenarioRun",
    "wall_and_pulses",
    "simulate_scenario",
    "true_contacts",
    "scenario_recording",
    "scenario_manifest",
    "write_scenario",
    "TRUTH_PREFIX",
]

TRUTH_PREFIX = "/truth"
"""Channel-name prefix of the ground truth in scenario recordings."""


@dataclass(frozen=True, eq=False)
class ContactScenario:
    """Everything a contact simulation needs.

    Attributes
    ----------
    params : ArmParams
        The (true) arm.
    t_u : (M,) [s], u : (M, m) [command unit]
        Commands, zero-order held.
    external : tuple
        Force models (:class:`~sysid.simulate.contact.PointForcePulse`, :class:`~sysid.simulate.contact.Wall`).
    duration_s : float [s]
    q0 : (n,) [rad]
        Initial configuration (at rest under ``u[0]``).
    name : str
    """

    params: ArmParams
    t_u: np.ndarray
    u: np.ndarray
    external: tuple[Any, ...]
    duration_s: float
    q0: np.ndarray
    name: str = "contact scenario"


@dataclass(frozen=True)
class TrueContact:
    """One true contact: a pulse, or one stretch of wall contact.

    Attributes
    ----------
    kind : str
        ``"pulse"`` or ``"wall"``.
    contact : int
        Contact column (see the module notes).
    segment : int
        0-based segment of the contact point (:meth:`to_dict` numbers it from 1).
    arc_length_m : float [m]
    start_s, end_s : float [s]
        First and last sample with a contact force.
    peak_time_s : float [s]
        Sample of the largest force.
    peak_force_N, mean_force_N : (float, float) [N]
        Force at that sample and mean over the contact, base frame.
    """

    kind: str
    contact: int
    segment: int
    arc_length_m: float
    start_s: float
    end_s: float
    peak_time_s: float
    peak_force_N: tuple[float, float]
    mean_force_N: tuple[float, float]

    @property
    def peak_force_norm_N(self) -> float:
        """``|peak_force_N|`` [N]."""
        return float(math.hypot(*self.peak_force_N))

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the segment numbered from 1, as everywhere a user reads it)."""
        d = asdict(self)
        d["segment"] = self.segment + 1
        d["peak_force_norm_N"] = self.peak_force_norm_N
        return d


@dataclass(frozen=True, eq=False)
class ScenarioRun:
    """A simulated scenario with its truth.

    Attributes
    ----------
    scenario : ContactScenario
    sim : sysid.simulate.integrator.SimResult
        The simulation (``tau_ext``, ``contact_force`` are the truth).
    points : (N, n_contacts, 2) [m]
        Position of every contact point.
    contacts : tuple of (kind, segment, arc length [m])
        What each contact column is.
    truth : tuple of TrueContact
        The true contact events, in time order.
    """

    scenario: ContactScenario
    sim: Any
    points: np.ndarray
    contacts: tuple[tuple[str, int, float], ...]
    truth: tuple[TrueContact, ...]


def _rest(params: ArmParams, u: np.ndarray) -> np.ndarray:
    from sysid.identify.output_error import rest_state

    return rest_state(params, u)


def wall_and_pulses(
    params: ArmParams,
    *,
    duration_s: float = 24.0,
    period_s: float = 4.0,
    free_s: float = 5.0,
    amplitude: float | Sequence[float] | None = None,
    command_rate_hz: float = 66.7,
    wall_fraction: float = 0.6,
    wall_stiffness: float = 300.0,
    wall_damping: float = 0.2,
    push_ramp_s: float = 0.3,
    wall_friction: float = 0.3,
    slip_velocity: float = 1e-3,
    pulse_segments: Sequence[int] | None = None,
    pulse_force: tuple[float, float] | None = None,
    pulse_s: float = 0.5,
    pulse_angle_deg: float = 5.0,
    seed: int = 0,
) -> ContactScenario:
    """The standard contact scenario: periods of wall contact, free motion and force pulses.

    The first ``free_s`` seconds are free motion: random commands in ``[-1, 0.4] amplitude`` held
    0.5 s each (a contact-free stretch to calibrate thresholds on).  Then every period of
    ``period_s`` seconds (the rest of ``duration_s`` holds several):

    * ``[0, 0.25 P)``: free motion, random commands in ``[-0.5, 0.5] amplitude`` held ``P / 8``;
    * ``[0.25 P, 0.5 P)``: all actuators ramp to ``+amplitude`` in ``push_ramp_s`` and hold: the
      tip is pressed into the wall, which stands ``wall_fraction`` of the way from the tip's rest
      position under zero commands to its rest position under ``+amplitude`` (normal pointing
      back to the free side);
    * ``[0.5 P, P)``: one random command in ``[-amplitude, 0]`` (away from the wall) and, from
      ``0.6 P`` for ``pulse_s`` seconds, a force pulse at the end of one of ``pulse_segments``
      (in turn), of random magnitude in ``pulse_force`` and direction within ``pulse_angle_deg``
      of the direction the arm yields to most there (either sense; the leading singular vector of
      the contact Jacobian on the configuration at the pulse's start, found by a first run with
      the wall alone): a push from the side.  A push towards the base hardly bends a PCC arm and
      is not observable through its curvatures.

    Parameters
    ----------
    params
        The true arm (segment-torque or tendon actuation; level plane or gravity).
    duration_s, period_s, free_s : [s]
        Total length, period of the contact pattern, contact-free lead-in.
    amplitude : [command unit], one or (m,)
        Default for segment-torque arms: the command that bends each segment by 0.25 rad at rest
        (``0.25 k / alpha``); tendon arms need it given.
    command_rate_hz : [Hz]
        Command clock.
    wall_fraction
        Where the wall stands between the two rest positions of the tip (0..1).
    wall_stiffness [N/m], wall_damping [N s/m], wall_friction [-], slip_velocity [m/s]
        :class:`~sysid.simulate.contact.Wall` settings (defaults: a compliant surface, little impact spike).
    push_ramp_s : [s]
        Ramp time of the push commands (0: a step).
    pulse_segments
        0-based segments whose ends receive pulses (default: 1 .. n-1, or 0 for one segment).
    pulse_force : (low, high) [N]
        Pulse magnitudes; default ``(0.5, 1.0) x`` the tip force the actuators balance,
        ``amplitude * |alpha| / total length`` (segment torques).
    pulse_s : [s]
        Pulse length.
    pulse_angle_deg : [deg]
        Largest angle between a pulse and that direction.
    seed
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    ContactScenario
    """
    from sysid.model.planar import PlanarPCC

    if not isinstance(params, ArmParams):
        raise ParameterError(f"params: expected ArmParams, got {type(params).__name__}")
    n, m = params.n_segments, params.n_actuators
    if not (math.isfinite(duration_s) and math.isfinite(period_s) and math.isfinite(free_s) and free_s >= 0
            and 0 < period_s <= duration_s - free_s):
        raise ParameterError(
            f"duration_s, period_s, free_s: need free_s >= 0 and 0 < period_s <= duration_s - free_s [s], got "
            f"{duration_s}, {period_s}, {free_s}"
        )
    if amplitude is None:
        if params.actuation.kind != "segment_torque":
            raise ParameterError("amplitude: give the command amplitude for a tendon arm (native units)")
        amp = 0.25 * params.stiffness / np.abs(params.actuation.gain)
    else:
        amp = np.broadcast_to(np.asarray(amplitude, dtype=np.float64), (m,)).copy()
    if not np.all(np.isfinite(amp)) or np.any(amp <= 0):
        raise ParameterError(f"amplitude: must be finite and > 0, got {amplitude!r}")
    if not (math.isfinite(push_ramp_s) and push_ramp_s >= 0):
        raise ParameterError(f"push_ramp_s: expected >= 0 s, got {push_ramp_s}")
    if not (math.isfinite(pulse_angle_deg) and 0 <= pulse_angle_deg <= 90):
        raise ParameterError(f"pulse_angle_deg: expected 0..90 deg, got {pulse_angle_deg}")
    if not 0 < wall_fraction < 1:
        raise ParameterError(f"wall_fraction: expected 0 < value < 1, got {wall_fraction}")
    segs = list(pulse_segments) if pulse_segments is not None else (list(range(1, n)) or [0])
    for s in segs:
        if not 0 <= int(s) < n:
            raise ParameterError(f"pulse_segments: {s} is not a segment of this arm (0..{n - 1})")
    if pulse_force is None:
        total = float(np.sum(params.lengths))
        f_scale = float(np.mean(amp * np.abs(params.actuation.gain))) / total
        pulse_force = (0.5 * f_scale, 1.0 * f_scale)
    f_lo, f_hi = (float(x) for x in pulse_force)
    if not 0 < f_lo <= f_hi:
        raise ParameterError(f"pulse_force: expected 0 < low <= high [N], got {pulse_force!r}")
    rng = np.random.default_rng(seed)
    model = PlanarPCC(params)
    tip = (n - 1, float(params.lengths[-1]))
    p_free = model.point(_rest(params, np.zeros(m)), *tip)
    p_push = model.point(_rest(params, amp), *tip)
    d = p_push - p_free
    if np.hypot(*d) < 1e-6:
        raise ParameterError("amplitude: the commands hardly move the tip; the wall cannot be placed")
    normal = -d / np.hypot(*d)
    wall = Wall(point=tuple(p_free + wall_fraction * d), normal=tuple(normal), stiffness=wall_stiffness,
                damping=wall_damping, friction=wall_friction, slip_velocity=slip_velocity, contacts=(tip,))

    t_u = np.arange(int(math.floor(duration_s * command_rate_hz + 1e-9)) + 1) / command_rate_hz
    u = np.zeros((t_u.size, m))
    n_per = int(math.ceil((duration_s - free_s) / period_s))
    hold = max(0.25 * period_s / 2, 1.0 / command_rate_hz)
    hold_free = max(0.5, 1.0 / command_rate_hz)
    # lead-in: free motion, short of the wall (the calibration stretch)
    ta = 0.0
    while ta < free_s - 1e-9:
        tb = min(ta + hold_free, free_s)
        u[(t_u >= ta - 1e-9) & (t_u < tb - 1e-9)] = amp * rng.uniform(-1.0, 0.4, m)
        ta = tb
    plan: list[tuple[int, float, float, float, float]] = []  # segment, start, end, magnitude, angle
    for i in range(n_per):
        t0 = free_s + i * period_s
        # free random steps, then the push, then one command away from the wall
        for a, b, lo, hi, step in ((0.0, 0.25, -0.5, 0.5, hold), (0.5, 1.0, -1.0, 0.0, 0.5 * period_s)):
            ta = t0 + a * period_s
            while ta < t0 + b * period_s - 1e-9:
                tb = min(ta + step, t0 + b * period_s)
                lvl = amp * rng.uniform(lo, hi, m)
                u[(t_u >= ta - 1e-9) & (t_u < tb - 1e-9)] = lvl
                ta = tb
        tp = t0 + 0.25 * period_s
        push = (t_u >= tp - 1e-9) & (t_u < t0 + 0.5 * period_s - 1e-9)
        start = u[max(int(np.argmax(push)) - 1, 0)].copy()
        frac = np.clip((t_u[push] - tp) / push_ramp_s, 0.0, 1.0) if push_ramp_s > 0 else np.ones(push.sum())
        u[push] = start + frac[:, None] * (amp - start)
        ts = t0 + 0.6 * period_s
        te = ts + pulse_s
        if te <= min(duration_s, t0 + period_s):
            half = math.radians(pulse_angle_deg)
            ang = rng.uniform(-half, half) + (0.0 if rng.random() < 0.5 else math.pi)
            plan.append((int(segs[len(plan) % len(segs)]), ts, te, rng.uniform(f_lo, f_hi), ang))
    q0 = _rest(params, u[0])
    pulses: list[PointForcePulse] = []
    if plan:
        from sysid.simulate.integrator import simulate

        # Pulse directions: the force direction the curvatures respond to most (leading left
        # singular vector of J_c; a push towards the base hardly bends a PCC arm), on the
        # configuration the arm has during the pulse: first from a run with the wall alone (at
        # each pulse's start), then once more from a run with those pulses (at their middle),
        # since a pulse bends the arm and turns that direction.
        def directed(q_at: np.ndarray) -> list[PointForcePulse]:
            out = []
            for (seg, ts, te, mag, ang), qk in zip(plan, q_at):
                lead = np.linalg.svd(model.jacobian(qk, seg, float(params.lengths[seg])))[0][:, 0]
                c, s = math.cos(ang), math.sin(ang)
                direction = np.array([c * lead[0] - s * lead[1], s * lead[0] + c * lead[1]])
                out.append(PointForcePulse(segment=seg, s=float(params.lengths[seg]), t_start=ts, t_end=te,
                                           force=tuple(mag * direction)))
            return out

        first = simulate(params, t_u, u, float(duration_s), t_out=[p[1] for p in plan], q0=q0, external=(wall,))
        pulses = directed(first.q)
        mid = simulate(params, t_u, u, float(duration_s), t_out=[0.5 * (p[1] + p[2]) for p in plan], q0=q0,
                       external=(*pulses, wall))
        again = directed(mid.q)
        # keep each pulse's sense: singular vectors are defined up to sign
        pulses = [b if np.dot(a.force, b.force) >= 0 else PointForcePulse(
            segment=b.segment, s=b.s, t_start=b.t_start, t_end=b.t_end, force=(-b.force[0], -b.force[1]))
            for a, b in zip(pulses, again)]
    return ContactScenario(params=params, t_u=t_u, u=u, external=(*pulses, wall), duration_s=float(duration_s),
                           q0=q0, name=f"wall and pulses (seed {seed})")


def _ordered_points(scenario: ContactScenario) -> tuple[tuple[str, int, float], ...]:
    """Contact points in the simulator's ``contact_force`` column order (models as given)."""
    pts: list[tuple[str, int, float]] = []
    for e in scenario.external:
        if isinstance(e, PointForcePulse):
            pts.append(("pulse", e.segment, e.s))
        elif isinstance(e, Wall):
            for seg, s in e.contacts or ((scenario.params.n_segments - 1, float(scenario.params.lengths[-1])),):
                pts.append(("wall", int(seg), float(s)))
    return tuple(pts)


def true_contacts(t: np.ndarray, force: np.ndarray, contacts: Sequence[tuple[str, int, float]],
                  *, merge_gap_s: float = 0.1) -> tuple[TrueContact, ...]:
    """True contact events from the simulated contact forces.

    Parameters
    ----------
    t : (N,) [s]
    force : (N, n_contacts, 2) [N]
    contacts
        ``(kind, segment, arc length)`` of each column.
    merge_gap_s
        Contact stretches of one point closer than this [s] count as one (bouncing on a wall).

    Returns
    -------
    tuple of TrueContact
        Sorted by start time.
    """
    out: list[TrueContact] = []
    mag = np.hypot(force[..., 0], force[..., 1])
    for k, (kind, seg, s) in enumerate(contacts):
        on = mag[:, k] > 0.0
        if not on.any():
            continue
        edges = np.diff(np.r_[0, on.astype(np.int8), 0])
        starts = list(np.flatnonzero(edges == 1))
        ends = list(np.flatnonzero(edges == -1) - 1)
        runs: list[list[int]] = []
        for a, b in zip(starts, ends):
            if runs and t[a] - t[runs[-1][1]] <= merge_gap_s:
                runs[-1][1] = b
            else:
                runs.append([a, b])
        for a, b in runs:
            sl = slice(a, b + 1)
            pk = a + int(np.argmax(mag[sl, k]))
            sel = on[sl]
            mean = force[sl, k][sel].mean(axis=0)
            out.append(TrueContact(kind=kind, contact=k, segment=int(seg), arc_length_m=float(s),
                                   start_s=float(t[a]), end_s=float(t[b]), peak_time_s=float(t[pk]),
                                   peak_force_N=(float(force[pk, k, 0]), float(force[pk, k, 1])),
                                   mean_force_N=(float(mean[0]), float(mean[1]))))
    out.sort(key=lambda c: (c.start_s, c.contact))
    return tuple(out)


def simulate_scenario(
    scenario: ContactScenario, *, output_rate_hz: float = 1000.0, rtol: float = 1e-7, atol: float = 1e-9,
) -> ScenarioRun:
    """Simulate a scenario and extract the truth.

    Parameters
    ----------
    scenario
        From :func:`wall_and_pulses` (or built by hand).
    output_rate_hz : [Hz]
        Simulator output rate (the truth's resolution).
    rtol, atol
        Integrator tolerances (:func:`sysid.simulate.integrator.simulate`).

    Returns
    -------
    ScenarioRun
    """
    from sysid.simulate.integrator import simulate

    sim = simulate(scenario.params, scenario.t_u, scenario.u, scenario.duration_s, output_rate_hz=output_rate_hz,
                   q0=scenario.q0, external=scenario.external, rtol=rtol, atol=atol)
    contacts = _ordered_points(scenario)
    if len(contacts) != sim.contact_force.shape[1]:
        raise DataError("simulate_scenario: callable force models are not part of a scenario; use pulses and walls")
    points = np.stack([sim.point(seg, s) for _, seg, s in contacts], axis=1) if contacts \
        else np.zeros((sim.t.size, 0, 2))
    truth = true_contacts(sim.t, sim.contact_force, contacts)
    return ScenarioRun(scenario=scenario, sim=sim, points=points, contacts=contacts, truth=truth)


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


def scenario_recording(
    run: ScenarioRun,
    *,
    mocap_rate_hz: float = 100.0,
    pos_noise_m: float = 3e-4,
    rot_noise_deg: float = 0.3,
    drop_fraction: float = 0.0,
    truth_rate_hz: float = 200.0,
    seed: int = 0,
    world_from_plane: np.ndarray | None = None,
    origin_m: Sequence[float] = (0.0, 0.0, 0.0),
) -> Recording:
    """The run as a lab recording: mocap poses and logged commands, plus ground-truth channels.

    Parameters
    ----------
    run
        From :func:`simulate_scenario`.
    mocap_rate_hz, pos_noise_m, rot_noise_deg, drop_fraction
        Motion capture (see :func:`sensing.mocap.synthetic.mocap_recording`); frames ``/tf/base``,
        ``/tf/end1`` .. ``/tf/end<n>``.
    truth_rate_hz : [Hz]
        Rate of the ``/truth/...`` channels (a divisor of the simulator's output rate).
    seed
        Noise seed.
    world_from_plane : (3, 3), optional
        Proper rotation from the arm's plane to the mocap world (columns: world images of the
        planar x, y axes and of the plane normal; default: the plane is the world's x-y plane):
        an arbitrarily mounted base.  The truth channels stay in the arm's base frame.
    origin_m : (3,) [m]
        World position of the arm's base.

    Returns
    -------
    Recording
        ``/tf/...`` poses, ``/commands`` (the issued commands on their own clock) and the truth
        channels of the module notes.
    """
    from sensing.mocap.synthetic import mocap_recording

    sim = run.sim
    p = run.scenario.params
    n = p.n_segments
    dt = float(np.median(np.diff(sim.t)))
    step = max(1, int(round(1.0 / (truth_rate_hz * dt))))
    if abs(step * dt * truth_rate_hz - 1.0) > 1e-6:
        raise ParameterError(
            f"truth_rate_hz: {truth_rate_hz} Hz does not divide the simulator's output rate ({1 / dt:g} Hz)"
        )
    idx = np.arange(0, sim.t.size, step)
    t_ns = _ns(sim.t[idx])
    qf = tuple(f"q{i + 1}" for i in range(n))
    extra: dict[str, Channel] = {
        f"{TRUTH_PREFIX}/q": Channel(t_ns, sim.q[idx], unit="rad", source="simulator", fields=qf),
        f"{TRUTH_PREFIX}/qd": Channel(t_ns, sim.qd[idx], unit="rad/s", source="simulator", fields=qf),
        f"{TRUTH_PREFIX}/tau_ext": Channel(t_ns, sim.tau_ext[idx], unit="N m", source="simulator",
                                           fields=tuple(f"tau{i + 1}" for i in range(n))),
    }
    for k in range(len(run.contacts)):
        extra[f"{TRUTH_PREFIX}/contact/{k}/force"] = Channel(t_ns, sim.contact_force[idx, k], unit="N",
                                                             source="simulator", fields=("fx", "fy"))
        extra[f"{TRUTH_PREFIX}/contact/{k}/point"] = Channel(t_ns, run.points[idx, k], unit="m",
                                                             source="simulator", fields=("x", "y"))
    rec = mocap_recording(sim.t, sim.frames(), run.scenario.t_u, run.scenario.u, mocap_rate_hz=mocap_rate_hz,
                          command_rate_hz=None, pos_noise_m=pos_noise_m, rot_noise_deg=rot_noise_deg,
                          drop_fraction=drop_fraction, seed=seed, extra_channels=extra,
                          command_unit=p.actuation.command_unit, world_from_plane=world_from_plane,
                          origin_m=origin_m)
    meta = dict(rec.metadata)
    meta["reader"] = "sensing.contact.scenario.scenario_recording"
    meta["scenario"] = run.scenario.name
    return Recording(rec.channels, rec.gaps, meta)


def scenario_manifest(params: ArmParams) -> str:
    """Manifest (TOML) mapping a scenario recording's channels to the canonical roles."""
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units

    n, m = params.n_segments, params.n_actuators
    man = Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit=params.actuation.command_unit)
                       for j in range(m)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(n + 1)),
        units=Units(position="m", up_axis="z"),
        arm=ArmGeometry(n_segments=n, lengths_m=tuple(float(x) for x in params.lengths)),
    )
    return man.to_toml()


def _truth_json(run: ScenarioRun) -> str:
    doc = {
        "format": "softarm.contact_truth", "format_version": 1, "scenario": run.scenario.name,
        "segment_numbering": "1-based",
        "contacts": [{"column": k, "kind": kind, "segment": seg + 1, "arc_length_m": s}
                     for k, (kind, seg, s) in enumerate(run.contacts)],
        "events": [c.to_dict() for c in run.truth],
        "external": [
            {"kind": "pulse", "segment": e.segment + 1, "s_m": e.s, "t_start_s": e.t_start, "t_end_s": e.t_end,
             "force_N": list(e.force)} if isinstance(e, PointForcePulse) else
            {"kind": "wall", "point_m": list(e.point), "normal": list(e.normal), "stiffness_N_per_m": e.stiffness,
             "damping_Ns_per_m": e.damping, "friction": e.friction, "slip_velocity_m_per_s": e.slip_velocity,
             "contacts": [list(c) for c in e.contacts]}
            for e in run.scenario.external
        ],
    }
    return json.dumps(doc, indent=2) + "\n"


def write_scenario(
    run: ScenarioRun,
    out_dir: str | Path,
    *,
    recording: Recording | None = None,
    force: bool = False,
    formats: Sequence[str] = ("mcap", "csv"),
) -> dict[str, Path]:
    """Write a scenario folder atomically (never replacing one without ``force``).

    Files: ``scenario.mcap`` (:func:`sensing.io.mcap_io.write_mcap`), ``scenario.csv``
    (:func:`sensing.io.tables.write_csv`), ``manifest.toml`` (:func:`scenario_manifest`),
    ``truth.json`` (the true contacts and force models) and ``params_truth.toml`` (the arm).

    Parameters
    ----------
    run
        From :func:`simulate_scenario`.
    out_dir
        The folder to create.
    recording
        The recording to write (default :func:`scenario_recording` with its defaults).
    force
        Replace an existing folder.
    formats
        Any of ``"mcap"``, ``"csv"``.

    Returns
    -------
    dict
        File role -> path in the final folder.
    """
    from sensing.io.mcap_io import write_mcap
    from sensing.io.tables import write_csv

    bad = [f for f in formats if f not in ("mcap", "csv")]
    if bad:
        raise ParameterError(f"formats: unknown {bad!r}; choose from 'mcap', 'csv'")
    rec = scenario_recording(run) if recording is None else recording
    out = Path(out_dir)
    names = {"manifest": "manifest.toml", "truth": "truth.json", "params": "params_truth.toml"}
    with atomic_dir(out, force=force) as tmp:
        if "mcap" in formats:
            write_mcap(rec, tmp / "scenario.mcap")
            names["mcap"] = "scenario.mcap"
        if "csv" in formats:
            write_csv(rec, tmp / "scenario.csv")
            names["csv"] = "scenario.csv"
        (tmp / "manifest.toml").write_text(scenario_manifest(run.scenario.params), encoding="utf-8")
        (tmp / "truth.json").write_text(_truth_json(run), encoding="utf-8")
        (tmp / "params_truth.toml").write_text(run.scenario.params.to_toml(), encoding="utf-8")
    return {k: out / v for k, v in names.items()}
