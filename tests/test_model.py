"""Issue 2: the team model (robot, team, terrain, height scan, simulator, MJCF export)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

import newton
import newtoncarry.sim.robot as rb
from newtoncarry.config import CaptureConfig, ModelConfig, MujocoConfig, RobotConfig, SimConfig, TeamConfig, TerrainConfig
from newtoncarry.sim.heightscan import HeightScanner, SCAN_X, SCAN_Y
from newtoncarry.joints import JOINT_NAMES, NUM_JOINTS
from newtoncarry.sim.simulator import TeamSim
from newtoncarry.sim.terrain import build_terrain, difficulty

wp.config.quiet = True


def tilt_degrees(quat_xyzw: np.ndarray) -> float:
    """Angle between the payload's z axis and the world's z axis."""
    x, y = quat_xyzw[..., 0], quat_xyzw[..., 1]
    zz = 1.0 - 2.0 * (x * x + y * y)
    return float(np.degrees(np.arccos(np.clip(zz, -1.0, 1.0))).max())


def make_sim(n=2, worlds=1, **team):
    return TeamSim(ModelConfig(team=TeamConfig(num_robots=n, **team), num_worlds=worlds))


def test_robot_has_16_actuated_joints_and_anymal_mass():
    b = newton.ModelBuilder()
    h = rb.add_robot(b, RobotConfig(), wp.transform_identity(), "r", newton.ModelBuilder.ShapeConfig(density=0.0))
    model = b.finalize(device="cpu")
    assert len(h.joints) == 17  # free root + 16
    assert model.joint_dof_count == 6 + 16
    assert [lbl.split("/")[1] for lbl in model.joint_label[1:]] == list(JOINT_NAMES)
    masses = dict(zip(model.body_label, model.body_mass.numpy()))
    anymal = sum(m for name, m in masses.items() if "arm" not in name)
    assert anymal == pytest.approx(44.97, abs=0.01)
    arm = sum(m for name, m in masses.items() if "arm" in name)
    assert 10.0 <= arm <= 16.0 and arm == pytest.approx(rb.ARM_MASS)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_team_holds_pose_for_two_seconds(n):
    sim = make_sim(n)
    assert sim.solver.mj_model.neq == 2 * n  # two CONNECT rows per hinge
    start_height = sim.numpy_readout()["base_pose"][0, :, 2].copy()
    for _ in range(100):  # 100 control steps x 20 ms
        sim.step()
        r = sim.numpy_readout()
        assert r["hinge_error"].max() < 0.005
        assert tilt_degrees(r["payload_pose"][:, 3:]) < 2.0
        assert r["overflow"].max() == 0
    # the team stands: feet carry the whole weight, no base or payload on the ground
    weight = (n * rb.ROBOT_MASS + 15.0) * 9.81
    assert r["foot_force"].sum() == pytest.approx(weight, rel=0.05)
    assert r["base_contact"].max() == 0.0 and r["payload_contact"].max() == 0.0
    # spawned in its settled stance, the team does not creep down (impratio 10)
    assert np.abs(r["base_pose"][0, :, 2] - start_height).max() < 0.015


def test_default_impratio_stops_the_loaded_feet_from_creeping():
    def sink(impratio):
        sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1, sim=SimConfig(mujoco=MujocoConfig(impratio=impratio))))
        z0 = sim.numpy_readout()["base_pose"][0, :, 2].mean()
        for _ in range(100):
            sim.step()
        return z0 - sim.numpy_readout()["base_pose"][0, :, 2].mean()

    assert MujocoConfig().impratio == 10.0
    soft, stiff = sink(1.0), sink(10.0)
    assert soft > 0.03 and stiff < 0.015  # MuJoCo's default lets the team sink several cm in 2 s


def test_the_height_off_the_grid_is_its_edges_also_for_float32_points():
    """A team that walks off the terrain reads the edge's height (eval.diagnose.falls reads float32
    positions from the device; in float32 the edge clip rounded onto the last sample and indexed
    one past the grid)."""
    grid = build_terrain(TerrainConfig(kind="rough", num_levels=2, tile_size=6.0, seed=1))
    width, depth = grid.extent
    far = np.array([grid.origin[0] + width + 50.0], np.float32), np.array([grid.origin[1] + depth + 50.0], np.float32)
    assert grid.height_at(*far) == pytest.approx(grid.heights[-1, -1], abs=1e-6)
    assert grid.height_at(np.float32(grid.origin[0] - 9.0), np.float32(grid.origin[1] - 9.0)) == pytest.approx(
        grid.heights[0, 0], abs=1e-6)


def test_terrain_tiles_have_specified_statistics():
    cfg = TerrainConfig(kind="mixed", num_levels=3, tile_size=6.0, seed=1)
    grid = build_terrain(cfg)
    assert grid.columns == ("flat", "rough", "stairs_up", "stairs_down")
    k = cfg.samples_per_cell
    for level in range(3):
        d = difficulty(level, 3)
        rows, cols = grid.tile_slice(level, 0)
        assert np.all(grid.heights[rows, cols] == 0.0)
        rows, cols = grid.tile_slice(level, 1)
        rough = grid.heights[rows, cols]
        h = d * cfg.rough_max_height
        assert np.abs(rough).max() <= h + 1e-7
        cells = rough[::k, ::k]
        # every 10 cm cell is one flat block
        assert np.array_equal(np.repeat(np.repeat(cells, k, 0), k, 1), rough)
        outside = np.abs(cells) > 0  # the spawn pad is flat
        if h > 0:
            vals = cells[outside]
            assert abs(vals.mean()) < 0.1 * h
            assert vals.std() == pytest.approx(h / math.sqrt(3), rel=0.1)  # U[-h, h]
        for col, sign in ((2, 1.0), (3, -1.0)):
            rows, cols = grid.tile_slice(level, col)
            steps = np.unique(np.round(grid.heights[rows, cols] * sign, 6))
            rise = d * cfg.stair_max_height
            if rise > 0:
                assert np.allclose(np.diff(steps), rise, atol=1e-6)
                assert steps[0] == 0.0 and len(steps) > 3
    with pytest.raises(ValueError, match="unknown terrain"):
        build_terrain(TerrainConfig(kind="lava"))


def test_scanner_returns_exact_heights_on_a_staircase():
    spacing = 0.05
    x = np.arange(200) * spacing - 5.0
    steps = np.floor((x + 5.0) / 0.5) * 0.07  # 0.5 m treads, 7 cm risers along x
    heights = np.tile(steps.astype(np.float32), (200, 1))
    scanner = HeightScanner(heights, origin=(-5.0, -5.0), spacing=spacing, device="cpu")
    yaw = 0.3
    base_z = 0.6
    pose = np.array([[[0.26, 0.31, base_z, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]]], dtype=np.float32)
    out = wp.zeros((1, 1, SCAN_X, SCAN_Y), dtype=wp.float32, device="cpu")
    scanner.scan(wp.array(pose, dtype=wp.float32, device="cpu"), out)
    got = out.numpy()[0, 0]
    ix, iy = np.meshgrid(np.arange(SCAN_X), np.arange(SCAN_Y), indexing="ij")
    lx, ly = (ix - 11.5) * 0.1, (iy - 5.5) * 0.1
    wx = 0.26 + math.cos(yaw) * lx - math.sin(yaw) * ly
    expected = np.floor((wx + 5.0) / 0.5) * 0.07 - base_z
    # away from the risers (where bilinear interpolation blends two steps) the scan is exact
    frac = ((wx + 5.0) / 0.5) % 1.0
    flat = (frac > 0.15) & (frac < 0.85)
    assert flat.sum() > 150
    np.testing.assert_allclose(got[flat], expected[flat], atol=1e-5)


def test_resetting_some_worlds_leaves_the_others_untouched():
    sims = [make_sim(2, worlds=3) for _ in range(2)]
    rng = np.random.default_rng(0)
    targets = np.tile(sims[0].default_q, (3, 2, 1)) + rng.uniform(-0.2, 0.2, (3, 2, 16))
    for sim in sims:
        sim.set_inputs(targets=targets)
        for _ in range(5):
            sim.step()
    before = sims[0].state_0.joint_q.numpy().reshape(3, -1).copy()
    spawn = np.zeros((3, 4), dtype=np.float32)
    spawn[1] = (3.0, -2.0, 0.0, 0.5)
    sims[0].reset_worlds([1], spawn=spawn)
    after = sims[0].state_0.joint_q.numpy().reshape(3, -1)
    np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]])
    assert np.abs(after[1] - before[1]).max() > 1.0
    ro = sims[0].numpy_readout()
    assert ro["payload_pose"][1, :2] == pytest.approx([3.0, -2.0], abs=1e-5)
    assert ro["hinge_error"][1].max() < 1e-3  # the settled spawn pose (hinges hold to 0.4 mm)
    # the untouched worlds keep evolving exactly as in a simulation without any reset
    for sim in sims:
        for _ in range(5):
            sim.step()
    a, b = (s.state_0.joint_q.numpy().reshape(3, -1) for s in sims)
    np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])


def test_heavier_payload_raises_arm_torques_and_push_sets_velocity():
    sim = make_sim(2, worlds=2)
    sim.reset_worlds([0, 1], payload_mass=[5.0, 25.0])
    for _ in range(50):
        sim.step()
    r = sim.numpy_readout()
    assert r["payload_mass"].tolist() == [5.0, 25.0]
    # The tip stands straight above the pitch joint, so the payload's weight loads the
    # elbow (0.21 m lever): 10 kg more per arm is about 20 N m more.
    elbow = np.abs(r["joint_tau"][:, :, JOINT_NAMES.index("arm_elbow")]).mean(axis=1)
    assert elbow[1] > elbow[0] + 10.0
    # net arm force holds each payload's weight
    assert r["payload_force"][:, 2] == pytest.approx([5.0 * 9.81, 25.0 * 9.81], rel=0.1)
    # a push adds exactly the requested velocity to the payload before the physics runs
    payload = slice(sim.layout.payload_dof_local, sim.layout.payload_dof_local + 3)
    qd = sim.state_0.joint_qd.numpy().reshape(2, -1)[:, payload].copy()
    sim.set_inputs(push=[[0.5, -0.25, 0.0], [0.0, 0.0, 0.0]])
    sim.apply_inputs()
    qd2 = sim.state_0.joint_qd.numpy().reshape(2, -1)[:, payload]
    np.testing.assert_allclose(qd2 - qd, [[0.5, -0.25, 0.0], [0.0, 0.0, 0.0]], atol=1e-6)


def test_light_and_heavy_payloads_stay_finite_far_from_the_origin():
    # MuJoCo takes the dynamics about sum(m x) / body_subtreemass: left nominal, that point sat
    # tens of metres from a payload 45 m out (where the rough tiles lie) and the world blew up.
    sim = make_sim(2, worlds=4)
    masses = [5.0, 25.0, 5.0, 25.0]
    sim.reset_worlds(range(4), spawn=np.tile([1.0, -44.7, 0.0, 0.0], (4, 1)), payload_mass=masses)
    L, mw = sim.layout, sim.solver.mjw_model
    assert mw.body_subtreemass.numpy()[:, L.payload_mj_body].tolist() == masses
    rng = np.random.default_rng(0)
    for _ in range(60):
        sim.set_inputs(targets=np.tile(sim.default_q, (4, 2, 1)) + 0.25 * rng.normal(size=(4, 2, NUM_JOINTS)))
        sim.step()
    hinge = sim.numpy_readout()["hinge_error"]
    assert np.all(np.isfinite(hinge)) and hinge.max() < 0.01


def test_per_world_friction_is_written_to_the_solver():
    sim = make_sim(2, worlds=2)
    sim.reset_worlds([0, 1], friction=[0.6, 1.2])
    mu = sim.solver.mjw_model.geom_friction.numpy()[..., 0]
    team = sim.layout.geom_is_team.numpy().astype(bool)
    assert np.allclose(mu[0, team], 0.6) and np.allclose(mu[1, team], 1.2)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(team=TeamConfig(num_robots=1)), "num_robots"),
        (dict(team=TeamConfig(num_robots=7)), "num_robots"),
        (dict(team=TeamConfig(payload_mass=0.0)), "payload_mass"),
        (dict(team=TeamConfig(payload_mass=-3.0)), "payload_mass"),
        (dict(terrain=TerrainConfig(kind="lava")), "unknown terrain"),
        (dict(sim=SimConfig(capture=CaptureConfig(graph_mode="jax"))), "graph_mode must be one of"),
    ],
)
def test_bad_configurations_raise_one_clear_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TeamSim(ModelConfig(**kwargs))


@pytest.mark.parametrize("kind, column", [("rough", 0), ("stairs", 0)])
def test_feet_stand_on_cells_and_steps_without_sinking(kind, column):
    cfg = ModelConfig(team=TeamConfig(num_robots=2),
                      terrain=TerrainConfig(kind=kind, num_levels=3, tile_size=6.0), num_worlds=1)
    sim = TeamSim(cfg)
    grid = sim.terrain
    # Level 1 of 3: cells of U[-5, 5] cm, or 3.5 cm steps climbing out of the pad. The back
    # robot stands on the spawn pad, the front one on cells or the first steps; dropped
    # from just above the highest point under the team.
    center = grid.tile_centers[1, column]
    spawn = np.array([[center[0] + 2.2, center[1], 0.055 if kind == "rough" else 0.075, 0.0]], dtype=np.float32)
    sim.reset_worlds([0], spawn=spawn)
    for _ in range(50):
        sim.step()
    body_q = sim.state_0.body_q.numpy()
    shape_body, shape_xf = sim.model.shape_body.numpy(), sim.model.shape_transform.numpy()
    gaps, heights = [], []
    r = sim.numpy_readout()
    for robot in range(2):
        for k, foot in enumerate(sim.team.robots[robot].feet):
            X = body_q[shape_body[foot]]
            p = np.array(wp.transform_point(wp.transform(wp.vec3(*X[:3]), wp.quat(*X[3:])), wp.vec3(*shape_xf[foot][:3])))
            # the read-out's clearance: the same bilinear height under the foot centre
            assert r["foot_clearance"][0, robot, k] == pytest.approx(p[2] - rb.FOOT_RADIUS - grid.height_at(p[0], p[1]),
                                                                     abs=1e-5)
            if r["foot_force"][0, robot, k] > 20.0:  # stance feet
                # A sphere on blocky cells or steps rests on the highest surface under its disc.
                ang, rad = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, rb.FOOT_RADIUS, 6))
                under = grid.height_at(p[0] + rad * np.cos(ang), p[1] + rad * np.sin(ang))
                gaps.append((p[2] - rb.FOOT_RADIUS - grid.height_at(p[0], p[1]), p[2] - rb.FOOT_RADIUS - under.max()))
                heights.append(under.max())
    gaps = np.array(gaps)
    assert len(gaps) >= 6
    assert np.ptp(heights) > 0.02  # the feet really stand at different heights
    # no foot sinks below the surface under it (the bilinear height differs from MuJoCo's
    # triangulated 2.5 cm ramps by a few millimetres) and each rests on what it touches
    assert gaps[:, 0].min() > -0.006
    assert gaps[:, 1].max() < 0.003
    # MuJoCo's own measure: foot-terrain penetration stays at the contact-softness scale
    d = sim.solver.mjw_data
    n = int(d.nacon.numpy()[0])
    geoms = d.contact.geom.numpy()[:n]
    cat = sim.layout.geom_category.numpy()
    feet = (cat[geoms[:, 0]] == rb.CAT_FOOT) | (cat[geoms[:, 1]] == rb.CAT_FOOT)
    terrain = (cat[geoms[:, 0]] == rb.CAT_TERRAIN) | (cat[geoms[:, 1]] == rb.CAT_TERRAIN)
    assert np.any(feet & terrain)
    assert -d.contact.dist.numpy()[:n][feet & terrain].min() < 0.004
    assert r["hinge_error"].max() < 0.005

    # foot speeds: the foot centre's velocity v_com + w x (p - com), horizontal part, after a kick
    sim.set_inputs(push=[[1.5, -1.0, 0.0]])
    sim.step()
    body_q, body_qd, com = sim.state_0.body_q.numpy(), sim.state_0.body_qd.numpy(), sim.model.body_com.numpy()
    speeds = sim.numpy_readout()["foot_speed"][0]
    for robot in range(2):
        for k, foot in enumerate(sim.team.robots[robot].feet):
            b = shape_body[foot]
            X = wp.transform(wp.vec3(*body_q[b][:3]), wp.quat(*body_q[b][3:]))
            arm = np.array(wp.transform_point(X, wp.vec3(*shape_xf[foot][:3]))) - np.array(wp.transform_point(X, wp.vec3(*com[b])))
            v = body_qd[b][:3] + np.cross(body_qd[b][3:], arm)
            assert speeds[robot, k] == pytest.approx(np.hypot(v[0], v[1]), abs=1e-4)
    assert speeds.max() > 0.01  # the kick moves the feet (they slip a little under the load)


def test_solver_settings_reach_mujoco_warp_and_the_exported_mjcf(tmp_path):
    import mujoco

    from newtoncarry.sim.export_mjcf import export_team_mjcf

    def solver_iterations(mujoco_cfg):  # mean solver iterations under random joint targets (seeded)
        sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=4, sim=SimConfig(mujoco=mujoco_cfg)))
        rng, counts = np.random.default_rng(0), []
        for _ in range(15):
            sim.set_inputs(targets=sim.default_q + 0.5 * rng.normal(size=(4, 2, 16)))
            sim.step()
            counts.append(float(sim.solver.mjw_data.solver_niter.numpy().mean()))
        return sim.solver.mjw_model.opt, np.mean(counts)

    opt, warm = solver_iterations(MujocoConfig(warmstart=True))
    assert not opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert opt.tolerance.numpy()[0] == pytest.approx(1e-6)  # SolverMuJoCo's default
    opt, cold = solver_iterations(MujocoConfig())  # the default: no warm start
    assert opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert cold != warm  # the solve starts elsewhere (from the unconstrained accelerations)
    opt, loose = solver_iterations(MujocoConfig(warmstart=True, tolerance=1e-2, ls_tolerance=0.1))
    assert opt.tolerance.numpy()[0] == pytest.approx(1e-2) and opt.ls_tolerance.numpy()[0] == pytest.approx(0.1)
    assert loose < warm  # the loop ends sooner
    m = mujoco.MjModel.from_xml_path(export_team_mjcf(str(tmp_path / "team.xml"), team=TeamConfig(num_robots=2),
                                                      sim=SimConfig(mujoco=MujocoConfig(warmstart=False, tolerance=1e-4))))
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART and m.opt.tolerance == pytest.approx(1e-4)


def test_exported_mjcf_holds_its_stand_keyframe(tmp_path):
    mujoco = pytest.importorskip("mujoco")
    from newtoncarry.sim.export_mjcf import export_team_mjcf

    path = export_team_mjcf(str(tmp_path / "team.xml"), team=TeamConfig(num_robots=3))
    m = mujoco.MjModel.from_xml_path(path)
    d = mujoco.MjData(m)
    assert m.nu == 16 * 3 and m.neq == 2 * 3
    assert np.all(m.eq_type == mujoco.mjtEq.mjEQ_CONNECT)
    assert np.all(m.jnt_actfrcrange[m.actuator_trnid[:, 0]][:, 1] == 80.0)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)

    def anchor_errors():
        e = []
        for i in range(m.neq):
            b1, b2 = m.eq_obj1id[i], m.eq_obj2id[i]
            p1 = d.xpos[b1] + d.xmat[b1].reshape(3, 3) @ m.eq_data[i, :3]
            p2 = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ m.eq_data[i, 3:6]
            e.append(np.linalg.norm(p1 - p2))
        return np.array(e)

    mujoco.mj_forward(m, d)
    assert anchor_errors().max() < 1e-4
    for _ in range(int(2.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
        assert anchor_errors().max() < 0.005
    assert d.xpos[m.body("payload").id][2] > 0.9


def test_snapshot_restore_reproduces_the_simulation_exactly():
    sim = make_sim(2, worlds=2)
    rng = np.random.default_rng(0)
    sim.set_inputs(targets=np.tile(sim.default_q, (2, 2, 1)) + rng.uniform(-0.3, 0.3, (2, 2, 16)))
    for _ in range(5):
        sim.step()
    snap = sim.snapshot()
    for _ in range(5):
        sim.step()
    reference = sim.state_0.joint_q.numpy().copy()
    for _ in range(3):
        sim.step()
    sim.restore(snap)
    for _ in range(5):
        sim.step()
    np.testing.assert_array_equal(sim.state_0.joint_q.numpy(), reference)


def test_mixed_team_sizes_step_and_reset_in_one_batch():
    from newtoncarry.sim.simulator import MixedTeamSim

    batch = MixedTeamSim({n: ModelConfig(team=TeamConfig(num_robots=n), num_worlds=2) for n in (2, 3)})
    assert batch.num_worlds == {2: 2, 3: 2}
    batch.sims[3].reset_mask.assign(np.array([0, 1], dtype=np.int32))
    batch.sims[3].spawn.assign(np.array([[0, 0, 0, 0], [1.0, 2.0, 0, 0]], dtype=np.float32))
    batch.reset()
    for _ in range(5):
        batch.step()
    r = batch.numpy_readout()
    assert r[2]["joint_q"].shape == (2, 2, 16) and r[3]["joint_q"].shape == (2, 3, 16)
    assert r[3]["payload_pose"][1, :2] == pytest.approx([1.0, 2.0], abs=0.05)
    assert max(r[n]["hinge_error"].max() for n in (2, 3)) < 0.005
    with pytest.raises(ValueError, match="builds teams of 2"):
        MixedTeamSim({3: ModelConfig(team=TeamConfig(num_robots=2))})


def test_the_exported_mjcf_keyframe_is_newtons_reference_state(tmp_path):
    # the keyframe "stand" holds Newton's reference coordinates: stance legs, bases at their spawn
    # pose with MuJoCo's w-first quaternions (newtoncarry.sim.export_mjcf.reference_qpos)
    import mujoco

    from newtoncarry.sim.export_mjcf import export_team_mjcf

    m = mujoco.MjModel.from_xml_path(export_team_mjcf(str(tmp_path / "team.xml"), RobotConfig(),
                                                      TeamConfig(num_robots=2), SimConfig(), device="cpu"))
    qpos = m.key("stand").qpos
    root, hfe = m.joint("robot0_root").qposadr[0], m.joint("robot0_LF_HFE").qposadr[0]
    np.testing.assert_allclose(qpos[root + 3:root + 7], [1.0, 0.0, 0.0, 0.0], atol=1e-6)  # upright, w first
    assert qpos[root + 2] > 0.4  # the base above the ground, not at qpos0
    assert qpos[hfe] == pytest.approx(rb.default_joint_positions(RobotConfig())[1])
