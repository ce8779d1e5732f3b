"""``MujocoConfig.hinge_solref`` / ``hinge_solimp``: the solver parameters of the hinges' CONNECT rows
(``builder.set_hinge_solver_params``)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import warp as wp

import newton
from newton.solvers import mujoco as newton_mujoco
import newtoncarry.sim.builder as builder
from newtoncarry.config import ModelConfig, MujocoConfig, SimConfig, TeamConfig, validate_model_config
from newtoncarry.overrides import override
from newtoncarry.sim.simulator import TeamSim

wp.config.quiet = True

STIFF_REF, STIFF_IMP = (0.01, 1.0), (0.95, 0.99, 0.001, 0.5, 2.0)


def eq_params(solver) -> tuple[np.ndarray, np.ndarray]:
    mw = solver.mjw_model
    return mw.eq_solref.numpy().copy(), mw.eq_solimp.numpy().copy()


def test_mujocos_values_leave_newtons_rows_bit_identical_and_the_default_is_2_dt(monkeypatch):
    """Writing MuJoCo's own solref / solimp changes no byte of the rows Newton built (the writer
    adds nothing of its own); the default time constant is 2 dt, half MuJoCo's."""
    eq = mujoco.MjSpec().add_equality()
    mujoco_ref, mujoco_imp = tuple(eq.solref), tuple(eq.solimp)
    assert mujoco_ref == (0.02, 1.0) and MujocoConfig().hinge_solimp == mujoco_imp
    assert MujocoConfig().hinge_solref == (2 * SimConfig().dt, 1.0) == STIFF_REF
    built = []
    monkeypatch.setattr(builder, "set_hinge_solver_params", lambda solver, rows, ref, imp: built.append((solver, rows)))
    scene = builder.build_scene(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=2, sim=SimConfig(device="cpu")))
    (solver, rows), = built
    before = eq_params(solver) + (solver.mj_model.eq_solref.copy(), solver.mj_model.eq_solimp.copy())
    monkeypatch.undo()
    builder.set_hinge_solver_params(solver, rows, mujoco_ref, mujoco_imp)
    after = eq_params(solver) + (solver.mj_model.eq_solref, solver.mj_model.eq_solimp)
    for a, b in zip(before, after):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    assert scene.solver.mj_model.neq == 4 and rows.all()  # every row of the team is a hinge's


def test_a_setting_lands_in_exactly_the_hinge_rows_of_every_world_and_stays_there():
    """Besides two revolute loop joints (one of them the 'hinge'), a ball loop joint and a Newton
    CONNECT equality with its own solref, whose row Newton's notify_model_changed rewrites."""
    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    inertia = wp.mat33(np.eye(3) * 0.01)
    bodies = []
    for i in range(4):
        body = b.add_link(xform=wp.transform(wp.vec3(0.3 * i, 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia)
        b.add_articulation([b.add_joint_free(body)])
        bodies.append(body)
    x = wp.transform(wp.vec3(0.15, 0.0, 0.0), wp.quat_identity())
    x_child = wp.transform(wp.vec3(-0.15, 0.0, 0.0), wp.quat_identity())
    hinge = b.add_joint_revolute(bodies[0], bodies[1], parent_xform=x, child_xform=x_child, axis=(0.0, 1.0, 0.0))
    b.add_joint_revolute(bodies[1], bodies[2], parent_xform=x, child_xform=x_child, axis=(0.0, 1.0, 0.0))
    b.add_joint_ball(bodies[2], bodies[3], parent_xform=x, child_xform=x_child)
    newton_mujoco.add_equality_connect(b, bodies[0], bodies[3], anchor=(0.45, 0.0, 0.0), solref=(0.05, 0.5))
    scene = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
    scene.replicate(b, 3)
    solver = newton.solvers.SolverMuJoCo(scene.finalize(device="cpu"), disable_contacts=True,
                                         kinematic_switchable_roots=False)  # no weld rows for the roots
    rows = builder.hinge_eq_rows(solver, [hinge], b.joint_count)
    assert rows.shape == (3, 6) and (rows.sum(axis=1) == 2).all()  # 1 equality + 2 + 2 + 1 loop-joint rows
    ref0, imp0 = eq_params(solver)
    builder.set_hinge_solver_params(solver, rows, STIFF_REF, STIFF_IMP)

    def check():
        ref, imp = eq_params(solver)
        np.testing.assert_array_equal(ref[rows], np.float32([STIFF_REF] * 6))
        np.testing.assert_array_equal(imp[rows], np.float32([STIFF_IMP] * 6))
        assert ref[~rows].tobytes() == ref0[~rows].tobytes() and imp[~rows].tobytes() == imp0[~rows].tobytes()
        np.testing.assert_array_equal(solver.mj_model.eq_solref[rows[0]], [STIFF_REF] * 2)

    check()
    assert np.float32([0.05, 0.5]).tolist() in ref0[~rows].tolist()  # the Newton equality's own
    F = newton.ModelFlags
    solver.notify_model_changed(F.CONSTRAINT_PROPERTIES | F.JOINT_PROPERTIES | F.JOINT_DOF_PROPERTIES)
    check()


@pytest.fixture(scope="module")
def stiff_sim():
    return TeamSim(ModelConfig(team=TeamConfig(num_robots=2, payload_mass=25.0), num_worlds=2,
                               sim=SimConfig(mujoco=MujocoConfig(hinge_solref=STIFF_REF, hinge_solimp=STIFF_IMP))))


def test_the_team_keeps_the_setting_through_resets_randomization_and_steps(stiff_sim, tmp_path):
    sim = stiff_sim

    def check():
        ref, imp = eq_params(sim.solver)
        assert ref.shape == (2, 4, 2) and imp.shape == (2, 4, 5)  # per world: [W, neq]
        np.testing.assert_array_equal(ref, np.broadcast_to(np.float32(STIFF_REF), ref.shape))
        np.testing.assert_array_equal(imp, np.broadcast_to(np.float32(STIFF_IMP), imp.shape))

    check()  # after the settling at build
    sim.reset_worlds([1], friction=1.2, payload_mass=10.0)
    for _ in range(3):
        sim.step()
    check()
    F = newton.ModelFlags
    sim.solver.notify_model_changed(F.CONSTRAINT_PROPERTIES | F.JOINT_PROPERTIES | F.BODY_INERTIAL_PROPERTIES)
    sim.step()
    check()
    assert np.isfinite(sim.numpy_readout()["hinge_error"]).all()

    from newtoncarry.sim.export_mjcf import export_team_mjcf

    m = mujoco.MjModel.from_xml_path(export_team_mjcf(str(tmp_path / "team.xml"), team=TeamConfig(num_robots=2),
                                                      sim=SimConfig(mujoco=MujocoConfig(hinge_solref=STIFF_REF, hinge_solimp=STIFF_IMP))))
    np.testing.assert_allclose(m.eq_solref, [STIFF_REF] * 4)
    np.testing.assert_allclose(m.eq_solimp, [STIFF_IMP] * 4)


def test_a_stiffer_hinge_closes_the_gap_of_a_loaded_standing_team():
    def gaps(solref):
        sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2, payload_mass=25.0), num_worlds=2,
                                  sim=SimConfig(mujoco=MujocoConfig(hinge_solref=solref))))  # settled for 1 s at build
        out = []
        for _ in range(25):
            sim.step()
            out.append(sim.numpy_readout()["hinge_error"].copy())
        return np.array(out)

    soft, stiff = gaps((0.02, 1.0)), gaps((0.01, 1.0))
    assert np.isfinite(soft).all() and np.isfinite(stiff).all()
    # 25 kg on two robots: about 0.56 mm and 0.20 mm (1 / timeconst^2, less the impedance's rise with the gap)
    assert stiff.mean() < 0.5 * soft.mean() and stiff.max() < 0.5 * soft.max()
    assert soft.max() < 0.002


@pytest.mark.parametrize("sim, message", [
    (SimConfig(mujoco=MujocoConfig(hinge_solref=(0.0, 1.0))), "hinge_solref"),
    (SimConfig(mujoco=MujocoConfig(hinge_solref=(0.005, 1.0))), r"timeconst >= 2 dt = 0.01 s"),
    (SimConfig(mujoco=MujocoConfig(hinge_solref=(0.02,))), "hinge_solref"),
    (SimConfig(mujoco=MujocoConfig(hinge_solref=(0.02, 0.0))), "hinge_solref"),
    (SimConfig(mujoco=MujocoConfig(hinge_solref=(float("nan"), 1.0))), "hinge_solref"),
    (SimConfig(mujoco=MujocoConfig(hinge_solimp=(1.0, 0.95, 0.001, 0.5, 2.0))), "hinge_solimp"),
    (SimConfig(mujoco=MujocoConfig(hinge_solimp=(0.9, 0.0, 0.001, 0.5, 2.0))), "hinge_solimp"),
    (SimConfig(mujoco=MujocoConfig(hinge_solimp=(0.9, 0.95, 0.001))), "hinge_solimp"),
    (SimConfig(mujoco=MujocoConfig(hinge_solimp=(0.9, 0.95, 0.0, 0.5, 2.0))), "hinge_solimp"),
    (SimConfig(mujoco=MujocoConfig(hinge_solimp=(0.9, 0.95, 0.001, 0.5, 0.5))), "hinge_solimp"),
])
def test_bad_hinge_values_are_one_clear_value_error(sim, message):
    with pytest.raises(ValueError, match=message):
        validate_model_config(ModelConfig(sim=sim))
    # 2 dt scales with dt
    validate_model_config(ModelConfig(sim=SimConfig(mujoco=MujocoConfig(hinge_solref=(0.005, 1.0)), dt=0.0025)))


def test_the_command_line_parses_the_setting_and_names_a_bad_one_in_one_line(tmp_path, monkeypatch):
    import warnings

    import scenarios.train as train

    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # train.main replaces it
    cfg = override(ModelConfig(), "sim.hinge_solref", "0.01,1")
    cfg = override(cfg, "sim.hinge_solimp", "(0.95, 0.99, 0.001, 0.5, 2)")
    assert cfg.sim.mujoco.hinge_solref == STIFF_REF and cfg.sim.mujoco.hinge_solimp == STIFF_IMP
    with pytest.raises(SystemExit, match=r"^scenarios.train: .*sim.mujoco.hinge_solref must be") as e:
        train.main(["--set", "model.sim.hinge_solref=0,1", "--out", str(tmp_path / "run")])
    assert "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()
