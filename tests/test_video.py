"""eval.export.video: headless MuJoCo frames of the simulated team (not blank, moving) and an mp4."""

from __future__ import annotations

import logging

import imageio_ffmpeg
import mujoco
import newton
import numpy as np
import pytest

import eval.export.video as video

WIDTH, HEIGHT = 160, 120


@pytest.fixture(scope="module")
def poser(tiny_env):
    """The renderer's model and pose writing without an OpenGL context: ``mujoco.Renderer`` (the
    only part that needs one) is stubbed while it is built, so this runs wherever MuJoCo does."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mujoco, "Renderer", lambda *args, **kwargs: None)
        return video.TeamRenderer(tiny_env, WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def view(tiny_env):
    try:
        renderer = video.TeamRenderer(tiny_env, WIDTH, HEIGHT)
    except video.HeadlessGLError as e:
        pytest.skip(str(e))
    yield renderer
    renderer.close()


def test_newton_body_poses_place_the_mjcf_geoms_where_mujoco_kinematics_does(tiny_env, poser):
    # Newton's reference pose of world 0 against the MJCF's "stand" keyframe (the same pose)
    model = tiny_env.sim.model
    state = model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, state)
    # every geom of a moving body is placed from the poses (the rest, floor and terrain, stay
    # where the renderer's keyframe put them): blank them first, so that only set_poses can match
    moving = np.flatnonzero(poser.model.geom_bodyid != 0)
    assert len(moving) > 0 and sorted(poser.geom_ids) == moving.tolist()
    poser.data.geom_xpos[moving] = np.nan
    poser.data.geom_xmat[moving] = np.nan
    poser.set_poses(state.body_q.numpy()[: tiny_env.sim.layout.bodies_per_world])
    check = mujoco.MjData(poser.model)
    mujoco.mj_resetDataKeyframe(poser.model, check, poser.model.key("stand").id)
    mujoco.mj_kinematics(poser.model, check)
    np.testing.assert_allclose(poser.data.geom_xpos, check.geom_xpos, atol=1e-5)
    np.testing.assert_allclose(poser.data.geom_xmat, check.geom_xmat, atol=1e-5)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ffmpeg is exec'd right after the fork
def test_frames_show_the_moving_team_and_the_mp4_holds_them(tiny_policy, tiny_env, view, tmp_path):
    frames = []
    count = video.render_rollout(tiny_policy, tiny_env, 9, view, frames.append, stride=3, progress=False)
    assert count == len(frames) == 3
    assert all(f.shape == (HEIGHT, WIDTH, 3) and f.dtype == np.uint8 for f in frames)
    assert min(float(f.std()) for f in frames) > 10.0  # not blank: floor, sky and team
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # the team moved

    path = str(tmp_path / "rollout.mp4")
    writer = video.Mp4Writer(path, WIDTH, HEIGHT, fps=1.0 / (3 * tiny_env.dt))
    for f in frames:
        writer.send(f)
    writer.close()
    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    assert tuple(meta["size"]) == (WIDTH, HEIGHT) and meta["fps"] == pytest.approx(50 / 3, rel=1e-3)
    assert sum(1 for _ in reader) == 3


def test_odd_size_is_one_line():
    with pytest.raises(SystemExit, match=r"^eval.export.video: --width and --height must be even"):
        video.main(["--policy", "unused", "--width", "161"])


def test_the_team_export_names_no_deleted_temporary_file(tiny_env, caplog):
    caplog.set_level(logging.INFO, logger="newton")
    spec = video.team_spec(tiny_env)
    assert spec.bodies and not [r for r in caplog.records if "Saved mujoco model" in r.getMessage()]
