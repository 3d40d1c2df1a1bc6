"""``softarm fit`` / ``validate`` with occlusions, per-file load manifests and overlay outputs.

One end-to-end run on short simulated records of a two-segment arm (quick fit settings), written
as MCAP files with their manifests in tmp_path.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli.main import main
from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Manifest, Units
from sensing.io.recording import Channel, Recording
from sysid.model.params import Actuation, ArmParams

TRUTH = ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation("segment_torque", gain=[1.6e-4, 2.4e-4], gamma=[0.1, 0.25], command_unit="tick"),
                  name="two-segment test arm")
TURN = Rotation.from_euler("z", 35.0, degrees=True)  # world <- base
QUICK = ["--gamma-grid", "0.04:0.4:3", "--n-refine", "1", "--max-nfev", "5", "--no-swap-check", "--no-figures",
         "--mass-kg", "0.034"]


def _manifest(load_frame: str | None = None) -> str:
    loads = () if load_frame is None else (LoadRole(name="tip", channel="/load/tip", fields=(0, 1, 2), segment=2,
                                                     arc_length_m=0.063, frame=load_frame),)
    return Manifest(commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
                    frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3)),
                    units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063)),
                    loads=loads).to_toml()


def _record(t_u, u, duration, seed, *, force=None, hide=None) -> Recording:
    """Mocap of the truth in a world turned by 35 deg; ``force`` (3,) [N] as recorded; ``hide``: an
    occlusion (start, end) [s] of the tip."""
    from sensing.mocap.synthetic import mocap_recording
    from sysid.identify.output_error import rest_state
    from sysid.simulate.contact import PointForcePulse
    from sysid.simulate.integrator import simulate

    ext, q0 = (), None
    if force is not None:
        f_base = np.array([0.0, 0.2])
        ext = (PointForcePulse(segment=1, s=0.063, t_start=0.0, t_end=math.inf, force=tuple(f_base)),)
        q0 = rest_state(TRUTH, u[0], f_base, (1, 0.063))
    sim = simulate(TRUTH, t_u, u, duration, output_rate_hz=1000.0, q0=q0, external=ext, rtol=1e-8, atol=1e-10)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=seed, command_unit="tick",
                          drop_fraction=0.0)
    chans = {}
    for name, ch in rec.channels.items():
        v, t = np.array(ch.values), ch.t_ns
        if ch.kind == "pose":
            v[:, :3] = TURN.apply(v[:, :3])
            v[:, 3:7] = (TURN * Rotation.from_quat(v[:, 3:7])).as_quat()
            if hide is not None and name == "/tf/end2":
                s = (t - t[0]) * 1e-9
                keep = (s < hide[0]) | (s > hide[1])
                v, t = v[keep], t[keep]
        chans[name] = Channel(t, v, unit=ch.unit, source=ch.source, fields=ch.fields, kind=ch.kind)
    if force is not None:
        t_ns = rec["/tf/base"].t_ns
        chans["/load/tip"] = Channel(t_ns, np.tile(force, (t_ns.size, 1)), unit="N", source="/load/tip",
                                     fields=("fx", "fy", "fz"))
    return Recording(chans, (), dict(rec.metadata))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from sensing.io.mcap_io import write_mcap
    from sysid.simulate.integrator import step_commands

    root = tmp_path_factory.mktemp("loads")
    t_u, u = step_commands(700.0, t_step=0.5, duration=3.0, rate_hz=66.7, m=2)
    # a 0.5 s occlusion of the tip at 1.0-1.5 s splits the step record
    write_mcap(_record(t_u, u, 3.0, 5, hide=(1.005, 1.495)), root / "step.mcap")
    t_h = np.arange(134) / 66.7
    u_h = np.zeros((t_h.size, 2))
    f_world = TURN.apply([0.0, 0.2, 0.0])
    # the same 0.2 N load, once recorded in world axes and once in base axes: each file needs its
    # own load description
    write_mcap(_record(t_h, u_h, 2.0, 6, force=f_world), root / "load_world.mcap")
    write_mcap(_record(t_h, u_h, 2.0, 7, force=np.array([0.0, 0.2, 0.0])), root / "load_base.mcap")
    for name, frame in (("arm.toml", None), ("load_world.toml", "world"), ("load_base.toml", "base")):
        (root / name).write_text(_manifest(frame), encoding="utf-8")
    (root / "fit.toml").write_text("[fit]\nmax_bridge_s = 0.2\nmin_duration_s = 0.5\n", encoding="utf-8")
    return root


def test_fit_with_per_file_load_manifests_reports_splits_and_fixes_the_scale(files, tmp_path, capsys):
    r = files
    base = ["fit", str(r / "step.mcap"), "--manifest", str(r / "arm.toml"), "--settings", str(r / "fit.toml"),
            "--known-load", str(r / "load_world.mcap"), "--known-load", str(r / "load_base.mcap"), *QUICK]
    # a repeat that does not match the recordings is refused, never ignored
    assert main([*base, "--load-manifest", str(r / "load_world.toml"), "--load-manifest", str(r / "load_base.toml"),
                 "--load-manifest", str(r / "load_base.toml"), "--out", str(tmp_path / "bad")]) == 2
    assert "3 manifests for 2 recordings" in capsys.readouterr().err
    out = tmp_path / "fit"
    assert main([*base, "--load-manifest", str(r / "load_world.toml"), "--load-manifest", str(r / "load_base.toml"),
                 "--out", str(out)]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    # the split: one warning line with its span, in the JSON and in the report
    warn = [ln for ln in cap.err.splitlines() if ln.startswith("warning:") and "split at the occlusion" in ln]
    assert len(warn) == 1 and "1.000-1.500 s" in warn[0]
    assert len(summary["occlusions"]) == 1 and "1.000-1.500 s" in summary["occlusions"][0]
    assert "1.000-1.500 s" in (out / "report" / "summary.md").read_text(encoding="utf-8")
    metrics = json.loads((out / "report" / "metrics.json").read_text(encoding="utf-8"))
    assert [ev["kind"] for ev in metrics["occlusions"]] == ["split"]
    assert metrics["settings"]["fit"]["min_duration_s"] == 0.5
    # both loads read as the 0.2 N base-frame force: each file was read with its own description
    loads = [e["known_load"] for e in metrics["experiments"] if e["known_load"] != "-"]
    assert len(loads) == 2
    for text in loads:
        fx, fy = (float(x) for x in text.split(")")[0].strip("(").split(","))
        # 0.3 deg orientation noise, median over 200 frames: ~1e-4 N; 2e-3 N is ample, and a force
        # read in the wrong axes would be 0.11 N off in x
        assert abs(fx) < 2e-3 and abs(fy - 0.2) < 2e-3
    # the loads fix the scale: no scale warning
    assert summary["scale_fixed_by_reference"] is True and summary["scale_weakly_identified"] is False
    assert not any("weakly identified" in w for w in summary["warnings"])

    # validate: the predicted q beside the measured one, per record (the two pieces of the split record)
    val = tmp_path / "val"
    assert main(["validate", str(out / "params.toml"), str(r / "step.mcap"), "--manifest", str(r / "arm.toml"),
                 "--max-bridge-s", "0.6", "--out", str(val), "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["occlusions"] == []  # 0.6 s bridges the 0.5 s occlusion: one record
    from sensing.io import read_recording

    pred = read_recording(val / "predicted" / "step.mcap")
    assert {"/predicted/q", "/measured/q"} <= set(pred.channels)
    assert (val / "predicted" / "step.csv").is_file()


def test_loads_of_several_records_in_one_manifest_keyed_by_file(files, tmp_path, capsys):
    from dataclasses import replace

    from sensing.pipeline import load_experiments
    from sysid.errors import DataError

    r = files
    # one manifest for every record: the step record and both loads, each load keyed to its file
    # (the world-axes and the base-axes descriptions of the same 0.2 N tip load)
    keyed = tuple(LoadRole(name=f"tip_{frame}", channel="/load/tip", fields=(0, 1, 2), segment=2, arc_length_m=0.063,
                           frame=frame, file=f"load_{frame}.mcap") for frame in ("world", "base"))
    one = replace(Manifest.from_toml(_manifest(None)), loads=keyed)
    assert Manifest.from_toml(one.to_toml()) == one  # the file keys round-trip
    (r / "all.toml").write_text(one.to_toml(), encoding="utf-8")
    # QUICK with one refinement step: both fits are compared with each other, not with the truth
    common = ["fit", str(r / "step.mcap"), "--settings", str(r / "fit.toml"), "--known-load", str(r / "load_world.mcap"),
              "--known-load", str(r / "load_base.mcap"), *QUICK[:4], "--max-nfev", "1", *QUICK[6:]]
    assert main([*common, "--manifest", str(r / "all.toml"), "--load-manifest", str(r / "all.toml"),
                 "--out", str(tmp_path / "one")]) == 0
    one_fit = json.loads(capsys.readouterr().out)
    assert main([*common, "--manifest", str(r / "arm.toml"), "--load-manifest", str(r / "load_world.toml"),
                 "--load-manifest", str(r / "load_base.toml"), "--out", str(tmp_path / "per_file")]) == 0
    per_file = json.loads(capsys.readouterr().out)
    # the same forces read from the same files give the same experiments, so the two fits agree to
    # round-off (a load applied in the wrong axes would be 0.11 N off in x and move k by percent)
    assert one_fit["scale_fixed_by_reference"] is True
    for key in ("stiffness_Nm_per_rad", "damping_Nms_per_rad", "gain_per_unit"):
        np.testing.assert_allclose(one_fit[key], per_file[key], rtol=1e-9)
    # a key naming no recording given is refused in one line, before anything is read
    (r / "typo.toml").write_text(replace(one, loads=(replace(keyed[0], file="load-world.mcap"),)).to_toml(),
                                 encoding="utf-8")
    with pytest.raises(DataError, match=r"\[load.tip_world\] file = 'load-world.mcap' names none of the recordings"):
        load_experiments([r / "load_world.mcap"], r / "typo.toml", check_load_files=[r / "step.mcap"])
