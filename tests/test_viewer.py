"""eval.viewer: the scene holds the simulator's primitives and follows it; the page's controls steer it."""

from __future__ import annotations

import socket

import newton
import numpy as np
import pytest
import warp as wp

viser = pytest.importorskip("viser")

from eval import viewer  # noqa: E402
from eval.export import scene as geometry  # noqa: E402
from newtoncarry import frames  # noqa: E402

HANDLE_OF_KIND = {"BOX": "BoxHandle", "SPHERE": "IcosphereHandle", "CYLINDER": "CylinderHandle", "CAPSULE": "MeshHandle"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def page(tiny_policy, tiny_env):
    server, loop = viewer.start(tiny_policy, tiny_env, "127.0.0.1", free_port())
    yield loop
    viewer.stop(server)


def simulator_shape_poses(env) -> dict[int, np.ndarray]:
    """World 0's shapes on bodies: shape index -> world pose, composed by Warp from the state."""
    model, body_q = env.sim.model, env.sim.state_0.body_q.numpy()
    bodies, xforms, worlds = model.shape_body.numpy(), model.shape_transform.numpy(), model.shape_world.numpy()
    out = {}
    for s in np.flatnonzero((worlds == 0) & (bodies >= 0)):
        t = wp.transform_multiply(wp.transform(*body_q[bodies[s]][:3], *body_q[bodies[s]][3:]),
                                  wp.transform(*xforms[s][:3], *xforms[s][3:]))
        out[int(s)] = np.r_[np.array(t.p), np.array(t.q)]
    return out


def same_rotation(a, b, atol):
    """Quaternions ``[..., 4]`` equal up to sign."""
    dot = np.abs(np.sum(a * b, axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=atol)


def test_one_node_per_model_primitive_moved_with_the_simulation(page, tiny_env):
    model, team = tiny_env.sim.model, tiny_env.sim.team
    shapes = simulator_shape_poses(tiny_env)  # the bodies' shapes; the ground is the terrain mesh
    scene = page.scene
    assert len(scene.nodes) == len(shapes) + len(team.hinges) == len(scene.prims)
    kinds = model.shape_type.numpy()
    expected = [HANDLE_OF_KIND[newton.GeoType(int(kinds[s])).name] for s in sorted(shapes)]
    assert [type(n).__name__ for n in scene.nodes[:len(shapes)]] == expected
    robots = {p.name.split("/")[0] for p in scene.prims}
    assert robots == {f"robot{i}" for i in range(tiny_env.num_robots)} | {"payload"}

    page.controls.sliders[0].value = 0.5
    before = scene.node_world_poses()
    page.run(max_steps=6)
    after = scene.node_world_poses()
    assert np.abs(after[:, :3] - before[:, :3]).max() > 1e-3  # the team moved, and the nodes with it
    sim = np.stack([shapes_now for shapes_now in simulator_shape_poses(tiny_env).values()])
    np.testing.assert_allclose(after[:len(shapes), :3], sim[:, :3], atol=1e-5)
    same_rotation(after[:len(shapes), 3:], sim[:, 3:], atol=1e-5)
    # the hinge markers sit on the payload at the anchors the simulator holds the arm tips to
    payload = tiny_env.sim.body_poses(0)[scene.payload]
    anchors = geometry.compose(np.repeat(payload[None], len(team.hinges), 0),
                               np.c_[np.asarray(team.anchors), np.tile([0, 0, 0, 1.0], (len(team.hinges), 1))])
    np.testing.assert_allclose(after[len(shapes):, :3], anchors[:, :3], atol=1e-5)


def test_sliders_reach_the_command_the_policy_sees(page, tiny_env):
    sliders = page.controls.sliders
    sliders[0].value, sliders[1].value, sliders[2].value = 0.4, -0.15, 0.2
    page.run(max_steps=page.steps + 1)
    cfg = tiny_env.cfg
    seen = np.asarray(page.live.seen_obs["proprio"])[0, :3]
    np.testing.assert_allclose(seen, [0.4 * cfg.lin_vel_scale, -0.15 * cfg.lin_vel_scale, 0.2 * cfg.ang_vel_scale],
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(page.live.state.command)[0], [0.4, -0.15, 0.2], atol=1e-6)
    # the arrows start above the payload and the commanded one points the command's way (payload frame)
    arrows = np.asarray(page.scene.arrows.points)
    payload = tiny_env.sim.body_poses(0)[page.scene.payload]
    along = frames.quat_rotate(payload[3:].astype(np.float64), np.array([0.4, -0.15, 0.0]), np)
    np.testing.assert_allclose(arrows[0, 1] - arrows[0, 0], along, atol=1e-5)
    assert "m/s" in page.controls.readout.content


def test_push_kicks_the_payload_and_reset_starts_over(page, tiny_env):
    live = page.live
    live.command = np.zeros(3)
    live.step()
    t = int(np.asarray(live.state.t)[0])
    calm = live.step()["payload_lin_vel"]
    live.push([0.0, 1.5, 0.0])
    info = live.step()
    kicked = info["payload_lin_vel"]
    assert not info["done"]
    assert np.linalg.norm(kicked - calm) > 0.5  # a 1.5 m/s kick, partly taken up by the arms in the step
    assert int(np.asarray(live.state.t)[0]) == t + 2  # the episode's clock is not moved by the kick
    live.request_reset()
    live.step()
    assert int(np.asarray(live.state.t)[0]) == 1


def test_velocity_arrows_are_the_command_and_the_payload_velocity():
    pose = np.r_[1.0, 2.0, 0.5, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]  # yawed 90 degrees
    arrows = geometry.velocity_arrows(pose, {"command": np.array([1.0, 0.0, 0.0]),
                                           "payload_lin_vel": np.array([0.0, 0.5, 0.1])})
    np.testing.assert_allclose(arrows[:, 0], [[1.0, 2.0, 0.5 + geometry.ARROW_HEIGHT]] * 2, atol=1e-6)
    np.testing.assert_allclose(arrows[0, 1] - arrows[0, 0], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(arrows[1, 1] - arrows[1, 0], [-0.5, 0.0, 0.0], atol=1e-6)


def test_terrain_mesh_of_a_height_grid_keeps_its_heights():
    class Grid:
        is_flat, spacing, origin = False, 0.1, (-1.0, -2.0)
        heights = np.arange(12.0).reshape(3, 4)  # rows along y

    vertices, triangles = geometry.terrain_mesh(Grid())
    assert vertices.shape == (12, 3) and triangles.shape == (12, 3)
    np.testing.assert_allclose(vertices[5], [-0.9, -1.9, 5.0])
    assert triangles.max() == 11


def test_the_viewer_episode_holds_the_push_time():
    # a push lends its step the env's push time: past the episode's end it would end the episode instead
    assert 0 < float(viewer.LIVE_OVERRIDES["randomization.push_time"]) < float(viewer.LIVE_OVERRIDES["episode_length"])
