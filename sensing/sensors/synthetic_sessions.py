"""Recording sessions of a sensorised arm whose sensors are remounted and re-zeroed every time.

:mod:`sensing.sensors.sensorarm` gives every session the same sensors (they belong to the arm;
only their offsets move by a few mV).  Real soft sensors are taken off and put back between lab
sessions, so each session has its own calibration.  This module is the harder, documented test
fixture for that case (not a claim about any real sensor): every session draws, per channel,

* its strain-to-voltage map: gain [V per strain] and its **sign** (a reversed bridge or
  amplifier input flips it, with probability ``flip_probability``), offset [V], saturation and
  quadratic term of ``g(y) = ε_s tanh(y/ε_s) + c y²``;
* its lag (relaxing fraction ``a`` and time constant ``τ`` of the viscoelastic part) and its
  rate-independent hysteresis (half-width ``r`` of a play operator);
* its drift (linear [V/s] plus a random walk), its white-noise level [V];
* and, per session, the sensor clock's offset from the mocap clock [s].

The recorded voltages are quantised by an ADC of step ``adc_lsb_V`` (12 bits over 10 V by
default).  The arm, its dynamics and the mocap are those of :func:`~sensing.sensors.sensorarm.
simulate_sensor_arm` (3D targets ``(dx, dy, dL)`` per segment); its per-sensor model (play
operator, then relaxation, then the static nonlinearity, gain, offset, drift and noise) is reused
with the parameters drawn here, and the sign and the quantisation are applied to its output.

:func:`simulate_session` makes one session; :func:`session_set` makes seeded training and test
sessions (8 and 3 by default), the test sessions optionally starting with a calibration sweep
(``test_sweep``: a new session calibrated as the lab protocol says).  Each recording's ``metadata["truth"]`` holds the clock offset,
the per-channel parameters (``sensors``; ``gain_V`` and ``offset_V`` there are those of the
recorded, signed voltage), the signs and the ADC step.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from sensing.io.recording import Channel, Recording
from sensing.sensors.sensorarm import CalibrationSweep, SensorArmParams, simulate_sensor_arm
from sysid.checks import check_positive
from sysid.errors import ParameterError

__all__ = ["SessionParams", "SessionSet", "simulate_session", "session_set"]

SENSOR_CHANNEL = "/sensors/raw"


@dataclass(frozen=True)
class SessionParams:
    """How much the sensors change from one session to the next (ranges are ``(low, high)``).

    Parameters
    ----------
    arm
        The arm (geometry, dynamics, set points, sample rates, mocap noise); its sensor ranges are
        replaced by the ones below.
    gain_V
        Range of the gain magnitude [V per unit strain].
    flip_probability
        Chance that a channel's sign is reversed in a session [1].
    offset_V
        Range of the offset [V] (before the sign).
    saturation_strain, quadratic
        Ranges of ``ε_s`` [1] and ``c`` [1] of the static nonlinearity.
    play_strain
        Range of the play operator's half-width ``r`` [strain].
    visco_fraction, visco_tau_s
        Ranges of the relaxing fraction ``a`` [1] and its time constant ``τ`` [s].
    drift_V_per_s
        Range of the linear drift magnitude [V/s] (random sign).
    drift_walk_V
        Random-walk drift step [V per sqrt(s)].
    noise_V
        Range of the session's white-noise standard deviation [V].
    adc_lsb_V
        Quantisation step of the recorded voltages [V] (0: none).
    clock_offset_range_s
        Range of the sensor clock's offset magnitude [s] (random sign).
    """

    arm: SensorArmParams = field(default_factory=SensorArmParams)
    gain_V: tuple[float, float] = (6.0, 14.0)
    flip_probability: float = 0.15
    offset_V: tuple[float, float] = (-1.0, 3.0)
    saturation_strain: tuple[float, float] = (0.15, 0.3)
    quadratic: tuple[float, float] = (-1.0, 1.0)
    play_strain: tuple[float, float] = (5e-4, 3e-3)
    visco_fraction: tuple[float, float] = (0.2, 0.5)
    visco_tau_s: tuple[float, float] = (0.1, 0.35)
    drift_V_per_s: tuple[float, float] = (0.0, 1e-3)
    drift_walk_V: float = 5e-4
    noise_V: tuple[float, float] = (1e-3, 4e-3)
    adc_lsb_V: float = 10.0 / 4096
    clock_offset_range_s: tuple[float, float] = (0.02, 0.3)

    def __post_init__(self) -> None:
        if not isinstance(self.arm, SensorArmParams):
            raise ParameterError(f"arm: expected a SensorArmParams, got {type(self.arm).__name__}")
        if not 0.0 <= float(self.flip_probability) <= 1.0:
            raise ParameterError(f"flip_probability: expected a probability in [0, 1], got {self.flip_probability!r}")
        for name in ("gain_V", "saturation_strain", "visco_tau_s", "noise_V"):
            check_positive(name, np.asarray(getattr(self, name)), strict=name != "noise_V")
        for name in ("drift_walk_V", "adc_lsb_V"):
            check_positive(name, np.asarray(getattr(self, name)), strict=False)
        for name in ("gain_V", "offset_V", "saturation_strain", "quadratic", "play_strain", "visco_fraction",
                     "visco_tau_s", "drift_V_per_s", "noise_V", "clock_offset_range_s"):
            lo, hi = getattr(self, name)
            if not hi >= lo:
                raise ParameterError(f"{name}: expected (low, high) with high >= low, got {(lo, hi)}")
        # the remaining checks (visco_fraction < 1, ranges >= 0) are those of SensorArmParams
        self.arm_of_session(0, 0.0)

    def arm_of_session(self, sensor_seed: int, noise_V: float) -> SensorArmParams:
        """The :class:`SensorArmParams` whose sensors are this session's (drawn from ``sensor_seed``)."""
        return replace(self.arm, gain_V=self.gain_V, offset_V=self.offset_V,
                       saturation_strain=self.saturation_strain, quadratic=self.quadratic,
                       play_strain=self.play_strain, visco_fraction=self.visco_fraction,
                       visco_tau_s=self.visco_tau_s, drift_V_per_s=self.drift_V_per_s,
                       drift_walk_V=self.drift_walk_V, noise_V=float(noise_V), sensor_seed=int(sensor_seed),
                       session_offset_V=0.0, clock_offset_range_s=self.clock_offset_range_s)


def simulate_session(params: SessionParams | None = None, duration_s: float = 60.0, *, seed: int,
                     name: str = "", sweep: CalibrationSweep | None = None) -> Recording:
    """One recording session with freshly mounted sensors (see the module docstring).

    Parameters
    ----------
    params
        Settings (default :class:`SessionParams`).
    duration_s
        Length [s]; the arm is straight and still for the first ``params.arm.hold_s`` seconds.
    seed
        Seed of everything drawn for the session: the sensors, the motion, the noise.
    name
        ``metadata["name"]`` (default ``session-seed<seed>``).
    sweep
        A calibration sweep after the still start (:class:`~sensing.sensors.sensorarm.
        CalibrationSweep`; default none).  The session's sensors, noise and the set points after
        the sweep are those of the same seed without it.

    Returns
    -------
    Recording
        As :func:`~sensing.sensors.sensorarm.simulate_sensor_arm` (``/tf/seg<i>``,
        ``/sensors/raw`` [V] on the sensor clock, ``/truth/q`` ...), with the signed, quantised
        voltages; ``metadata["truth"]`` adds ``sign`` (``(4 n,)`` of ±1), ``adc_lsb_V`` and
        ``noise_V``.
    """
    p = SessionParams() if params is None else params
    rng = np.random.default_rng(seed)
    sensor_seed, motion_seed = (int(s) for s in rng.integers(0, 2**31 - 1, size=2))
    noise = float(rng.uniform(*p.noise_V))
    m = p.arm.n_sensors
    sign = np.where(rng.random(m) < float(p.flip_probability), -1.0, 1.0)
    rec = simulate_sensor_arm(p.arm_of_session(sensor_seed, noise), duration_s, seed=motion_seed,
                              name=name or f"session-seed{seed}", sweep=sweep)
    raw = rec[SENSOR_CHANNEL]
    volts = raw.values * sign
    lsb = float(p.adc_lsb_V)
    if lsb > 0:
        volts = lsb * np.round(volts / lsb)
    meta = dict(rec.metadata)
    truth = dict(meta["truth"])
    sensors: dict[str, list[float]] = {k: list(v) for k, v in truth["sensors"].items()}
    for k in ("gain_V", "offset_V", "drift_V_per_s"):
        sensors[k] = (np.asarray(sensors[k]) * sign).tolist()
    truth.update({"sensors": sensors, "sign": sign.tolist(), "adc_lsb_V": lsb, "noise_V": noise})
    meta.update({"truth": truth, "seed": int(seed), "generator": "sensing.sensors.synthetic_sessions.simulate_session",
                 "session_params": {k: v for k, v in asdict(p).items() if k != "arm"}})
    chans = dict(rec.channels)
    chans[SENSOR_CHANNEL] = Channel(raw.t_ns, volts, unit=raw.unit, source=raw.source, fields=raw.fields,
                                    kind=raw.kind)
    return Recording(chans, rec.gaps, meta)


@dataclass(frozen=True, eq=False)
class SessionSet:
    """Seeded training and test sessions (each a :class:`~sensing.Recording`, keyed by name).

    Attributes
    ----------
    train, test
        Name -> recording; names ``train00``, ``train01``, ... and ``test00``, ...
    params
        The :class:`SessionParams` they were drawn with.
    """

    train: Mapping[str, Recording]
    test: Mapping[str, Recording]
    params: SessionParams


def session_set(params: SessionParams | None = None, *, n_train: int = 8, n_test: int = 3,
                duration_s: float = 60.0, seed: int = 0, test_sweep: CalibrationSweep | None = None) -> SessionSet:
    """``n_train`` training and ``n_test`` test sessions, each with its own sensor calibration.

    Parameters
    ----------
    params
        Settings (default :class:`SessionParams`).
    n_train, n_test
        Number of sessions (``n_test`` may be 0).
    duration_s
        Length of every session [s].
    seed
        Seed of the whole set; session seeds are derived from it (a test session never shares a
        seed with a training session).
    test_sweep
        A calibration sweep at the start of every test session (the protocol of a new session;
        default none).  The training sessions, and everything of a test session outside its
        sweep, are the same as without it.

    Returns
    -------
    SessionSet
    """
    for nm, v, lo in (("n_train", n_train, 1), ("n_test", n_test, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ParameterError(f"{nm}: expected an integer >= {lo}, got {v!r}")
    seeds = np.random.SeedSequence(int(seed)).generate_state(n_train + n_test)
    p = SessionParams() if params is None else params
    train = {f"train{i:02d}": simulate_session(p, duration_s, seed=int(seeds[i]), name=f"train{i:02d}")
             for i in range(n_train)}
    test = {f"test{i:02d}": simulate_session(p, duration_s, seed=int(seeds[n_train + i]), name=f"test{i:02d}",
                                             sweep=test_sweep)
            for i in range(n_test)}
    return SessionSet(train=train, test=test, params=p)
