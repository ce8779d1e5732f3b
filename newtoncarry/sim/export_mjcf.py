"""Write one team as an MJCF file that plain MuJoCo loads.

    python -m newtoncarry.sim.export_mjcf --robots N --out team.xml

The file is what ``SolverMuJoCo`` itself compiles from the Newton model (so the physics
is the same): bodies and collision primitives, 16 N position actuators with the PD gains
and force limits, the 2 N CONNECT equalities of the hinges and a ground plane; this
module adds a ``stand`` keyframe (holding pose, actuator targets at the default pose) and
the solver settings of ``SimConfig.mujoco`` (the hinge rows' ``hinge_solref`` and ``hinge_solimp``
included). It feeds the benchmark (the same model in raw MuJoCo Warp and MJX) and the
MuJoCo viewer.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from newtoncarry.config import RobotConfig, SimConfig, TeamConfig, validate_model_config, ModelConfig


def reference_qpos(model, compiled) -> np.ndarray:
    """The Newton model's reference joint coordinates as MuJoCo ``qpos``: joints matched by name
    (Newton's ``robot0/LF_HAA`` is MuJoCo's ``robot0_LF_HAA``), free joints' quaternions
    reordered from Newton's (x, y, z, w) to MuJoCo's (w, x, y, z)."""
    import mujoco

    q, starts = model.joint_q.numpy(), model.joint_q_start.numpy()
    index = {label.replace("/", "_"): i for i, label in enumerate(model.joint_label)}
    qpos = np.array(compiled.qpos0)
    for j in range(compiled.njnt):
        adr, s = compiled.jnt_qposadr[j], starts[index[compiled.joint(j).name]]
        if compiled.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            qpos[adr:adr + 3], qpos[adr + 3], qpos[adr + 4:adr + 7] = q[s:s + 3], q[s + 6], q[s + 3:s + 6]
        else:
            qpos[adr] = q[s]
    return qpos


@dataclass(frozen=True)
class TeamSpec:
    """The exported team (``spec``, with the ``stand`` keyframe) and what a plain-MuJoCo loop
    needs to read it like the simulator (``sim2sim``): per MuJoCo geom its ``robot.CAT_*``
    category, robot and foot index (as ``builder`` classifies contacts), the hinge anchors in the
    payload frame, the arm tip in the forearm frame and the default joint positions."""

    spec: object  # mujoco.MjSpec
    geom_category: np.ndarray  # [ngeom]
    geom_robot: np.ndarray  # [ngeom], -1 for the payload and the ground
    geom_foot: np.ndarray  # [ngeom], foot index 0..3, -1 otherwise
    anchors: np.ndarray  # [N, 3]
    tip_local: tuple[float, float, float]
    default_q: np.ndarray  # [16]


def team_spec(robot: RobotConfig | None = None, team: TeamConfig | None = None, sim: SimConfig | None = None,
              device=None) -> TeamSpec:
    """The team as an ``MjSpec`` (see the module docstring) with its geoms' categories."""
    import mujoco
    import warp as wp

    import newton

    import newtoncarry.sim.warp_setup as warp_setup
    from newtoncarry.sim.builder import hinge_eq_rows
    from newtoncarry.sim.robot import CAT_TERRAIN, default_joint_positions
    from newtoncarry.sim.team import build_team

    warp_setup.init()
    robot, team, sim = robot or RobotConfig(), team or TeamConfig(), sim or SimConfig()
    validate_model_config(ModelConfig(robot=robot, team=team, sim=sim, num_worlds=1))
    builder, handles = build_team(robot, team, gap=sim.contacts.contact_gap, device=device)
    builder.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=1.0, gap=sim.contacts.contact_gap))
    model = builder.finalize(device=device)
    with tempfile.TemporaryDirectory() as tmp:
        raw = os.path.join(tmp, "team.xml")
        # Newton's MuJoCo converter writes the MJCF of the model it builds (the simulator's own);
        # its INFO line names this temporary file, deleted below: kept quiet
        quiet = logging.getLogger("newton._src.solvers.mujoco.solver_mujoco")
        level = quiet.level
        quiet.setLevel(logging.WARNING)
        try:
            solver = newton.solvers.SolverMuJoCo(
                model, use_mujoco_cpu=True, save_to_mjcf=raw, **sim.mujoco.solver_options(),
                njmax=sim.contacts.njmax(team.num_robots), nconmax=sim.contacts.nconmax(team.num_robots),
            )
        finally:
            quiet.setLevel(level)
        spec = mujoco.MjSpec.from_file(raw)
        # the hinge rows' solver parameters, as the simulator sets them (builder.set_hinge_solver_params)
        for i in np.flatnonzero(hinge_eq_rows(solver, handles.hinges, builder.joint_count)[0]):
            spec.equalities[i].solref, spec.equalities[i].solimp = sim.mujoco.hinge_solref, sim.mujoco.hinge_solimp
        # The keyframe is Newton's reference state (stance legs, holding arms), not qpos0 (all zero).
        qpos = reference_qpos(model, spec.compile())
        geom_shape = np.asarray(solver.mjc_geom_to_newton_shape.numpy()).reshape(-1, len(spec.geoms))[0]
    known = (geom_shape >= 0) & (geom_shape < len(handles.shape_category))
    shape = np.where(known, geom_shape, 0)
    category = np.where(known, handles.shape_category[shape], CAT_TERRAIN).astype(np.int32)
    geom_robot = np.where(known, handles.shape_robot[shape], -1).astype(np.int32)
    geom_foot = np.where(known, handles.shape_foot[shape], -1).astype(np.int32)
    spec.modelname = f"newtoncarry_team_{team.num_robots}"
    spec.option.timestep = sim.dt
    if not sim.mujoco.warmstart:
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    compiled = spec.compile()
    # Position actuators: ctrl is the joint target; at the stand pose the targets equal
    # the joint positions they act on.
    ctrl = np.array([qpos[compiled.jnt_qposadr[compiled.actuator_trnid[a, 0]]] for a in range(compiled.nu)])
    key = spec.add_key()
    key.name = "stand"
    key.qpos = qpos.tolist()
    key.ctrl = ctrl.tolist()
    wp.synchronize()
    return TeamSpec(spec, category, geom_robot, geom_foot, np.asarray(handles.anchors, np.float64),
                    tuple(handles.robots[0].tip_local), np.asarray(default_joint_positions(robot), np.float64))


def export_team_mjcf(path: str, robot: RobotConfig | None = None, team: TeamConfig | None = None,
                     sim: SimConfig | None = None, device=None) -> str:
    xml = team_spec(robot, team, sim, device).spec.to_xml()
    with open(path, "w") as f:
        f.write(xml)
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=4, help="team size N (2..6)")
    parser.add_argument("--out", default="team.xml", help="output MJCF path")
    parser.add_argument("--payload-mass", type=float, default=TeamConfig.payload_mass)
    args = parser.parse_args(argv)
    path = export_team_mjcf(args.out, team=TeamConfig(num_robots=args.robots, payload_mass=args.payload_mass))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
