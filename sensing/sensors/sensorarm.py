"""A synthetic sensorised 3D PCC arm: known-truth recordings for the sensor regressors.

This is a documented test fixture, not a claim about any real sensor.  It produces what a lab
records when it trains a kirigami sensor skin (seed 000): raw potentials from four sensors per
segment, segment-end frames from motion capture and, because it is synthetic, the true
configuration.

**Kinematics** are those of :mod:`sensing.mocap.frames` (improved 3D parametrisation of 000:
``q_i = (dx_i, dy_i, dL_i)`` [m], ``dx = θ d cos φ``, ``dy = θ d sin φ``, backbone along each
frame's local x, ``φ = 0`` bending towards local y), so the frames written here are turned back
into ``q`` by :func:`sensing.mocap.frames.configuration_from_recording` with ``model="3d"``.

**Dynamics.**  The configuration follows random set points held for ``hold_s`` (3 s, as in 000's
data set) through decoupled second-order dynamics per coordinate,

    q̈ + 2 ζ ω_n q̇ + ω_n² q = ω_n² q_ref,

which is 000's PCC model ``B q̈ + D q̇ + K q = A u`` linearised at the straight configuration,
where the improved parametrisation makes ``B``, ``D`` and ``K`` diagonal and full rank.  With
``ζ ≈ 0.2`` every step overshoots by about half and rings for over a second, so the motions are
genuinely dynamic.  The response is the exact closed form of that ODE between set-point changes,
so it is evaluated exactly at every camera and sensor sample time.

**Sensors.**  Four resistive sensors per segment lie around the backbone at 0°, 90°, 180° and 270°
(radius ``d``; the angle ``ψ`` is measured from the segment base's local y towards local z).  The
fibre at ``ψ`` has length ``L - (dx cos ψ + dy sin ψ)`` (000: ``dx = (L_2 - L_1)/2`` for the
fibres at 0° and 180°), so its strain is ``ε = (dL - dx cos ψ - dy sin ψ)/L_0``.  Each sensor turns
its strain into a voltage through, in order:

1. rate-independent hysteresis, a play (backlash) operator of half-width ``r`` [strain];
2. viscoelastic lag: ``y = (1 - a) h + a x`` with ``τ ẋ = h - x`` (a fraction ``a`` of the response
   relaxes with time constant ``τ``), exact zero-order-hold discretisation at the sensor rate;
3. a static nonlinearity ``g(y) = ε_s tanh(y/ε_s) + c y²`` (saturation plus a quadratic term);
4. its own gain [V per strain] and offset [V], a slow drift (linear plus a random walk) and white
   noise [V].

The sensors are sampled on their own clock (200 Hz by default) whose stamps are the true time plus
a clock offset drawn per recording; the cameras give segment-end frames in the base frame at
120 Hz with position and orientation noise.  Both are written as a :class:`~sensing.Recording`:

* ``/tf/seg<i>`` (``i = 1..n``): pose channels ``[x, y, z, qx, qy, qz, qw]`` [m] of the segment
  ends in the base frame (the base is the mocap world frame), camera clock;
* ``/sensors/raw``: the ``4 n`` sensor voltages [V], sensor clock;
* ``/truth/q``: the noiseless configuration ``(dx_1, dy_1, dL_1, ...)`` [m], camera clock;
* ``/truth/tip``: the noiseless tip position [m], camera clock;
* ``/command/q_ref``: the set points (zero-order hold) [m].

``metadata["truth"]`` holds the true clock offset and the per-sensor parameters.  The same
parameters and seed give the same recording, bit for bit.  Optionally (``sweep=``) a recording
starts with a :class:`CalibrationSweep`: after the straight, still pose, quick stratified set
points that bend every segment in several directions, as a lab records to calibrate its sensors;
everything else (sensors, noise, the set points after the sweep) is drawn as without it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np

from sensing.io.recording import Channel, Recording
from sensing.mocap.frames import frames_3d
from sensing.mocap.rotations import POSE_FIELDS, matrices_to_poses, matrix_to_quat, quat_to_matrix
from sysid.checks import check_positive
from sysid.errors import ParameterError

__all__ = [
    "SensorArmParams",
    "CalibrationSweep",
    "SENSOR_ANGLES_DEG",
    "fibre_strains",
    "second_order_response",
    "sensor_voltages",
    "SENSOR_KEYS",
    "simulate_sensor_arm",
]

SENSOR_ANGLES_DEG: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
"""Angular positions of the four sensors of each segment around the backbone [deg]."""

EPOCH_NS = 1_700_000_000 * 1_000_000_000
"""Camera-clock time of the first sample of a simulated recording [ns] (an arbitrary wall time)."""


# --------------------------------------------------------------------------------------- helpers
def _split_q(q: np.ndarray) -> tuple[np.ndarray, int]:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 0 or q.shape[-1] % 3 != 0:
        raise ParameterError(
            f"q: expected trailing length 3 n ordered (dx_1, dy_1, dL_1, dx_2, ...), got shape {q.shape}"
        )
    n_seg = q.shape[-1] // 3
    return q.reshape(q.shape[:-1] + (n_seg, 3)), n_seg


def _noise_rotations(w: np.ndarray) -> np.ndarray:
    """Rotation matrices of small rotation vectors ``w`` ``(..., 3)`` [rad] via unit quaternions."""
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    half = 0.5 * th
    # sin(th/2)/th, smooth at 0
    k = 0.5 * np.sinc(half / np.pi)
    return quat_to_matrix(np.concatenate([w * k, np.cos(half)], axis=-1))


def fibre_strains(q: np.ndarray, length_m: float | np.ndarray) -> np.ndarray:
    """Strains of the four sensor fibres of every segment.

    Parameters
    ----------
    q : (..., 3 n) [m]
        Configuration ``(dx_1, dy_1, dL_1, dx_2, ...)``.
    length_m : float or (n,) [m]
        Rest lengths ``L_0``.

    Returns
    -------
    numpy.ndarray
        ``(..., 4 n)`` strains [1], ordered segment by segment at :data:`SENSOR_ANGLES_DEG`.
    """
    qs, n = _split_q(q)
    L0 = np.broadcast_to(np.asarray(length_m, dtype=np.float64), (n,))
    check_positive("length_m", L0, unit="m")
    psi = np.deg2rad(np.asarray(SENSOR_ANGLES_DEG))
    # rounded so that 90° gives exactly cos = 0 and 180° exactly sin = 0
    c, s = np.round(np.cos(psi), 15), np.round(np.sin(psi), 15)
    eps = (qs[..., 2:3] - qs[..., 0:1] * c - qs[..., 1:2] * s) / L0[:, None]
    return eps.reshape(eps.shape[:-2] + (4 * n,))


# ------------------------------------------------------------------------------------ simulator
@dataclass(frozen=True)
class SensorArmParams:
    """Settings of the synthetic sensorised arm (all SI; ranges are ``(low, high)``).

    Parameters
    ----------
    n_segments
        Number of segments ``n``.
    length_m, radius_m
        Rest length ``L_0`` and fibre distance ``d`` [m], shared by all segments.
    bend_max_rad
        Largest commanded bending angle ``θ`` [rad].
    elongation_range_m
        Range of commanded ``dL`` [m].
    hold_s
        Each random set point is held this long [s].
    natural_freq_hz, damping_ratio
        ``(bending, elongation)`` natural frequency [Hz] and damping ratio [1] of the dynamics.
    sensor_rate_hz, mocap_rate_hz
        Sample rates [Hz] of the sensor and camera clocks.
    clock_offset_range_s
        The sensor clock reads true time plus an offset whose magnitude is drawn from this range
        [s], with a random sign.
    gain_V, offset_V
        Ranges of each sensor's gain [V per unit strain] and offset [V].
    saturation_strain, quadratic
        Ranges of ``ε_s`` [1] and ``c`` [1] in ``g(y) = ε_s tanh(y/ε_s) + c y²``.
    play_strain
        Range of the play operator's half-width ``r`` [strain].
    visco_fraction, visco_tau_s
        Ranges of the relaxing fraction ``a`` [1] and its time constant ``τ`` [s].
    drift_V_per_s, drift_walk_V
        Range of the linear drift magnitude [V/s] and the random-walk step [V per sqrt(s)].
    noise_V
        Standard deviation of the sensor noise [V].
    mocap_position_noise_m, mocap_angle_noise_rad
        Standard deviations of the camera noise on positions [m] and orientations [rad].
    sensor_seed
        Seed of the sensors' own parameters (gains, offsets, nonlinearity, lag, hysteresis): they
        belong to the arm, so every session simulated with the same ``sensor_seed`` has the same
        sensors, and only their offsets move by ``session_offset_V``.
    session_offset_V
        Standard deviation of the per-session change of each sensor's offset [V].
    """

    n_segments: int = 3
    length_m: float = 0.10
    radius_m: float = 0.01
    bend_max_rad: float = 1.0
    elongation_range_m: tuple[float, float] = (-0.006, 0.006)
    hold_s: float = 3.0
    natural_freq_hz: tuple[float, float] = (1.2, 2.0)
    damping_ratio: tuple[float, float] = (0.2, 0.3)
    sensor_rate_hz: float = 200.0
    mocap_rate_hz: float = 120.0
    clock_offset_range_s: tuple[float, float] = (0.04, 0.15)
    gain_V: tuple[float, float] = (8.0, 12.0)
    offset_V: tuple[float, float] = (1.0, 2.0)
    saturation_strain: tuple[float, float] = (0.12, 0.2)
    quadratic: tuple[float, float] = (1.0, 2.0)
    play_strain: tuple[float, float] = (0.001, 0.002)
    visco_fraction: tuple[float, float] = (0.3, 0.45)
    visco_tau_s: tuple[float, float] = (0.15, 0.3)
    drift_V_per_s: tuple[float, float] = (0.0, 1e-4)
    drift_walk_V: float = 2e-4
    noise_V: float = 2e-3
    mocap_position_noise_m: float = 1e-4
    mocap_angle_noise_rad: float = 5e-4
    sensor_seed: int = 0
    session_offset_V: float = 5e-3

    def __post_init__(self) -> None:
        if isinstance(self.n_segments, bool) or not isinstance(self.n_segments, (int, np.integer)) or self.n_segments < 1:
            raise ParameterError(f"n_segments: expected an integer >= 1, got {self.n_segments!r}")
        for name in ("length_m", "radius_m", "bend_max_rad", "hold_s", "sensor_rate_hz", "mocap_rate_hz"):
            check_positive(name, np.asarray(getattr(self, name)))
        for name in ("natural_freq_hz", "damping_ratio", "gain_V", "saturation_strain", "visco_tau_s"):
            check_positive(name, np.asarray(getattr(self, name)))
        if not 0.0 < self.damping_ratio[0] < 1.0 or not 0.0 < self.damping_ratio[1] < 1.0:
            raise ParameterError(
                f"damping_ratio: the closed-form response needs 0 < ζ < 1 (underdamped), got {self.damping_ratio}"
            )
        for name in ("visco_fraction",):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi < 1.0:
                raise ParameterError(f"{name}: expected 0 <= low <= high < 1, got {(lo, hi)}")
        for name in ("clock_offset_range_s", "offset_V", "quadratic", "play_strain", "drift_V_per_s",
                     "elongation_range_m"):
            lo, hi = getattr(self, name)
            if not hi >= lo:
                raise ParameterError(f"{name}: expected (low, high) with high >= low, got {(lo, hi)}")
        for name in ("drift_walk_V", "noise_V", "mocap_position_noise_m", "mocap_angle_noise_rad",
                     "session_offset_V"):
            check_positive(name, np.asarray(getattr(self, name)), strict=False)

    @property
    def n_sensors(self) -> int:
        """Number of sensor columns ``4 n``."""
        return 4 * self.n_segments


def second_order_response(q0: np.ndarray, v0: np.ndarray, q_ref: np.ndarray, wn: np.ndarray, zeta: np.ndarray,
                          s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact response of ``q̈ + 2 ζ ω_n q̇ + ω_n² (q - q_ref) = 0`` (underdamped, ``0 < ζ < 1``).

    Parameters
    ----------
    q0, v0 : (m,)
        State at ``s = 0`` [m], [m/s].
    q_ref : (m,)
        Constant set point [m].
    wn : (m,)
        Natural angular frequencies [rad/s].
    zeta : (m,)
        Damping ratios [1].
    s : (k, 1)
        Times since the start [s].

    Returns
    -------
    q, v : (k, m)
        Position [m] and velocity [m/s].
    """
    wd = wn * np.sqrt(1.0 - zeta * zeta)
    sig = zeta * wn
    e0 = q0 - q_ref
    B = (v0 + sig * e0) / wd
    ex = np.exp(-sig * s)
    c, sn = np.cos(wd * s), np.sin(wd * s)
    q = q_ref + ex * (e0 * c + B * sn)
    v = ex * ((-sig * e0 + wd * B) * c + (-sig * B - wd * e0) * sn)
    return q, v


@dataclass(frozen=True)
class CalibrationSweep:
    """A calibration sweep: quick random set points that bend every segment in several directions.

    What a lab records at the start of a session to calibrate its sensors (the README's
    protocol: after the straight, still pose, bend each segment in a few directions for about
    10 s).  For ``duration_s`` seconds from ``start_s`` the set points change every ``hold_s``
    seconds instead of the arm's ``hold_s``; per segment the ``K`` sweep set points (``K`` the
    number of holds) are stratified over the arm's range, each in a random order: directions
    ``φ_0 + 2π k/K`` (``φ_0`` random), bending angles with ``θ²/θ_max²`` in the ``K`` equal
    strata of ``[0, 1]`` and elongations in the ``K`` equal strata of the elongation range (a
    uniform draw inside each stratum).  After the sweep the arm's own set points resume where
    they would have been without it (the set point in force at the sweep's end is the one of the
    hold containing that instant), and they are drawn exactly as without a sweep.

    Parameters
    ----------
    duration_s
        Length of the sweep [s].
    hold_s
        How long each sweep set point is held [s].
    start_s
        Start of the sweep [s] (None: after the arm's first hold, the straight, still pose).
    """

    duration_s: float = 7.0
    hold_s: float = 0.7
    start_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("duration_s", "hold_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not np.isfinite(v) or v <= 0:
                raise ParameterError(f"calibration sweep {name}: expected a positive number of seconds, got {v!r}")
        if self.start_s is not None and (not np.isfinite(self.start_s) or self.start_s < 0):
            raise ParameterError(f"calibration sweep start_s: expected >= 0 s (or None), got {self.start_s!r}")

    def span_s(self, arm: SensorArmParams) -> tuple[float, float]:
        """``(start, end)`` of the sweep [s] on the arm ``arm``."""
        t0 = float(arm.hold_s if self.start_s is None else self.start_s)
        return t0, t0 + float(self.duration_s)


def _sweep_points(p: SensorArmParams, k: int, rng: np.random.Generator) -> np.ndarray:
    """``(k, 3 n)`` stratified sweep set points (see :class:`CalibrationSweep`)."""
    n = p.n_segments
    strata = (np.arange(k)[:, None] + rng.uniform(0.0, 1.0, size=(k, n))) / k
    phi = rng.uniform(-np.pi, np.pi, size=n) + 2 * np.pi * np.arange(k)[:, None] / k
    theta = p.bend_max_rad * np.sqrt(strata)
    lo, hi = p.elongation_range_m
    dl = lo + (hi - lo) * (np.arange(k)[:, None] + rng.uniform(0.0, 1.0, size=(k, n))) / k
    # a random order per segment and per coordinate (directions, angles and elongations mixed)
    phi, theta, dl = (np.take_along_axis(a, rng.permuted(np.tile(np.arange(k)[:, None], (1, n)), axis=0), axis=0)
                      for a in (phi, theta, dl))
    d = p.radius_m
    return np.stack([d * theta * np.cos(phi), d * theta * np.sin(phi), dl], axis=-1).reshape(k, 3 * n)


def _schedule(p: SensorArmParams, ref: np.ndarray, sweep: CalibrationSweep | None,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Set-point schedule: ``(starts [s], durations [s], set points (H, 3 n))`` in time order."""
    n_hold = ref.shape[0]
    starts = np.arange(n_hold) * p.hold_s
    durs = np.full(n_hold, p.hold_s)
    if sweep is None:
        return starts, durs, ref
    t0, t1 = sweep.span_s(p)
    k = int(np.ceil(sweep.duration_s / sweep.hold_s - 1e-9))
    pts = _sweep_points(p, k, rng)
    s_sw = t0 + np.arange(k) * sweep.hold_s
    e_sw = np.minimum(s_sw + sweep.hold_s, t1)
    before = starts < t0
    after = starts + p.hold_s > t1  # the hold containing the sweep's end resumes there
    s_b, e_b = starts[before], np.minimum(starts[before] + p.hold_s, t0)
    s_a = np.maximum(starts[after], t1)
    e_a = starts[after] + p.hold_s
    S = np.concatenate([s_b, s_sw, s_a])
    E = np.concatenate([e_b, e_sw, e_a])
    R = np.concatenate([ref[before], pts, ref[after]])
    return S, E - S, R


def _trajectory(p: SensorArmParams, t_s: np.ndarray, rng: np.random.Generator,
                sweep: CalibrationSweep | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Set points and the exact configuration at sorted times ``t_s`` (starting at 0).

    Returns ``q``, ``v`` (at ``t_s``), the set points ``(H, 3 n)`` and their start times [s].
    """
    n = p.n_segments
    n_hold = int(np.ceil((t_s.max() + 1e-9) / p.hold_s)) + 1
    d = p.radius_m
    # set points: direction uniform, angle uniform over the disc of radius bend_max_rad
    phi = rng.uniform(-np.pi, np.pi, size=(n_hold, n))
    theta = p.bend_max_rad * np.sqrt(rng.uniform(0.0, 1.0, size=(n_hold, n)))
    dl = rng.uniform(*p.elongation_range_m, size=(n_hold, n))
    ref = np.stack([d * theta * np.cos(phi), d * theta * np.sin(phi), dl], axis=-1).reshape(n_hold, 3 * n)
    ref[0] = 0.0  # start straight, at rest
    starts, durs, ref = _schedule(p, ref, sweep, rng)  # a sweep's draws come after the arm's own
    wn = 2 * np.pi * np.tile(np.array([p.natural_freq_hz[0], p.natural_freq_hz[0], p.natural_freq_hz[1]]), n)
    zeta = np.tile(np.array([p.damping_ratio[0], p.damping_ratio[0], p.damping_ratio[1]]), n)
    q = np.empty((t_s.size, 3 * n))
    v = np.empty((t_s.size, 3 * n))
    q0 = np.zeros(3 * n)
    v0 = np.zeros(3 * n)
    if sweep is None:
        k = np.floor(t_s / p.hold_s).astype(np.int64)
    else:
        k = np.searchsorted(starts, t_s, side="right") - 1
    for h in range(starts.size):
        t_start = starts[h]
        sel = k == h
        if np.any(sel):
            q[sel], v[sel] = second_order_response(q0, v0, ref[h], wn, zeta, (t_s[sel] - t_start)[:, None])
        # state at the end of this hold, the start of the next one
        qe, ve = second_order_response(q0, v0, ref[h], wn, zeta, np.array([[durs[h]]]))
        q0, v0 = qe[0], ve[0]
    return q, v, ref, starts


def _sensor_params(p: SensorArmParams, rng: np.random.Generator) -> dict[str, np.ndarray]:
    m = p.n_sensors
    return {
        "gain_V": rng.uniform(*p.gain_V, size=m),
        "offset_V": rng.uniform(*p.offset_V, size=m),
        "saturation_strain": rng.uniform(*p.saturation_strain, size=m),
        "quadratic": rng.uniform(*p.quadratic, size=m),
        "play_strain": rng.uniform(*p.play_strain, size=m),
        "visco_fraction": rng.uniform(*p.visco_fraction, size=m),
        "visco_tau_s": rng.uniform(*p.visco_tau_s, size=m),
        "drift_V_per_s": rng.uniform(*p.drift_V_per_s, size=m) * rng.choice([-1.0, 1.0], size=m),
    }


SENSOR_KEYS: tuple[str, ...] = ("gain_V", "offset_V", "saturation_strain", "quadratic", "play_strain",
                               "visco_fraction", "visco_tau_s", "drift_V_per_s")
"""Per-sensor parameters of :func:`sensor_voltages` (each an array with one value per sensor)."""


def sensor_voltages(strain: np.ndarray, dt_s: float, sensors: Mapping[str, np.ndarray], *,
                    drift_walk_V: float = 0.0, noise_V: float = 0.0,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Voltages of resistive sensors from their strains (the sensor model of the module docstring).

    The state starts at rest at the first sample (play output and relaxing part equal to the
    first strain).

    Parameters
    ----------
    strain : (N, m)
        Fibre strains [1] sampled every ``dt_s``.
    dt_s
        Sample interval [s].
    sensors
        :data:`SENSOR_KEYS` -> ``(m,)`` arrays: gain [V per strain], offset [V], saturation
        strain ``ε_s`` [1], quadratic coefficient ``c`` [1], play half-width ``r`` [strain],
        relaxing fraction ``a`` [1], relaxation time ``τ`` [s], linear drift [V/s].
    drift_walk_V
        Random-walk drift step [V per sqrt(s)].
    noise_V
        White noise standard deviation [V].
    rng
        Needed when ``drift_walk_V`` or ``noise_V`` is non-zero.

    Returns
    -------
    numpy.ndarray
        ``(N, m)`` voltages [V].
    """
    eps = np.asarray(strain, dtype=np.float64)
    N, m = eps.shape
    sp = {k: np.broadcast_to(np.asarray(sensors[k], dtype=np.float64), (m,)) for k in SENSOR_KEYS}
    r = sp["play_strain"]
    a = sp["visco_fraction"]
    decay = np.exp(-dt_s / sp["visco_tau_s"])
    h = eps[0].copy()
    x = h.copy()
    y = np.empty_like(eps)
    for i in range(N):
        h = np.minimum(np.maximum(h, eps[i] - r), eps[i] + r)  # play operator
        y[i] = (1.0 - a) * h + a * x
        x = decay * x + (1.0 - decay) * h  # exact zero-order-hold step of τ ẋ = h - x
    es = sp["saturation_strain"]
    g = es * np.tanh(y / es) + sp["quadratic"] * y * y
    t = np.arange(N) * dt_s
    out = sp["offset_V"] + sp["gain_V"] * g + sp["drift_V_per_s"] * t[:, None]
    if drift_walk_V or noise_V:
        if rng is None:
            raise ParameterError("sensor_voltages: drift_walk_V/noise_V need an rng (np.random.default_rng(seed))")
        out = out + np.cumsum(rng.normal(0.0, drift_walk_V * np.sqrt(dt_s), size=(N, m)), axis=0)
        out = out + rng.normal(0.0, noise_V, size=(N, m))
    return out


def simulate_sensor_arm(params: SensorArmParams | None = None, duration_s: float = 60.0, *, seed: int,
                        name: str = "", sweep: CalibrationSweep | None = None) -> Recording:
    """Simulate one recording of the sensorised arm (see the module docstring for the model).

    Parameters
    ----------
    params
        Settings (default :class:`SensorArmParams`).
    duration_s
        Length of the recording [s].
    seed
        Seed of the session's random draws (set points, clock offset, sensor offset shifts, drift,
        noise); the sensors themselves come from ``params.sensor_seed``.
    name
        Label stored in ``metadata["name"]``.
    sweep
        A :class:`CalibrationSweep` at the start of the recording (default: none; the same seed
        gives the same sensors, noise and set points outside the sweep either way).

    Returns
    -------
    Recording
        Channels ``/tf/seg<i>``, ``/sensors/raw``, ``/truth/q``, ``/truth/tip``,
        ``/command/q_ref``; ``metadata["truth"]["clock_offset_s"]`` is the sensor-clock offset
        [s] (sensor stamp = true time + offset); with a sweep, ``metadata["calibration_sweep"]``
        holds its settings and ``span_s``.
    """
    p = SensorArmParams() if params is None else params
    if not np.isfinite(duration_s) or duration_s < 2 * p.hold_s:
        raise ParameterError(f"duration_s: expected at least two holds ({2 * p.hold_s} s), got {duration_s!r}")
    rng = np.random.default_rng(seed)
    rng_traj, rng_sens, rng_noise, rng_cam = rng.spawn(4)
    n = p.n_segments
    # the sensors belong to the arm (same in every session); each session shifts their offsets a little
    sp = _sensor_params(p, np.random.default_rng(p.sensor_seed))
    sp["offset_V"] = sp["offset_V"] + rng_sens.normal(0.0, p.session_offset_V, size=p.n_sensors)
    off_mag = rng_sens.uniform(*p.clock_offset_range_s)
    offset_s = float(off_mag * rng_sens.choice([-1.0, 1.0]))

    t_cam = np.arange(0.0, duration_s, 1.0 / p.mocap_rate_hz)
    dt_s = 1.0 / p.sensor_rate_hz
    t_sen = np.arange(0.0, duration_s, dt_s)
    t_all = np.concatenate([t_cam, t_sen])
    if sweep is not None and not isinstance(sweep, CalibrationSweep):
        raise ParameterError(f"sweep: expected a CalibrationSweep or None, got {type(sweep).__name__}")
    if sweep is not None and sweep.span_s(p)[1] > duration_s:
        raise ParameterError(f"sweep: the calibration sweep ends at {sweep.span_s(p)[1]:g} s, after the recording "
                             f"({duration_s:g} s); record longer or shorten the sweep")
    q_all, _, ref, ref_starts = _trajectory(p, t_all, rng_traj, sweep)
    q_cam, q_sen = q_all[: t_cam.size], q_all[t_cam.size:]

    # sensors (their own clock: stamp = true time + offset)
    eps = fibre_strains(q_sen, p.length_m)
    volts = sensor_voltages(eps, dt_s, sp, drift_walk_V=p.drift_walk_V, noise_V=p.noise_V, rng=rng_noise)
    t_sen_ns = EPOCH_NS + np.round((t_sen + offset_s) * 1e9).astype(np.int64)

    # cameras: exact frames plus noise
    d = np.full(n, p.radius_m)
    L0 = np.full(n, p.length_m)
    tf = frames_3d(q_cam.reshape(-1, n, 3), d, L0)[:, 1:]  # (N, n, 4, 4) segment ends, base = world
    frames = matrices_to_poses(tf)
    noisy = frames.copy()
    noisy[..., :3] += rng_cam.normal(0.0, p.mocap_position_noise_m, size=frames[..., :3].shape)
    dR = _noise_rotations(rng_cam.normal(0.0, p.mocap_angle_noise_rad, size=frames[..., :3].shape))
    noisy[..., 3:] = matrix_to_quat(tf[..., :3, :3] @ dR)
    t_cam_ns = EPOCH_NS + np.round(t_cam * 1e9).astype(np.int64)

    q_fields = tuple(f"{c}{i + 1}" for i in range(n) for c in ("dx", "dy", "dL"))
    s_fields = tuple(f"s{i + 1}_{int(a)}" for i in range(n) for a in SENSOR_ANGLES_DEG)
    chans: dict[str, Channel] = {}
    for i in range(n):
        topic = f"/tf/seg{i + 1}"
        chans[topic] = Channel(t_cam_ns, noisy[:, i, :], unit="m", source=topic, fields=POSE_FIELDS, kind="pose")
    chans["/sensors/raw"] = Channel(t_sen_ns, volts, unit="V", source="/sensors/raw", fields=s_fields)
    chans["/truth/q"] = Channel(t_cam_ns, q_cam, unit="m", source="/truth/q", fields=q_fields)
    chans["/truth/tip"] = Channel(t_cam_ns, frames[:, -1, :3], unit="m", source="/truth/tip", fields=("x", "y", "z"))
    t_ref_ns = EPOCH_NS + np.round(ref_starts * 1e9).astype(np.int64)
    keep = t_ref_ns < EPOCH_NS + int(round(duration_s * 1e9))
    chans["/command/q_ref"] = Channel(t_ref_ns[keep], ref[keep], unit="m", source="/command/q_ref",
                                      fields=q_fields, kind="command")
    meta = {
        "name": name or f"sensorarm-seed{seed}",
        "generator": "sensing.sensors.sensorarm.simulate_sensor_arm",
        "seed": int(seed),
        "geometry": {"length_m": [p.length_m] * n, "radius_m": [p.radius_m] * n},
        "params": asdict(p),
        "truth": {"clock_offset_s": offset_s, "sensors": {k: v.tolist() for k, v in sp.items()}},
    }
    if sweep is not None:
        meta["calibration_sweep"] = {**asdict(sweep), "span_s": list(sweep.span_s(p))}
    return Recording(chans, (), meta)
