"""Known loads: the axes their force is declared in, the point from ``header.frame_id``, and the
scale a load fixes.

The recordings come from the simulator: a constant 0.2 N force at the tip of a two-segment arm
(its equilibrium known, :func:`sysid.identify.output_error.rest_state`), seen by mocap in a world
turned by 35 degrees about z, so that world and base axes differ.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Manifest, Units
from sensing.io.recording import Channel, Recording
from sensing.pipeline import FitSettings, arm_guess, fit_arm, load_experiments
from sysid.errors import DataError, ParameterError
from sysid.identify.output_error import rest_state
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.contact import PointForcePulse
from sysid.simulate.integrator import simulate, step_commands

TRUTH = ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation("segment_torque", gain=[1.6e-4, 2.4e-4], gamma=[0.1, 0.25], command_unit="tick"),
                  name="two-segment test arm")
COMMANDS = tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2))
FRAMES = tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3))
ARM = ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063))
F_BASE = np.array([0.0, 0.2])  # the force in the base frame [N]
TURN = Rotation.from_euler("z", 35.0, degrees=True)  # world <- base


def manifest(**load) -> Manifest:
    role = LoadRole(name="tip", channel="/load/tip", fields=("fx", "fy", "fz"), **load)
    return Manifest(commands=COMMANDS, frames=FRAMES, units=Units(position="m", up_axis="z"), arm=ARM, loads=(role,))


def turned(rec: Recording) -> Recording:
    """The recording seen from the world turned by :data:`TURN` (poses only)."""
    chans = {}
    for name, ch in rec.channels.items():
        v = np.array(ch.values)
        if ch.kind == "pose":
            v[:, :3] = TURN.apply(v[:, :3])
            v[:, 3:7] = (TURN * Rotation.from_quat(v[:, 3:7])).as_quat()
        chans[name] = Channel(ch.t_ns, v, unit=ch.unit, source=ch.source, fields=ch.fields, kind=ch.kind)
    return Recording(chans, rec.gaps, dict(rec.metadata))


def with_load(rec: Recording, values: np.ndarray, frame_id: str | None = None) -> Recording:
    t_ns = rec["/tf/base"].t_ns
    chans = dict(rec.channels)
    chans["/load/tip"] = Channel(t_ns, values, unit="N", source="/load/tip", fields=("fx", "fy", "fz"))
    meta = dict(rec.metadata)
    if frame_id is not None:
        meta["frame_ids"] = {"/load/tip": frame_id}
    return Recording(chans, rec.gaps, meta)


@pytest.fixture(scope="module")
def held():
    """2 s at rest under the force: the noisy recording and a noise-free twin (true orientations)."""
    from sensing.mocap.synthetic import mocap_recording

    t_u = np.arange(134) / 66.7
    u = np.zeros((t_u.size, 2))
    q0 = rest_state(TRUTH, u[0], F_BASE, (1, 0.063))
    pulse = PointForcePulse(segment=1, s=0.063, t_start=0.0, t_end=math.inf, force=tuple(F_BASE))
    sim = simulate(TRUTH, t_u, u, 2.0, output_rate_hz=1000.0, q0=q0, external=(pulse,), rtol=1e-8, atol=1e-10)
    noisy = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=3, command_unit="tick")
    clean = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=3, command_unit="tick",
                            pos_noise_m=0.0, rot_noise_deg=0.0, drop_fraction=0.0)
    return turned(noisy), turned(clean)


def test_load_frame_world_base_and_default(held):
    rec, _ = held
    n = rec["/tf/base"].n_samples
    f_world = np.tile(TURN.apply([*F_BASE, 0.0]), (n, 1))
    # default "world": turned back into the base frame by the measured base orientation (0.3 deg
    # per frame, its median over 200 frames: ~0.02 deg -> 1e-4 N; 1e-3 N leaves room)
    e = load_experiments(with_load(rec, f_world), manifest(segment=2, arc_length_m=0.063)).experiments[0]
    assert e.source["load_frame"] == "world"
    np.testing.assert_allclose(e.f_ext, np.tile(F_BASE, (e.n_samples, 1)), atol=1e-3)
    # "base": the values are the base-frame force already and are not turned at all
    f_base = np.tile([*F_BASE, 0.0], (n, 1))
    e = load_experiments(with_load(rec, f_base), manifest(segment=2, arc_length_m=0.063, frame="base")).experiments[0]
    np.testing.assert_allclose(e.f_ext, np.tile(F_BASE, (e.n_samples, 1)), atol=1e-12)
    # the same numbers declared as world axes are turned by -35 degrees: the declaration matters
    e = load_experiments(with_load(rec, f_base), manifest(segment=2, arc_length_m=0.063)).experiments[0]
    expect = TURN.inv().apply([*F_BASE, 0.0])[:2]
    np.testing.assert_allclose(e.f_ext, np.tile(expect, (e.n_samples, 1)), atol=1e-3)


def test_load_in_the_frame_its_messages_name(held):
    rec, clean = held
    # the load cell sits at the tip and reports in its own axes: f_tip = R_tip^T f_world, with the
    # tip's true orientation (noise-free twin); the header names the tip's tf frame
    f_world = TURN.apply([*F_BASE, 0.0])
    r_tip = Rotation.from_quat(clean["/tf/end2"].values[:, 3:7])
    f_tip = r_tip.inv().apply(np.tile(f_world, (len(r_tip), 1)))
    text = manifest().to_toml().replace('segment = 1\narc_length_m = 0.0\n', 'frame = "message"\n')
    man = Manifest.from_toml(text)
    assert man.loads[0].frame == "message" and man.loads[0].point_from_message
    assert 'frame = "message"' in man.to_toml() and "arc_length_m" not in man.to_toml()  # round trip
    e = load_experiments(with_load(rec, f_tip, frame_id="end2"), man).experiments[0]
    # the point: the origin of the named frame, the end of segment 2
    assert e.f_ext_point == (1, pytest.approx(0.063))
    # turned by the measured tip orientation (0.3 deg noise per frame -> 0.2 N * 5 mrad = 1e-3 N per
    # sample; 5e-3 N is 5 sigma) and the base's median: the base-frame force again
    np.testing.assert_allclose(e.f_ext, np.tile(F_BASE, (e.n_samples, 1)), atol=5e-3)
    assert abs(float(np.mean(e.f_ext[:, 1])) - F_BASE[1]) < 1e-3  # the mean has no bias
    with pytest.raises(DataError, match="names none of the manifest's frames"):
        load_experiments(with_load(rec, f_tip, frame_id="camera"), man)
    with pytest.raises(DataError, match="keeps no header.frame_id"):
        load_experiments(with_load(rec, f_tip), man)
    with pytest.raises(ParameterError, match="frame = \"world\", \"base\" or \"message\""):
        Manifest.from_toml(text.replace('frame = "message"', 'frame = "sideways"'))


def test_a_known_load_fixes_the_scale(held):
    from sensing.mocap.synthetic import mocap_recording

    rec, _ = held
    f_world = np.tile(TURN.apply([*F_BASE, 0.0]), (rec["/tf/base"].n_samples, 1))
    loaded = load_experiments(with_load(rec, f_world), manifest(segment=2, arc_length_m=0.063))
    t_u, u = step_commands(700.0, t_step=0.5, duration=2.5, rate_hz=66.7, m=2)
    sim = simulate(TRUTH, t_u, u, 2.5, output_rate_hz=1000.0, rtol=1e-8, atol=1e-10)
    step = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=4, command_unit="tick")
    plain = load_experiments(step, Manifest(commands=COMMANDS, frames=FRAMES, units=Units(position="m"), arm=ARM))
    data = plain + loaded
    settings = FitSettings(gamma_grid="0.04:0.4:3", n_refine=1, max_nfev=5, swap_check=False)
    fit = fit_arm(data, arm_guess(data, masses_kg=0.034), settings)
    d = fit.result.diagnostics
    assert d["scale_fixed_by_reference"] is True and d["scale_weakly_identified"] is False
    assert "known load" in d["scale_reference"]
    assert not any("known-load recording" in w or "weakly identified" in w for w in fit.warnings)
