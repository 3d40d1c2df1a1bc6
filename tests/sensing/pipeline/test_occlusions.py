"""Occlusions in :func:`sensing.pipeline.load_experiments`: bridged by default, splits and dropped
pieces reported with their spans, split pieces simulated from their measured state.

Recordings come from the simulator (known truth) through :func:`sensing.mocap.synthetic.mocap_recording`
without random drops, so that the only gaps are the occlusions each test cuts.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units
from sensing.io.recording import Channel, Recording
from sensing.pipeline import FitSettings, load_experiments, validate_arm
from sysid.errors import ParameterError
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
MOCAP_DT = 0.01  # 100 Hz


@pytest.fixture(scope="module")
def step_run():
    """A 4 s step (at 0.5 s) of the truth, mocap at 100 Hz without random drops."""
    from sensing.mocap.synthetic import mocap_recording

    t_u, u = step_commands(700.0, t_step=0.5, duration=4.0, rate_hz=66.7, m=2)
    sim = simulate(TRUTH, t_u, u, 4.0, output_rate_hz=1000.0, rtol=1e-8, atol=1e-10)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, rot_noise_deg=0.3, seed=5,
                          drop_fraction=0.0, command_unit="tick")
    return rec, sim


def occluded(rec: Recording, spans: list[tuple[float, float]], topic: str = "/tf/end2") -> Recording:
    """``rec`` with the frames of ``topic`` removed inside each ``(start, end)`` [s] (give the bounds
    between two frames: a bound on a frame time would depend on rounding)."""
    ch = rec[topic]
    t = (ch.t_ns - ch.t_ns[0]) * 1e-9
    keep = np.ones(t.size, dtype=bool)
    for a, b in spans:
        keep &= ~((t > a) & (t < b))
    chans = dict(rec.channels)
    chans[topic] = Channel(ch.t_ns[keep], ch.values[keep], unit=ch.unit, fields=ch.fields, kind=ch.kind,
                           source=ch.source)
    return Recording(chans, rec.gaps, rec.metadata)


def load(rec: Recording, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = load_experiments(rec, MAN, names=["run"], **kw)
    return data, [str(w.message) for w in caught]


def test_a_110_ms_dropout_is_bridged_by_default_with_inflated_variance(step_run):
    rec, sim = step_run
    # 10 frames missing (1.50 .. 1.59 s): 110 ms between the valid frames on either side,
    # which split the record under the old 0.1 s default
    data, msgs = load(occluded(rec, [(1.495, 1.595)]))
    assert len(data) == 1 and not data.occlusions
    e = data.experiments[0]
    assert e.duration == pytest.approx(4.0, abs=0.02)  # nothing lost (one frame of slack)
    bridged = e.source["bridged"]
    assert int(bridged.sum()) == 10  # exactly the missing frames are flagged
    # the smoother predicts q2 (the occluded end's segment) through the gap: its variance grows
    # from either edge to the middle of the gap (how much depends on the process noise it
    # estimated: a smooth step gives a small one, so only by some 10 %) ...
    idx = np.flatnonzero(bridged)
    v = e.q_var[:, 1]
    assert v[idx[0] - 1] < v[idx[0]] < v[idx[4]] and v[idx[-1] + 1] < v[idx[-1]] < v[idx[5]]
    # ... and it describes the error of the bridged samples against the truth (4 sigma: 20 samples)
    t_abs = e.t + (e.source["t0_ns"] - rec["/tf/base"].t_ns[0]) * 1e-9
    truth = np.stack([np.interp(t_abs, sim.t, sim.q[:, i]) for i in range(2)], axis=1)
    assert np.all(np.abs(e.q - truth)[idx] < 4.0 * np.sqrt(e.q_var[idx]))
    assert not any("split" in m or "dropped" in m for m in msgs)


def test_splits_and_dropped_pieces_are_reported_with_their_spans(step_run):
    rec, _ = step_run
    # a 0.5 s occlusion at 1.0-1.5 s splits; one at 3.4-3.8 s leaves a 0.2 s tail, which is dropped
    data, msgs = load(occluded(rec, [(1.005, 1.495), (3.405, 3.795)]))
    kinds = [(ev["kind"], round(ev["start_s"], 2), round(ev["end_s"], 2)) for ev in data.occlusions]
    # spans in seconds from the first frame: the valid frames either side of each cut
    assert kinds == [("split", 1.0, 1.5), ("split", 3.4, 3.8), ("dropped", 3.8, 4.0)]
    assert all(ev["record"] == "run" for ev in data.occlusions)
    # one warning line per event, each with its span
    assert sum("split at the occlusion 1.000-1.500 s" in m for m in msgs) == 1
    assert sum("dropped the piece 3.800-4.000 s" in m for m in msgs) == 1
    assert len(data.occlusion_lines()) == 3
    assert [round(e.duration, 2) for e in data.experiments] == [1.0, 1.9]
    # the first piece starts where the record does (at rest), the second mid-record
    assert [e.source["initial_state"] for e in data.experiments] == ["rest", "measured"]


def test_a_split_piece_is_simulated_from_its_measured_state(step_run):
    rec, sim = step_run
    # the occlusion 0.55-0.85 s hides the middle of the step response: the piece after it starts
    # while the arm is still moving (about half-way to its final bend)
    data, _ = load(occluded(rec, [(0.555, 0.845)]), min_duration_s=0.3)
    assert [e.source["initial_state"] for e in data.experiments] == ["rest", "measured"]
    piece = data.experiments[1]
    t_abs = piece.t + (piece.source["t0_ns"] - rec["/tf/base"].t_ns[0]) * 1e-9
    q_true_start = np.array([np.interp(t_abs[0], sim.t, sim.q[:, i]) for i in range(2)])
    q_final = np.asarray(sim.q[-1])
    assert np.all(np.abs(q_true_start) < 0.9 * np.abs(q_final))  # mid-motion indeed
    rep = validate_arm(TRUTH, data)  # the truth, default initial_state="rest"
    fit = np.asarray(rep.per_experiment[1]["fit_percent"])
    # from its measured q, q' the truth follows the piece up to the actuators' filter state, which
    # is not measured and starts settled at the first command while it is really still rising
    # (gamma = 0.1 and 0.25 s): about 83 % and 42 % here.  Simulated from rest at the equilibrium
    # of the first command, as before, the truth stays put there and both fits are negative.
    assert np.all(fit > 30.0)


def test_max_bridge_s_is_a_setting_and_an_option(step_run, tmp_path):
    f = tmp_path / "fit.toml"
    f.write_text("[fit]\nmax_bridge_s = 0.05\nmin_duration_s = 0.5\n", encoding="utf-8")
    s = FitSettings.load(f)
    assert (s.max_bridge_s, s.min_duration_s) == (0.05, 0.5)
    assert FitSettings().max_bridge_s == pytest.approx(0.2)
    with pytest.raises(ParameterError, match="max_bridge_s"):
        FitSettings(max_bridge_s=-1.0)
    rec, _ = step_run
    data, msgs = load(occluded(rec, [(1.495, 1.595)]), max_bridge_s=s.max_bridge_s)
    assert len(data) == 2 and [ev["kind"] for ev in data.occlusions] == ["split"]
    assert any("max_bridge_s = 50 ms" in m for m in msgs)
