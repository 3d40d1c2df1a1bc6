"""The bundled datasets: small recordings made by softarm's simulator, in the formats a lab records.

Every dataset is a folder with ROS 2 MCAP recordings (uncompressed, so that the bytes do not depend
on a compression library's version), the manifest that maps their topics to softarm's roles
(:mod:`sensing.io.manifest`), the ground truth, and a card (``README.md``: what it is, how it was made,
rates, units, noise, truth and the SHA-256 of every file).  :func:`generate_dataset` makes one
from scratch, deterministically (fixed seeds), so ``softarm simulate NAME --out DIR`` reproduces a
bundled folder (see "Reproduction" below for what that means across CPUs).

=====================  =====================================================================
name                   content
=====================  =====================================================================
``arm001-steps``       001 §IV-B's identification protocol: steps of 300, 600 and 900 ticks
                       on all five actuators, 4 s each, mocap at 100 Hz, commands at 66.7 Hz
``arm001-validation``  a 12 s random-step record (held-out validation)
``arm001-known-load``  a static record with a known 0.2 N force at the tip (``/load/tip``),
                       which fixes the absolute scale of stiffness, damping and gains
``sensorarm``          sessions of the synthetic sensorised 3D arm (:mod:`sensing.sensors.sensorarm`):
                       raw sensor voltages beside mocap, for the curvature regressors
``arm001-contact``     wall contacts and known force pulses (:mod:`sensing.contact.scenario`),
                       with the true external torques and contact events
``sopra_sim``          a SoPrA-like hanging 2-segment trunk with 3 chambers per segment
                       (:mod:`sensing.pipeline.spatial_datasets`): pressure steps and random
                       pressures, mocap of the base and segment ends in a turned world frame
=====================  =====================================================================

The truth arm of the ``arm001-*`` sets is :func:`sysid.model.params.arm_001` (001's identified values):
the plant that identification must recover.

Reproduction: every stored value is rounded to a fixed resolution far below its noise (positions
1 µm, quaternion components 1e-8, angles 1e-7 rad, forces 1e-7 N, voltages stored as float32) before
writing; commands are whole encoder ticks.  On one machine regeneration gives the same bytes.  Across
CPUs it cannot promise that: the simulator's floating-point results may differ in their last bits
(numba, BLAS and libm choose CPU-specific kernels), and a value that lies near a rounding boundary
then rounds to the neighbouring step.  :func:`compare_regenerated` states and checks the portable
guarantee: text files byte for byte, decoded values within one rounding step.  A different softarm
version writes its own version string into the files and so changes their checksums.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Recording
from sysid.errors import DataError, ParameterError
from sysid.fileio import atomic_dir, sha256_file

__all__ = [
    "DatasetInfo",
    "GeneratedDataset",
    "DATASETS",
    "dataset_names",
    "generate_dataset",
    "bundled_root",
    "dataset_folder",
    "card_checksums",
    "verify_dataset",
    "arm_experiments",
    "read_dataset_recording",
    "quantise_recording",
    "compare_regenerated",
    "CARD_NAME",
    "MANIFEST_NAME",
]

CARD_NAME = "README.md"
MANIFEST_NAME = "manifest.toml"
TRUTH_PARAMS_NAME = "truth.toml"

_STEP_AMPLITUDES = (300.0, 600.0, 900.0)
_COMMAND_RATE_HZ = 66.7
_MOCAP_RATE_HZ = 100.0
_POS_NOISE_M = 3e-4
_ROT_NOISE_DEG = 0.3
_DROP_FRACTION = 0.01
_SIM_RTOL, _SIM_ATOL = 1e-8, 1e-10
_LOAD_N = (0.0, 0.2)  # known tip force [N], base frame


# ============================================================================ public types
@dataclass(frozen=True)
class DatasetInfo:
    """A bundled dataset's registry entry.

    Attributes
    ----------
    name
        What ``softarm simulate`` takes.
    title
        One line.
    summary
        A few sentences: what it is for.
    """

    name: str
    title: str
    summary: str
    _build: Callable[[Path], _Card]


@dataclass(frozen=True)
class GeneratedDataset:
    """A dataset folder written by :func:`generate_dataset`.

    Attributes
    ----------
    name : str
    folder : Path
    files : Mapping[str, str]
        File name -> SHA-256 (hex) of every file but the card.
    """

    name: str
    folder: Path
    files: Mapping[str, str]


@dataclass
class _Card:
    """What a builder tells the card writer."""

    what: str
    how: list[str]
    noise: list[str]
    truth: list[str]
    use: list[str]
    roles: dict[str, str]  # file -> what it is


# ============================================================================ quantisation
_DECIMALS_BY_UNIT = {"m": 6, "rad": 7, "rad/s": 6, "N": 7, "N m": 7, "N, N m": 7, "tick": 0}


def quantise_recording(recording: Recording, decimals: Mapping[str, int] | None = None) -> Recording:
    """Round every channel to a fixed resolution (see the module notes on reproduction).

    Pose channels: position to 1e-6 m, quaternion components to 1e-8; other channels by unit
    (``m`` 1e-6, ``rad`` 1e-7, ``rad/s`` 1e-6, ``N`` and ``N m`` 1e-7, ``tick`` whole numbers,
    anything else 1e-7).

    Parameters
    ----------
    recording
        The recording.
    decimals
        Channel name -> decimals, overriding the rules.

    Returns
    -------
    Recording
        The same channels, gaps and metadata with rounded values.
    """
    over = dict(decimals or {})
    chans = {}
    for name, ch in recording.channels.items():
        v = np.array(ch.values)
        for col, dec in enumerate(_column_decimals(ch, over.get(name))):
            v[:, col] = np.round(v[:, col], dec)
        chans[name] = replace(ch, values=v)
    return Recording(chans, recording.gaps, recording.metadata)


def _column_decimals(ch: Channel, override: int | None = None) -> list[int]:
    """Decimals each column of ``ch`` is rounded to by :func:`quantise_recording`."""
    if override is not None:
        return [override] * ch.width
    if ch.kind == "pose" and ch.width >= 7:
        return [6, 6, 6, 8, 8, 8, 8] + [_DECIMALS_BY_UNIT.get(ch.unit, 7)] * (ch.width - 7)
    return [_DECIMALS_BY_UNIT.get(ch.unit, 7)] * ch.width


# ============================================================================ portable comparison
_TEXT_SUFFIXES = (".toml", ".md", ".csv", ".txt")
_NUMERIC_TEXT_SUFFIXES = (".json",)


def compare_regenerated(made: str | Path, bundled: str | Path) -> list[str]:
    """Differences between a regenerated dataset folder and the bundled one that exceed what CPUs may differ by.

    This is the regeneration guarantee, portable by construction: the simulator's floating-point
    results may differ in the last bits between CPUs (numba, BLAS and libm pick different kernels),
    and a value that lies near a rounding boundary of :func:`quantise_recording` may then round to
    the neighbouring step.  So:

    - text files that hold no computed number (``*.toml``, ``*.md`` other than the card) must be
      byte-identical;
    - the card (``README.md``) must be byte-identical except for the SHA-256 column of the
      files that hold simulated values;
    - JSON files: the same structure, strings and integers, and every float within one step of
      their 1e-7 rounding;
    - MCAP recordings, decoded: the same channels, fields, units and message stamps (to 1 ns), and
      every value within one quantisation step of its channel (or one float32 unit in the last
      place for float32 layouts, whichever is larger).

    On one machine the regenerated bytes are identical (a stricter check, not asserted here).

    Parameters
    ----------
    made, bundled
        The regenerated folder and the bundled one.

    Returns
    -------
    list of str
        One line per difference (empty: the folders agree).
    """
    made, bundled = Path(made), Path(bundled)
    names_m = {p.name for p in made.iterdir() if p.is_file()}
    names_b = {p.name for p in bundled.iterdir() if p.is_file()}
    problems = [f"{n}: only in the bundled folder" for n in sorted(names_b - names_m)]
    problems += [f"{n}: only in the regenerated folder" for n in sorted(names_m - names_b)]
    simulated = []
    for name in sorted(names_m & names_b):
        a, b = made / name, bundled / name
        if name == CARD_NAME:
            continue
        if name.endswith(".mcap"):
            simulated.append(name)
            problems += [f"{name}: {p}" for p in _compare_mcap(a, b)]
        elif name.endswith(_NUMERIC_TEXT_SUFFIXES):
            simulated.append(name)
            problems += [f"{name}: {p}" for p in _compare_json(json.loads(a.read_text(encoding="utf-8")),
                                                              json.loads(b.read_text(encoding="utf-8")), "")]
        elif a.read_bytes() != b.read_bytes():
            problems.append(f"{name}: bytes differ (a text file with no computed value must be identical)")
    if CARD_NAME in names_m & names_b:
        masked = [_mask_checksums((d / CARD_NAME).read_text(encoding="utf-8"), simulated) for d in (made, bundled)]
        if masked[0] != masked[1]:
            problems.append(f"{CARD_NAME}: the card differs beyond the checksums of {', '.join(simulated) or 'no file'}")
    return problems


def _mask_checksums(card: str, names: Sequence[str]) -> str:
    out = []
    for line in card.splitlines():
        m = _ROW.match(line)
        if m and m.group(1) in names:
            line = line.replace(m.group(3), "<sha256>")
        out.append(line)
    return "\n".join(out)


def _compare_json(a: Any, b: Any, where: str) -> list[str]:
    if isinstance(a, float) or isinstance(b, float):
        ok = (isinstance(a, (int, float)) and isinstance(b, (int, float))
              and (a == b or abs(a - b) <= _ONE_STEP * 1e-7 * max(1.0, abs(b))))
        return [] if ok else [f"{where or '/'}: {a!r} against {b!r} (more than one 1e-7 rounding step)"]
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{where or '/'}: keys {sorted(set(a) ^ set(b))} in only one of them"]
        return [p for k in a for p in _compare_json(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where or '/'}: {len(a)} items against {len(b)}"]
        return [p for i, (x, y) in enumerate(zip(a, b)) for p in _compare_json(x, y, f"{where}/{i}")]
    return [] if a == b else [f"{where or '/'}: {a!r} against {b!r}"]


# A value half a step from a rounding boundary can round either way on two CPUs: one step apart.  The
# allowance on top (1e-6 of a step) covers the decimal step's own binary representation error.
_ONE_STEP = 1.0 + 1e-6


def _compare_mcap(a: Path, b: Path) -> list[str]:
    from sensing.io.mcap_io import read_mcap

    ra, rb = read_mcap(a), read_mcap(b)
    problems = []
    if set(ra.channels) != set(rb.channels):
        return [f"channels {sorted(set(ra.channels) ^ set(rb.channels))} in only one of them"]
    for name in sorted(ra.channels):
        ca, cb = ra.channels[name], rb.channels[name]
        if (ca.fields, ca.unit, ca.kind) != (cb.fields, cb.unit, cb.kind):
            problems.append(f"{name}: fields, unit or kind differ")
            continue
        if ca.t_ns.shape != cb.t_ns.shape or np.any(np.abs(ca.t_ns - cb.t_ns) > 1):
            problems.append(f"{name}: message stamps differ")
            continue
        va, vb = np.asarray(ca.values, float), np.asarray(cb.values, float)
        if not np.array_equal(np.isnan(va), np.isnan(vb)):
            problems.append(f"{name}: missing values at different places")
            continue
        step = 10.0 ** -np.asarray(_column_decimals(cb), float)
        f32 = np.spacing(np.abs(vb).astype(np.float32)).astype(float)
        tol = _ONE_STEP * np.maximum(step[None, :], f32)
        bad = np.abs(va - vb) > tol
        if np.any(bad & ~np.isnan(va)):
            k = np.nanargmax(np.where(bad, np.abs(va - vb) / tol, np.nan))
            i, j = np.unravel_index(k, va.shape)
            problems.append(f"{name}: {ca.fields[j] if ca.fields else j} differs by {abs(va[i, j] - vb[i, j]):.3g} "
                            f"at sample {i} (more than one quantisation step, {tol[i, j]:.3g})")
    return problems


# ============================================================================ helpers
def _manifest_001(load: bool = False) -> str:
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Manifest, Units

    man = Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(5)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(6)),
        loads=(LoadRole(name="tip", channel="/load/tip", fields=("fx", "fy", "fz"), segment=5,
                        arc_length_m=0.063),) if load else (),
        units=Units(position="m", up_axis="z"),
        arm=ArmGeometry(n_segments=5, lengths_m=(0.063,) * 5),
    )
    return man.to_toml()


def _truth_toml(params: Any, extra: Mapping[str, Any]) -> str:
    return params.to_toml(extra={"dataset": dict(extra)})


def _mocap_run(truth: Any, t_u: np.ndarray, u: np.ndarray, duration: float, seed: int, *,
               q0: np.ndarray | None = None, external: Sequence[Any] = (),
               extra: Mapping[str, Channel] | None = None) -> tuple[Recording, Any]:
    """Simulate ``truth`` and record it as mocap + commands (+ the true q at the mocap times)."""
    from sensing.mocap.synthetic import mocap_recording
    from sysid.simulate.integrator import simulate

    sim = simulate(truth, t_u, u, duration, output_rate_hz=1000.0, q0=q0, external=external,
                   rtol=_SIM_RTOL, atol=_SIM_ATOL)
    idx = np.arange(0, sim.t.size, int(round(1000.0 / _MOCAP_RATE_HZ)))
    t_ns = np.round(sim.t[idx] * 1e9).astype(np.int64)
    chans = {"/truth/q": Channel(t_ns, sim.q[idx], unit="rad", source="simulator",
                                 fields=tuple(f"q{i + 1}" for i in range(truth.n_segments)))}
    chans.update(extra or {})
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, mocap_rate_hz=_MOCAP_RATE_HZ, command_rate_hz=None,
                          pos_noise_m=_POS_NOISE_M, rot_noise_deg=_ROT_NOISE_DEG, drop_fraction=_DROP_FRACTION,
                          seed=seed, extra_channels=chans, command_unit="tick")
    return rec, sim


def _write_mcap(rec: Recording, path: Path, layout: Mapping[str, str] | None = None) -> None:
    from sensing.io.mcap_io import write_mcap

    # one chunk: small generated files that tests read often (reading many 1-s chunks costs about 2x)
    write_mcap(quantise_recording(rec), path, compression="none", layout=layout, chunk_duration_s=None)


_MOCAP_NOISE_LINES = [
    f"motion capture at {_MOCAP_RATE_HZ:g} Hz: position noise {_POS_NOISE_M * 1e3:g} mm (1 sigma per axis), "
    f"orientation noise {_ROT_NOISE_DEG:g}° (1 sigma per axis, a random body rotation), "
    f"{100 * _DROP_FRACTION:g} % of the frames of every body dropped at random (absent messages, "
    "listed as gaps)",
    "commands: exact, whole encoder ticks",
    "`/truth/q`: the simulator's noiseless curvatures at the mocap times (not for fitting; for checks)",
]

_ARM001_TRUTH = [
    "the arm of 001 (`sysid.model.params.arm_001()`, also in `truth.toml`): 5 segments, L = 0.063 m, "
    "mu = 0.034 kg, k = 0.56 N m/rad, d = 0.1066 N m s/rad, alpha = 1e-3 [0.16, 0.24, 0.2, 0.25, 0.23] "
    "N m/tick, gamma = [0.1, 0.25, 0.1, 0.1, 0.1] s, level plane (no gravity), no dead time",
    "mocap world = the arm's base frame (z up, the arm in the x-y plane, straight along +x)",
]


# ============================================================================ builders
def _build_steps(out: Path) -> _Card:
    from sysid.model.params import arm_001
    from sysid.simulate.integrator import step_commands

    truth = arm_001()
    roles = {}
    for k, amp in enumerate(_STEP_AMPLITUDES):
        t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=_COMMAND_RATE_HZ, m=5)
        rec, _ = _mocap_run(truth, t_u, u, 4.0, seed=1000 + k)
        name = f"step_{int(amp)}.mcap"
        _write_mcap(rec, out / name)
        roles[name] = f"step of {amp:g} ticks on all actuators at t = 0.5 s (first command sample at or after it)"
    (out / MANIFEST_NAME).write_text(_manifest_001(), encoding="utf-8")
    (out / TRUTH_PARAMS_NAME).write_text(_truth_toml(truth, {
        "name": "arm001-steps", "seeds": [1000, 1001, 1002], "step_time_s": 0.5, "duration_s": 4.0,
        "amplitudes_tick": list(_STEP_AMPLITUDES), "command_rate_hz": _COMMAND_RATE_HZ,
        "mocap_rate_hz": _MOCAP_RATE_HZ, "position_noise_m": _POS_NOISE_M, "rotation_noise_deg": _ROT_NOISE_DEG,
        "drop_fraction": _DROP_FRACTION}), encoding="utf-8")
    roles[MANIFEST_NAME] = "manifest: `/commands` fields 0-4 -> command/0-4 [tick], `/tf/base`, `/tf/end1..5` -> frame/0-5"
    roles[TRUTH_PARAMS_NAME] = "the truth arm (softarm params.toml format) and the generation settings"
    return _Card(
        what="The identification experiments of 001 §IV-B, simulated: for each of three records a step "
             "input of 300, 600 or 900 encoder ticks is injected into all five actuators of 001's arm.",
        how=["`sysid.simulate.integrator.step_commands(A, t_step=0.5, duration=4.0, rate_hz=66.7)` for A in 300, 600, 900",
             "`sysid.simulate.integrator.simulate(arm_001(), ...)` from rest (rtol 1e-8), output at 1 kHz",
             "`sensing.mocap.synthetic.mocap_recording` (seeds 1000, 1001, 1002) turns the segment-end frames into "
             "noisy TF poses at 100 Hz", "`sensing.io.write_mcap(..., compression='none')`"],
        noise=list(_MOCAP_NOISE_LINES), truth=list(_ARM001_TRUTH),
        use=["fit: `softarm fit step_*.mcap --manifest manifest.toml --out fit/` (with the known-load record to fix "
             "the absolute scale)", "Python: `sensing.pipeline.datasets.arm_experiments(folder)`"],
        roles=roles,
    )


def _build_validation(out: Path) -> _Card:
    from sysid.identify.output_error import rest_state
    from sysid.model.params import arm_001
    from sysid.simulate.integrator import random_steps

    truth = arm_001()
    t_u, u = random_steps(12.0, _COMMAND_RATE_HZ, 0.75, -900.0, 900.0, 5, seed=2000)
    u = np.round(u)  # encoder ticks are whole numbers
    rec, _ = _mocap_run(truth, t_u, u, 12.0, seed=2001, q0=rest_state(truth, u[0]))
    _write_mcap(rec, out / "random_steps.mcap")
    (out / MANIFEST_NAME).write_text(_manifest_001(), encoding="utf-8")
    (out / TRUTH_PARAMS_NAME).write_text(_truth_toml(truth, {
        "name": "arm001-validation", "command_seed": 2000, "mocap_seed": 2001, "duration_s": 12.0,
        "hold_s": 0.75, "levels_tick": [-900.0, 900.0], "command_rate_hz": _COMMAND_RATE_HZ,
        "mocap_rate_hz": _MOCAP_RATE_HZ}), encoding="utf-8")
    return _Card(
        what="A 12 s held-out validation record of 001's arm: every 0.75 s all five actuators jump to new "
             "independent random levels (uniform in [-900, 900] ticks, whole ticks).",
        how=["`sysid.simulate.integrator.random_steps(12.0, 66.7, 0.75, -900, 900, 5, seed=2000)`, rounded to whole ticks",
             "simulated from rest in the equilibrium of the first command (`sysid.identify.output_error.rest_state`)",
             "`sensing.mocap.synthetic.mocap_recording` (seed 2001), 100 Hz, then MCAP without compression"],
        noise=list(_MOCAP_NOISE_LINES), truth=list(_ARM001_TRUTH),
        use=["validate: `softarm validate fit/params.toml random_steps.mcap --manifest manifest.toml`",
             "a contact-free record: the observer's noise floor (contact thresholds)"],
        roles={"random_steps.mcap": "12 s of random steps", MANIFEST_NAME: "manifest (as arm001-steps)",
               TRUTH_PARAMS_NAME: "the truth arm and the generation settings"},
    )


def _build_known_load(out: Path) -> _Card:
    from sysid.identify.output_error import rest_state
    from sysid.model.params import arm_001
    from sysid.simulate.contact import PointForcePulse

    truth = arm_001()
    duration = 3.0
    t_u = np.arange(int(math.floor(duration * _COMMAND_RATE_HZ + 1e-9)) + 1) / _COMMAND_RATE_HZ
    u = np.zeros((t_u.size, 5))
    f = np.asarray(_LOAD_N)
    point = (4, 0.063)
    q0 = rest_state(truth, u[0], f, point)
    pulse = PointForcePulse(segment=point[0], s=point[1], t_start=0.0, t_end=math.inf, force=tuple(f))
    t_load = np.arange(int(round(duration * _MOCAP_RATE_HZ)) + 1) / _MOCAP_RATE_HZ
    load = Channel(np.round(t_load * 1e9).astype(np.int64),
                   np.tile([f[0], f[1], 0.0, 0.0, 0.0, 0.0], (t_load.size, 1)), unit="N, N m",
                   source="/load/tip", fields=("fx", "fy", "fz", "tx", "ty", "tz"))
    rec, _ = _mocap_run(truth, t_u, u, duration, seed=3000, q0=q0, external=(pulse,),
                        extra={"/load/tip": load})
    _write_mcap(rec, out / "known_load.mcap", layout={"/load/tip": "WrenchStamped"})
    (out / MANIFEST_NAME).write_text(_manifest_001(load=True), encoding="utf-8")
    (out / TRUTH_PARAMS_NAME).write_text(_truth_toml(truth, {
        "name": "arm001-known-load", "mocap_seed": 3000, "duration_s": duration, "load_N": list(f),
        "load_segment": 5, "load_arc_length_m": 0.063, "q_static_rad": np.round(q0, 9).tolist()}), encoding="utf-8")
    return _Card(
        what="A static record of 001's arm with all commands at zero and a known constant force of "
             "(0, 0.2) N (base frame) at the tip (end of segment 5), e.g. a calibrated weight over a pulley. "
             "On a level plane the step records fix only the ratios of stiffness, damping and gains; this "
             "record fixes their absolute scale.",
        how=["the static equilibrium under the load (`sysid.identify.output_error.rest_state`) is the initial state; "
             "`simulate` with a `PointForcePulse` acting throughout confirms it stays there",
             "`/load/tip`: `geometry_msgs/WrenchStamped` at 100 Hz holding the applied force (exact: a known "
             "weight, not a noisy sensor)", "`sensing.mocap.synthetic.mocap_recording` (seed 3000)"],
        noise=list(_MOCAP_NOISE_LINES) + ["`/load/tip`: noise-free (the known load)"],
        truth=list(_ARM001_TRUTH) + [f"static curvatures under the load: {np.round(q0, 5).tolist()} rad"],
        use=["fit together with arm001-steps; the manifest's `[load.tip]` names the application point "
             "(segment 5, arc length 0.063 m)"],
        roles={"known_load.mcap": "3 s at rest under the known tip load",
               MANIFEST_NAME: "manifest with `[load.tip]` -> load/tip (segment 5 at 0.063 m)",
               TRUTH_PARAMS_NAME: "the truth arm, the load and the static curvatures"},
    )


_SENSOR_SESSIONS = (("train_a", 25.0, 11), ("train_b", 25.0, 12), ("test", 15.0, 13))


def _sensor_params() -> Any:
    from sensing.sensors.sensorarm import SensorArmParams

    return SensorArmParams(mocap_rate_hz=60.0, sensor_rate_hz=100.0)


def _build_sensorarm(out: Path) -> _Card:
    from dataclasses import asdict

    from sensing.sensors.sensorarm import simulate_sensor_arm

    p = _sensor_params()
    roles = {}
    truth: dict[str, Any] = {"format": "softarm.sensorarm_truth", "format_version": 1, "params": asdict(p),
                             "sessions": {}}
    for name, dur, seed in _SENSOR_SESSIONS:
        rec = simulate_sensor_arm(p, dur, seed=seed, name=name)
        chans = {}
        for k, ch in rec.channels.items():
            if k == "/truth/tip" or (k == "/truth/q" and name != "test"):
                continue  # kept small: the tip follows from q, and training uses mocap as a lab would
            if k.startswith("/tf/"):
                ch = replace(ch, source="/tf")  # one TFMessage per stamp on /tf
            chans[k] = ch
        rec = Recording(chans, rec.gaps, rec.metadata)
        _write_mcap(rec, out / f"{name}.mcap", layout={"/sensors/raw": "Float32MultiArray"})
        roles[f"{name}.mcap"] = f"{dur:g} s session (seed {seed})" + (", held out for testing" if name == "test" else "")
        sensors = rec.metadata["truth"]["sensors"]
        truth["sessions"][name] = {"seed": seed, "duration_s": dur,
                                   "clock_offset_s": _rounded(float(rec.metadata["truth"]["clock_offset_s"])),
                                   "offset_V": _rounded(list(sensors["offset_V"]))}
        truth["sensors"] = {k: _rounded(list(v)) for k, v in sensors.items() if k != "offset_V"}
    from sensing.io.manifest import ArmGeometry, FrameRole, Manifest, Units

    man = Manifest(sensors=("/sensors/raw",),
                   frames=tuple(FrameRole(index=j, channel=f"/tf/seg{j}") for j in range(1, p.n_segments + 1)),
                   units=Units(position="m", up_axis="z"),
                   arm=ArmGeometry(n_segments=p.n_segments, lengths_m=(p.length_m,) * p.n_segments))
    (out / MANIFEST_NAME).write_text(man.to_toml(), encoding="utf-8")
    (out / "truth.json").write_text(json.dumps(truth, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    roles[MANIFEST_NAME] = "manifest: `/sensors/raw` -> sensor/0, `/tf/seg1..3` -> frame/1..3 (base = mocap world)"
    roles["truth.json"] = "simulator settings, per-session sensor-clock offsets and the sensors' true parameters"
    return _Card(
        what="Sessions of the synthetic sensorised 3D PCC arm of `sensing.sensors.sensorarm` (a documented test "
             "fixture, not a model of a particular skin): three segments with four resistive sensors each "
             "(hysteresis, viscoelastic lag, saturation, drift, noise) beside motion capture of the segment "
             "ends, moving through random set points held 3 s with lightly damped dynamics.",
        how=["`sensing.sensors.sensorarm.simulate_sensor_arm(SensorArmParams(mocap_rate_hz=60, sensor_rate_hz=100), "
             "duration, seed=...)` for the sessions train_a (25 s, seed 11), train_b (25 s, seed 12), test "
             "(15 s, seed 13); the sensors themselves come from `sensor_seed = 0` (the same skin in every session)",
             "`/tf/seg<i>` written as TF (`/tf` topic), `/sensors/raw` as `std_msgs/Float32MultiArray`"],
        noise=["sensors at 100 Hz on their own clock, offset from the mocap clock by 40-150 ms (sign random; "
               "the true offsets are in truth.json): white noise 2 mV, drift, hysteresis and lag",
               "mocap at 60 Hz: 0.1 mm position noise, 0.5 mrad orientation noise (1 sigma)"],
        truth=["`/truth/q` (test session only): the noiseless configuration (dx_i, dy_i, dL_i) [m] of "
               "000's improved parametrisation at the mocap times", "geometry: L0 = 0.10 m, sensor radius d = 0.01 m per "
               "segment", "`/command/q_ref`: the set points"],
        use=["train a curvature regressor on train_a + train_b, test it on test: "
             "`softarm train-sensor`, `softarm estimate` (lengths 0.1 m, radius 0.01 m)"],
        roles=roles,
    )


def _build_contact(out: Path) -> _Card:
    from sensing.contact.scenario import (
        TRUTH_PREFIX,
        scenario_manifest,
        scenario_recording,
        simulate_scenario,
        wall_and_pulses,
    )
    from sysid.identify.output_error import rest_state
    from sysid.model.params import arm_001
    from sysid.simulate.contact import Wall

    truth = arm_001()
    duration = 13.0
    free_s = 5.0  # contact-free lead-in: the thresholds' calibration stretch
    scen = wall_and_pulses(truth, duration_s=duration, period_s=4.0, free_s=free_s, seed=4000)
    u = np.round(scen.u)  # whole encoder ticks, simulated as recorded
    scen = replace(scen, u=u, q0=rest_state(truth, u[0]))
    run = simulate_scenario(scen, rtol=_SIM_RTOL, atol=_SIM_ATOL)
    rec = scenario_recording(run, mocap_rate_hz=_MOCAP_RATE_HZ, drop_fraction=_DROP_FRACTION,
                             truth_rate_hz=_MOCAP_RATE_HZ, seed=4001)
    keep = {k: c for k, c in rec.channels.items()
            if not (k == f"{TRUTH_PREFIX}/qd" or (k.startswith(f"{TRUTH_PREFIX}/contact/") and k.endswith("/point")))}
    rec = Recording(keep, rec.gaps, rec.metadata)
    wall = next(e for e in scen.external if isinstance(e, Wall))
    pulses = [e for e in scen.external if not isinstance(e, Wall)]
    pulse_s = pulses[0].t_end - pulses[0].t_start if pulses else 0.0
    _write_mcap(rec, out / "contact.mcap")
    (out / MANIFEST_NAME).write_text(scenario_manifest(truth), encoding="utf-8")
    events = {
        "format": "softarm.contact_truth", "format_version": 1, "scenario": scen.name,
        "segment_numbering": "1-based",
        "contacts": [{"column": k, "kind": kind, "segment": seg + 1, "arc_length_m": s}
                     for k, (kind, seg, s) in enumerate(run.contacts)],
        "events": [_rounded(c.to_dict()) for c in run.truth],
    }
    (out / "truth.json").write_text(json.dumps(events, indent=2) + "\n", encoding="utf-8")
    (out / TRUTH_PARAMS_NAME).write_text(_truth_toml(truth, {"name": "arm001-contact", "scenario_seed": 4000,
                                                            "mocap_seed": 4001, "duration_s": duration,
                                                            "contact_free_s": free_s}),
                                         encoding="utf-8")
    n_pulse = sum(1 for c in run.truth if c.kind == "pulse")
    n_wall = sum(1 for c in run.truth if c.kind == "wall")
    return _Card(
        what=f"001's arm moving freely, then driven by random steps into a compliant wall every 4 s, with known "
             f"force pulses at segment ends in between: {n_wall} wall contacts and {n_pulse} pulses in "
             f"{duration:g} s (the first contact-free stretch calibrates thresholds).  For the contact observer and "
             "the event detector.",
        how=[f"`sensing.contact.scenario.wall_and_pulses(arm_001(), duration_s={duration:g}, period_s=4, "
             f"free_s={free_s:g}, seed=4000)` "
             f"(wall {wall.stiffness:g} N/m, damping {wall.damping:g} N s/m, friction {wall.friction:g}; pulses "
             f"{pulse_s:g} s), its commands rounded to whole ticks",
             "`simulate_scenario` (rtol 1e-8), `scenario_recording` (mocap seed 4001, truth at 100 Hz)"],
        noise=list(_MOCAP_NOISE_LINES[:2]),
        truth=list(_ARM001_TRUTH) + [
            f"`{TRUTH_PREFIX}/q`: the noiseless curvatures at 100 Hz",
            f"`{TRUTH_PREFIX}/tau_ext`: the true generalised external torque J^T f [N m]",
            f"`{TRUTH_PREFIX}/contact/<k>/force`: each contact's force [N] (base frame; contact k's segment "
            "and arc length in truth.json)", "`truth.json`: the true contact events (start, end, peak force)"],
        use=[f"observe: `softarm observe fit/params.toml contact.mcap --manifest manifest.toml --free 0:{free_s:g}`; "
             "compare the events with truth.json (its times count from the simulation's start, the stamps' zero)"],
        roles={"contact.mcap": f"{duration:g} s with wall contacts and force pulses, plus the ground truth channels",
               MANIFEST_NAME: "manifest (commands and frames)", "truth.json": "the true contact events",
               TRUTH_PARAMS_NAME: "the truth arm"},
    )


def _build_sopra(out: Path) -> _Card:
    from sensing.pipeline.spatial_datasets import build_sopra_sim

    return _Card(**build_sopra_sim(out, _write_mcap))


def _rounded(obj: Any) -> Any:
    if isinstance(obj, float):
        return float(np.round(obj, 7)) if math.isfinite(obj) else obj
    if isinstance(obj, Mapping):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v) for v in obj]
    return obj


# ============================================================================ registry
DATASETS: dict[str, DatasetInfo] = {
    d.name: d for d in (
        DatasetInfo("arm001-steps", "001's step experiments (300/600/900 ticks)",
                    "Identification records of 001's five-segment arm: all-actuator steps, mocap and commands.",
                    _build_steps),
        DatasetInfo("arm001-validation", "12 s of random steps (held out)",
                    "A validation record of 001's arm that no fit uses.", _build_validation),
        DatasetInfo("arm001-known-load", "static record under a known tip force",
                    "Fixes the absolute scale of stiffness, damping and gains.", _build_known_load),
        DatasetInfo("sensorarm", "sensorised 3D arm sessions (raw sensors + mocap)",
                    "Training and test sessions for the sensor-to-curvature regressors.", _build_sensorarm),
        DatasetInfo("arm001-contact", "wall contacts and force pulses with true external torques",
                    "For the contact observer and event detection.", _build_contact),
        DatasetInfo("sopra_sim", "SoPrA-like hanging 3D trunk: pressure steps and random pressures",
                    "Identification and validation records of a spatial arm (manifest [arm] model = \"spatial\").",
                    _build_sopra),
    )
}
"""Every bundled dataset by name."""


def dataset_names() -> list[str]:
    """Names of the bundled datasets, in the order of :data:`DATASETS`."""
    return list(DATASETS)


def _info(name: str) -> DatasetInfo:
    try:
        return DATASETS[name]
    except KeyError as err:
        raise ParameterError(
            f"unknown dataset {name!r}; the datasets are {', '.join(DATASETS)} (softarm simulate --list)"
        ) from err


# ============================================================================ generation and card
def generate_dataset(name: str, out_dir: str | Path, *, force: bool = False) -> GeneratedDataset:
    """Make dataset ``name`` in the folder ``out_dir`` (atomically; never replaces one without ``force``).

    Parameters
    ----------
    name
        One of :func:`dataset_names`.
    out_dir
        The folder to create (``datasets/<name>`` regenerates the bundled copy).
    force
        Replace an existing folder (only once the new one is complete).

    Returns
    -------
    GeneratedDataset

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    info = _info(name)
    out = Path(out_dir)
    with atomic_dir(out, force=force) as tmp:
        card = info._build(tmp)
        files = {p.name: sha256_file(p) for p in sorted(tmp.iterdir()) if p.is_file() and p.name != CARD_NAME}
        (tmp / CARD_NAME).write_text(_card_text(info, card, tmp, files), encoding="utf-8")
    return GeneratedDataset(name=name, folder=out, files=files)


def _channel_rows(folder: Path) -> list[str]:
    from sensing.io.mcap_io import mcap_summary

    rows = []
    for p in sorted(folder.glob("*.mcap")):
        import contextlib
        import io

        with contextlib.redirect_stderr(io.StringIO()):
            topics = mcap_summary(p)
        for t in topics:
            rate = "-" if not math.isfinite(t.rate_hz) else f"{t.rate_hz:.4g}"
            rows.append(f"| `{p.name}` | `{t.topic}` | `{t.message_type}` | {t.count} | {rate} |")
    return rows


def _units_rows(folder: Path) -> list[str]:
    rows = []
    for p in sorted(folder.glob("*.mcap")):
        specs = _stored_specs(p)
        for name, spec in specs.items():
            fields = ", ".join(spec["fields"])
            if len(fields) > 60:
                fields = fields[:57] + "..."
            rows.append(f"| `{p.name}` | `{name}` | {spec['unit'] or '-'} | {fields} |")
    return rows


def _stored_specs(path: Path) -> dict[str, Any]:
    """Channel specs from the file's ``softarm.recording`` metadata record."""
    from mcap.reader import make_reader

    from sensing.io.mcap_io import METADATA_RECORD

    with open(path, "rb") as fh:
        for rec in make_reader(fh).iter_metadata():
            if rec.name == METADATA_RECORD:
                return json.loads(rec.metadata["channels"])
    return {}


def _card_text(info: DatasetInfo, card: _Card, folder: Path, files: Mapping[str, str]) -> str:
    import sysid

    lines = [f"# {info.name}: {info.title}", "", card.what, "",
             "## Regenerate", "", "```", f"softarm simulate {info.name} --out datasets/{info.name} --force", "```",
             "", f"Made by softarm {sysid.__version__}.  On one machine the same command gives the same bytes "
             "(the checksums below).  On another CPU the text files come out byte for byte and every recorded "
             "value within one step of the resolution it is rounded to (see `sensing/pipeline/datasets.py`, "
             "`compare_regenerated`), because simulated values may differ in their last bits between CPUs.", "",
             "## How it was generated", ""]
    lines += [f"- {h}" for h in card.how]
    lines += ["", "## Rates, units and noise", ""]
    lines += [f"- {x}" for x in card.noise]
    lines += ["", "| file | topic | type | messages | rate [Hz] |", "|---|---|---|---|---|"]
    lines += _channel_rows(folder)
    lines += ["", "| file | channel | unit | fields |", "|---|---|---|---|"]
    lines += _units_rows(folder)
    lines += ["", "## Ground truth", ""]
    lines += [f"- {x}" for x in card.truth]
    lines += ["", "## Use", ""]
    lines += [f"- {x}" for x in card.use]
    lines += ["", "## Files", "", "| file | what | bytes | sha256 |", "|---|---|---|---|"]
    for fname, digest in files.items():
        size = (folder / fname).stat().st_size
        lines.append(f"| `{fname}` | {card.roles.get(fname, '')} | {size} | `{digest}` |")
    return "\n".join(lines) + "\n"


_ROW = re.compile(r"^\|\s*`([^`]+)`\s*\|.*\|\s*(\d+)\s*\|\s*`([0-9a-f]{64})`\s*\|\s*$")


def card_checksums(card: str | Path) -> dict[str, str]:
    """File name -> SHA-256 listed in a dataset card (its "Files" table).

    Parameters
    ----------
    card
        The card's text, or the path of a card file.
    """
    text = Path(card).read_text(encoding="utf-8") if isinstance(card, Path) else card
    out = {}
    for line in text.splitlines():
        m = _ROW.match(line)
        if m:
            out[m.group(1)] = m.group(3)
    return out


def verify_dataset(folder: str | Path) -> list[str]:
    """Problems of a dataset folder against its card: missing, extra or changed files (empty: all good)."""
    folder = Path(folder)
    card = folder / CARD_NAME
    if not card.is_file():
        return [f"{folder}: no {CARD_NAME} (dataset card)"]
    listed = card_checksums(card)
    problems = []
    present = {p.name for p in folder.iterdir() if p.is_file() and p.name != CARD_NAME}
    for fname, digest in listed.items():
        p = folder / fname
        if not p.is_file():
            problems.append(f"{fname}: listed in the card but missing")
        elif sha256_file(p) != digest:
            problems.append(f"{fname}: sha256 differs from the card")
    problems += [f"{fname}: not listed in the card" for fname in sorted(present - set(listed))]
    return problems


# ============================================================================ locating and reading
def bundled_root() -> Path | None:
    """The ``datasets/`` folder beside the package (a source checkout), or None when absent."""
    root = Path(__file__).resolve().parents[2] / "datasets"
    return root if (root / CARD_NAME).is_file() else None


def dataset_folder(name: str, root: str | Path | None = None) -> Path:
    """The folder of dataset ``name`` under ``root`` (default :func:`bundled_root`).

    Raises
    ------
    DataError
        If it is not there (the message says how to make it).
    """
    _info(name)
    base = Path(root) if root is not None else bundled_root()
    folder = None if base is None else base / name
    if folder is None or not (folder / CARD_NAME).is_file():
        where = "the bundled datasets folder is missing" if base is None else f"{base / name} is missing"
        raise DataError(f"dataset {name!r}: {where}; make it with 'softarm simulate {name} --out DIR' "
                        "and pass that folder")
    return folder


def read_dataset_recording(folder: str | Path, file: str, *, manifest: bool = True) -> Recording:
    """One recording of a dataset folder.

    Parameters
    ----------
    folder
        The dataset folder.
    file
        Recording file name in it.
    manifest
        Apply the folder's manifest (channels renamed to their roles: ``command/<i>``,
        ``frame/<j>``, ...; unmapped channels such as the ``/truth/...`` ones are left out), or
        read every channel under its topic name (``False``).
    """
    from sensing.io import read_recording

    folder = Path(folder)
    return read_recording(folder / file, manifest=folder / MANIFEST_NAME) if manifest else read_recording(folder / file)


def arm_experiments(folder: str | Path, files: Sequence[str] | None = None, *, lengths: Sequence[float] | None = None,
                    ) -> tuple[list[Any], list[tuple[np.ndarray, np.ndarray]]]:
    """Experiments and exact command records of a dataset folder's recordings, ready for identification.

    A convenience over :func:`sensing.pipeline.load.load_experiments` (the path ``softarm fit`` takes):
    each recording is read with the folder's manifest, turned into experiments (mocap -> q, RTS
    smoother for q', q''), given its known load as ``f_ext`` (a ``load/<name>`` channel; the
    manifest says where it acts) and its commands on their own clock (for
    :meth:`sysid.identify.arm.ArmIdentifier.fit` ``commands=``).

    Parameters
    ----------
    folder
        A dataset folder (``dataset_folder("arm001-steps")``) or any folder with a manifest.
    files
        Recording file names (default: every ``*.mcap``, sorted).
    lengths : (n,) [m]
        Segment lengths (default: the manifest's ``[arm] lengths_m``).

    Returns
    -------
    experiments : list of sysid.Experiment
    commands : list of (t_u (N_u,) [s], u (N_u, m))
    """
    from sensing.pipeline.load import load_experiments

    folder = Path(folder)
    names = list(files) if files is not None else sorted(p.name for p in folder.glob("*.mcap"))
    if not names:
        raise DataError(f"{folder}: no .mcap recordings")
    data = load_experiments([folder / n for n in names], folder / MANIFEST_NAME, lengths=lengths,
                            names=[Path(n).stem for n in names])
    return list(data.experiments), list(data.commands)
