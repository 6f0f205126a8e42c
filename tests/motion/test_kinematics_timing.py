from __future__ import annotations

import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from vlmplan.motion.kinematics import kinematics_for, top_down_pose
from vlmplan.motion.timing import DEFAULT_LIMITS, SegmentTimer
from vlmplan.tasks import get_task
from vlmplan.tasks.scene import HOME_QPOS, Scene


@pytest.fixture(scope="module")
def scene_kin():
    task = get_task("ycb_medium")
    return Scene(task), kinematics_for(task)


def test_fk_matches_mujoco(scene_kin):
    scene, kin = scene_kin
    rng = np.random.default_rng(0)
    qs = rng.uniform(kin.lower, kin.upper, size=(20, 7))
    poses = kin.fk(qs)
    for q, pose in zip(qs, poses, strict=False):
        scene.set_arm(q)
        mujoco.mj_kinematics(scene.model, scene.data)
        np.testing.assert_allclose(pose[:3, 3], scene.data.site_xpos[scene.tcp_site], atol=1e-6)
        np.testing.assert_allclose(
            pose[:3, :3], scene.data.site_xmat[scene.tcp_site].reshape(3, 3), atol=1e-6
        )


def test_ik_agrees_with_mujoco_forward_kinematics(scene_kin):
    scene, kin = scene_kin
    targets = []
    for x in (-0.35, -0.2, 0.0):
        for y in (-0.35, 0.0, 0.3):
            for z, yaw in ((0.85, 0.3), (1.05, -1.2)):
                targets.append(top_down_pose(np.array([x, y, z]), yaw))
    targets = np.stack(targets)
    result = kin.solve_with_restarts(targets, HOME_QPOS, restart_all=True)
    assert result.ok.all()
    assert np.all(result.q >= kin.lower - 1e-9) and np.all(result.q <= kin.upper + 1e-9)
    for q, target in zip(result.q, targets, strict=False):
        scene.set_arm(q)
        mujoco.mj_kinematics(scene.model, scene.data)
        pos = scene.data.site_xpos[scene.tcp_site]
        rot = scene.data.site_xmat[scene.tcp_site].reshape(3, 3)
        assert np.linalg.norm(pos - target[:3, 3]) < 1e-3
        angle = np.arccos(np.clip((np.trace(rot.T @ target[:3, :3]) - 1) / 2, -1, 1))
        assert angle < 0.01


def test_ik_reports_unreachable(scene_kin):
    _, kin = scene_kin
    far = top_down_pose(np.array([0.6, 0.6, 0.85]), 0.0)[None]
    assert not kin.solve_with_restarts(far, HOME_QPOS).ok[0]


def test_ik_is_deterministic(scene_kin):
    _, kin = scene_kin
    t = np.stack([top_down_pose(np.array([-0.1, 0.2, 0.9]), 0.7)])
    a, b = kin.solve_with_restarts(t, HOME_QPOS), kin.solve_with_restarts(t, HOME_QPOS)
    assert a.q.tobytes() == b.q.tobytes()


def test_ruckig_segments_respect_limits_and_stay_on_the_line():
    timer = SegmentTimer()
    rng = np.random.default_rng(1)
    lim = DEFAULT_LIMITS
    for _ in range(5):
        qa, qb = rng.uniform(-1.5, 1.5, 7), rng.uniform(-1.5, 1.5, 7)
        seg = timer.segment(qa, qb)
        assert seg.duration > 0
        ts = np.linspace(0.0, seg.duration, 400)
        samples = [seg.at(t) for t in ts]
        pos = np.array([s[0] for s in samples])
        vel = np.array([s[1] for s in samples])
        acc = np.array([s[2] for s in samples])
        np.testing.assert_allclose(pos[0], qa, atol=1e-9)
        np.testing.assert_allclose(pos[-1], qb, atol=1e-6)
        assert np.all(np.abs(vel) <= lim.velocity * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(acc) <= lim.acceleration * (1 + 1e-6) + 1e-9)
        jerk = np.diff(acc, axis=0) / np.diff(ts)[:, None]
        assert np.all(np.abs(jerk) <= lim.jerk * 1.05 + 1e-6)
        # Phase synchronisation: every sample lies on the straight line from qa to qb.
        s = (pos - qa) @ (qb - qa) / np.dot(qb - qa, qb - qa)
        np.testing.assert_allclose(pos, qa + s[:, None] * (qb - qa), atol=1e-6)


def test_numpy_evaluation_matches_the_pytorch_kinematics_chain():
    import torch

    from vlmplan.motion.kinematics import kinematics_for
    from vlmplan.tasks import get_task

    kin = kinematics_for(get_task("ycb_hard"))
    q = np.random.default_rng(3).uniform(kin.lower, kin.upper, size=(64, 7))
    jac, pose = kin.chain.jacobian(torch.as_tensor(q), ret_eef_pose=True)
    fast_pose, fast_jac = kin.fast.fk_jacobian(q)
    assert np.abs(fast_pose - pose.numpy()).max() < 1e-12
    assert np.abs(fast_jac - jac.numpy()).max() < 1e-12


def test_the_stored_chain_is_the_built_chain_bit_for_bit(tmp_path, monkeypatch):
    """The chain's arrays are stored once and read back exactly by the next process, which
    then needs neither torch nor pytorch-kinematics (3 s of every start-up)."""
    from vlmplan.motion import kinematics
    from vlmplan.tasks import get_task

    monkeypatch.setenv("VLMPLAN_CACHE_HOME", str(tmp_path))
    task = get_task("cube_easy")
    built, built_limits = kinematics._chain_arrays(task)  # nothing stored: built
    (stored_file,) = (tmp_path / "chains").glob("panda-*.npz")
    read, read_limits = kinematics._chain_arrays(task)  # read back
    for name, array in built.arrays().items():
        assert (
            np.array_equal(array, read.arrays()[name]) and array.dtype == read.arrays()[name].dtype
        )
    assert np.array_equal(built_limits, read_limits)
    q = np.random.default_rng(5).uniform(read_limits[0], read_limits[1], size=(32, 7))
    for a, b in zip(built.fk_jacobian(q), read.fk_jacobian(q), strict=True):
        assert np.array_equal(a, b)

    code = (
        "import sys; from vlmplan.motion.kinematics import kinematics_for; "
        "from vlmplan.tasks import get_task; kinematics_for(get_task('cube_easy')); "
        "print('torch' in sys.modules, 'pytorch_kinematics' in sys.modules)"
    )
    env = {**os.environ, "VLMPLAN_CACHE_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["False", "False"], out.stderr

    stored_file.write_bytes(b"not an npz")  # a damaged file is built again, not trusted
    again, _ = kinematics._chain_arrays(task)
    assert np.array_equal(again.arrays()["pre"], built.arrays()["pre"])
