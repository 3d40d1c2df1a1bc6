"""``softarm train-sensor`` / ``estimate`` on frames made by the 3D model itself.

The bundled ``sopra_sim`` records hold mocap frames that :func:`sysid.simulate.spatial.simulate_spatial`
computed from its own q (000's ``(dx, dy, dL)`` per segment, written as the true ``/truth/q``), seen
from a base turned in the world, with 0.3 mm / 0.3 deg noise and dropped frames.  Each record gets
one more channel: the lengths of six fibres at the chambers' angles and radius ``r``, which in a
constant-curvature segment are ``L0 + dL - (r/d)(dx cos phi + dy sin phi)`` exactly (linear in q), plus
white noise.  A ridge model trained through the command line on the frames' targets must then
return the simulator's q on a record it never saw, within what the targets' mocap noise leaves: the
frames -> q conversion of the sensor path and the 3D model agree on every convention (axes, signs,
the chamber distance d, the base's orientation).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cli.main import main
from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.io.recording import Channel
from sensing.sensors.export import ESTIMATE_CHANNEL, estimate_recording
from sysid.model.spatial_params import SpatialArmParams

DATA = Path(__file__).resolve().parents[2] / "datasets" / "sopra_sim"
FIBRE_NOISE_M = 2e-5  # [m] a length sensor's white noise: small beside dL swings of ~5 mm


def with_fibres(src: Path, dst: Path, truth: SpatialArmParams, seed: int) -> Path:
    rec = read_recording(src)
    q_ch = rec["/truth/q"]
    q = np.asarray(q_ch.values, dtype=np.float64)
    act = truth.actuation
    cols = []
    for j in range(act.n_actuators):
        i = int(act.segment[j]) - 1
        d = float(truth.chamber_distance[i])
        dx, dy, dl = q[:, 3 * i], q[:, 3 * i + 1], q[:, 3 * i + 2]
        phi, r = float(act.angle_rad[j]), float(act.radius_m[j])
        cols.append(truth.lengths[i] + dl - (r / d) * (dx * np.cos(phi) + dy * np.sin(phi)))
    x = np.stack(cols, axis=1) + np.random.default_rng(seed).normal(scale=FIBRE_NOISE_M, size=(q.shape[0], len(cols)))
    fibres = Channel(q_ch.t_ns, x, unit="m", source="fibres", fields=tuple(f"f{j}" for j in range(len(cols))))
    return write_mcap(rec.with_channels({"/sensors/raw": fibres}), dst)


def test_ridge_on_the_3d_models_frames_returns_its_q(tmp_path):
    truth = SpatialArmParams.load(DATA / "truth.toml")
    train = [with_fibres(DATA / f"{n}.mcap", tmp_path / f"{n}.mcap", truth, k)
             for k, n in enumerate(("step_1", "step_2", "step_3", "random_1"))]
    test = with_fibres(DATA / "random_2.mcap", tmp_path / "random_2.mcap", truth, 9)
    man = tmp_path / "manifest.toml"
    man.write_text('sensors = ["/sensors/raw"]\n' + (DATA / "manifest.toml").read_text(encoding="utf-8"),
                   encoding="utf-8")
    out = tmp_path / "model"
    code = main(["train-sensor", *map(str, train), "--manifest", str(man), "--out", str(out), "--model", "ridge",
                 "--block-s", "2", "--no-onnx", "--clock-offset", "0"])
    assert code == 0
    rec = read_recording(test, manifest=man)
    est = estimate_recording(out, rec)[ESTIMATE_CHANNEL]
    q_true = read_recording(test)["/truth/q"]
    t = np.asarray(q_true.t_ns)
    e = np.asarray(est.values, dtype=np.float64)
    keep = np.all(np.isfinite(e), axis=1)
    e_t = np.stack([np.interp(t, np.asarray(est.t_ns)[keep], e[keep, k]) for k in range(e.shape[1])], axis=1)
    err = e_t - np.asarray(q_true.values, dtype=np.float64)
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    swing = np.std(np.asarray(q_true.values, dtype=np.float64), axis=0)
    # the targets carry the frames' noise (0.09 mm on dx, dy, 0.42 mm on dL per sample, the dataset
    # card's closed form) and the fibres are exact up to 0.02 mm, so a linear fit over ~2,000 samples
    # returns q within a small fraction of those (measured: 0.02-0.07 mm): 0.3 mm bounds every
    # coordinate with room for other BLAS and the clock alignment; a convention error (a sign, an axis,
    # d, the base's turn) leaves errors of the size of the swings (measured with d doubled: 1.3 mm)
    assert np.all(rms < 3e-4), rms
    assert np.all(rms < 0.2 * swing), (rms, swing)
