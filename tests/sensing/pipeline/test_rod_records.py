"""Lab-like recordings of the elastic rod: the files read back through softarm's own path to the rod's angles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensing.pipeline.rod_records import RodRecord, base_gravity, world_from_rod_plane, write_rod_session
from sysid.errors import OutputExistsError
from sysid.simulate.rod import RodArm


def test_base_gravity_is_world_gravity_in_the_base_frame() -> None:
    for angle in (-0.4, 0.0, 0.3):
        embed = world_from_rod_plane(angle)
        assert np.allclose(embed.T @ embed, np.eye(3), atol=1e-12) and np.linalg.det(embed) > 0
        # the base frame's x, y axes in the world (z up) dotted with world gravity
        want = embed[:, :2].T @ np.array([0.0, 0.0, -9.81])
        assert np.allclose(base_gravity(angle), want, rtol=0, atol=1e-12)


def test_recorded_session_reads_back_to_the_rod_angles(tmp_path) -> None:
    from sensing.pipeline.load import load_experiments
    from sysid.simulate.integrator import step_commands

    rod = RodArm([0.1, 0.08], [0.04, 0.02], [0.3, 0.25], 0.01, [3e-4, 3e-4], [0.05, 0.08], links_per_segment=4,
                 command_unit="tick")
    t_u, u = step_commands(900.0, t_step=0.3, duration=1.2, rate_hz=66.7, m=2)
    sess = write_rod_session(rod, tmp_path / "rod", {"step": RodRecord(t_u, u, 1.2, seed=7)}, base_angle_rad=0.3,
                             rtol=1e-6)
    assert math.isclose(sess.gravity[0], 9.81 * math.cos(0.3), rel_tol=1e-12)
    data = load_experiments([sess.files["step"]], sess.manifest)
    e = data.with_measured_q()[0]
    t, q = sess.true_q["step"]
    q_at = np.stack([np.interp(e.t, t, q[:, i]) for i in range(2)], axis=1)
    assert np.ptp(q[:, 1]) > 0.2  # [rad] the step bends the rod well beyond the noise
    # each measured q is the difference of two frames' in-plane angles, each with 0.3 deg noise:
    # sd 0.3 deg * sqrt(2) = 7.4 mrad; allow 1.5x for the sample's spread and the stored resolution
    rms = np.sqrt(np.mean((e.q - q_at) ** 2, axis=0))
    assert np.all(rms < 1.5 * math.radians(0.3) * math.sqrt(2.0))
    with pytest.raises(OutputExistsError):
        write_rod_session(rod, tmp_path / "rod", {"step": RodRecord(t_u, u, 1.2, seed=7)})
