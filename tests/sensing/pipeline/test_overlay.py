"""``write_validation_outputs`` writes the predicted q beside the measured one, per record, as MCAP
and CSV on the recording's own clock (to overlay on the recording in a viewer)."""

from __future__ import annotations

import numpy as np

from sensing.io import read_recording
from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units
from sensing.pipeline import load_experiments, validate_arm, write_validation_outputs
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import simulate, step_commands

TRUTH = ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation("segment_torque", gain=[1.6e-4, 2.4e-4], gamma=[0.1, 0.25], command_unit="tick"),
                  name="two-segment test arm")
MAN = Manifest(
    commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
    frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3)),
    units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063)),
)


def test_validation_writes_predicted_and_measured_q_per_record(tmp_path):
    from sensing.mocap.synthetic import mocap_recording

    recs, sims = [], []
    for k, amp in enumerate((500.0, 900.0)):
        t_u, u = step_commands(amp, t_step=0.5, duration=2.0, rate_hz=66.7, m=2)
        sim = simulate(TRUTH, t_u, u, 2.0, output_rate_hz=1000.0, rtol=1e-8, atol=1e-10)
        recs.append(mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=20 + k,
                                    command_unit="tick"))
        sims.append(sim)
    data = load_experiments(recs, MAN, names=["small step", "big/step"])
    report = validate_arm(TRUTH, data)
    out = write_validation_outputs(tmp_path / "val", report, data, figures=False)
    for k, stem in enumerate(("small_step", "big_step")):  # names made safe for files
        assert out.files[f"predicted/{stem}.mcap"].is_file() and out.files[f"predicted/{stem}.csv"].is_file()
        mc = read_recording(tmp_path / "val" / "predicted" / f"{stem}.mcap")
        cs = read_recording(tmp_path / "val" / "predicted" / f"{stem}.csv")
        assert {"/predicted/q", "/measured/q", "/smoothed/q"} <= set(mc.channels)
        pred = mc["/predicted/q"]
        # on the recording's own clock: every mocap frame's stamp, 100 Hz from the first frame
        base_ns = recs[k]["/tf/base"].t_ns
        assert pred.t_ns[0] == base_ns[0] and np.all(np.diff(pred.t_ns) == 10_000_000)
        assert np.all(np.isin(base_ns[base_ns <= pred.t_ns[-1]], pred.t_ns))
        assert pred.unit == "rad" and pred.fields == ("q1", "q2")
        # the truth simulated from rest: the prediction is the true motion (solver tolerance, 1e-8
        # relative, and the 100 Hz command clock of the record vs 66.7 Hz: 1e-4 rad is ample)
        t_s = (pred.t_ns - recs[k]["/tf/base"].t_ns[0]) * 1e-9
        truth = np.stack([np.interp(t_s, sims[k].t, sims[k].q[:, i]) for i in range(2)], axis=1)
        np.testing.assert_allclose(pred.values, truth, atol=1e-4)
        # the measured q is the per-frame measurement (NaN where a frame was dropped), as loaded
        np.testing.assert_array_equal(mc["/measured/q"].values, data.measured_q[k])
        # CSV and MCAP hold the same numbers (both round-trip float64 exactly)
        np.testing.assert_array_equal(cs["/predicted/q"].values, pred.values)
