"""Builds W worlds of one N-robot team: the Newton model, its ``SolverMuJoCo`` and the
frozen :class:`TeamLayout` that tells the simulator where everything sits.

``config.ModelConfig`` -> :func:`build_scene` -> :class:`Scene` -> ``sim.TeamSim``.

- Model: the one-world team of ``team.build_team`` replicated W times, then one terrain
  shared by every world (a ground plane, or a heightfield; ``terrain.py``).
- Solver rows: ``njmax``/``nconmax`` grow with N (``ContactConfig``); MuJoCo Warp's default
  overflows and the team collapses. Overflow is reported per world by the simulator, so
  MuJoCo Warp's own warning is off.
- Terrain contacts: on non-flat terrain with ``sim.contacts.terrain_collider == "cells"`` the solver
  takes Newton contacts (``use_mujoco_contacts=False``), filled each substep by
  :class:`terrain_collider.CellTerrainCollider`; the heightfield stays in the model as the
  terrain's geom (contacts name it), but MuJoCo Warp no longer collides with it.
- Friction: MuJoCo takes the larger friction of a contact pair, so the terrain carries
  the lowest value of the randomization range (``friction_floor``) and each robot and
  payload geom of a world carries that world's sampled value.
- Hinges: the two CONNECT rows of each arm-to-payload hinge get ``MujocoConfig.hinge_solref`` and
  ``hinge_solimp`` in every world (:func:`set_hinge_solver_params`); Newton leaves them at MuJoCo's
  defaults.
- Per-world randomization writes MuJoCo Warp's ``geom_friction``, ``body_mass``,
  ``body_inertia`` and ``body_subtreemass``, so those get one row per world here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

import mujoco
import newton

import newtoncarry.sim.robot as rb
from newtoncarry.config import ModelConfig, validate_model_config
from newtoncarry.sim.team import TeamHandles, build_team, shape_config
from newtoncarry.sim.terrain import TerrainGrid, build_terrain
from newtoncarry.sim.terrain_collider import CellTerrainCollider

PER_WORLD_MODEL_FIELDS = ("geom_friction", "body_mass", "body_inertia", "body_subtreemass")
"""MuJoCo Warp model fields that resets randomize per world."""


@dataclass(frozen=True)
class TeamLayout:
    """Indices, sizes and geom classes of the team in the batched arrays, and its spawn
    template. All worlds are identical: world ``w``'s entry of a ``*_local`` index ``i``
    is ``w * <count>_per_world + i``. Index maps are device arrays (the kernels' inputs);
    the default pose and the nominal spawn template are host arrays."""

    num_worlds: int
    num_robots: int
    bodies_per_world: int
    coords_per_world: int
    dofs_per_world: int
    # Newton joints and bodies
    coord_local: wp.array  # [N, 16] joint_q index of each robot joint
    dof_local: wp.array  # [N, 16] joint_qd index of each robot joint
    root_coord_local: wp.array  # [N + 1] joint_q start of the free joints: robot bases, then payload
    root_dof_local: wp.array  # [N + 1] joint_qd start of the same
    payload_dof_local: int  # joint_qd start of the payload's free joint
    payload_body: int
    base_local: wp.array  # [N] base body of each robot
    fore_local: wp.array  # [N] forearm body of each robot
    tip_local: wp.vec3  # arm tip in the forearm frame
    foot_local: wp.array  # [N, 4] body of each foot sphere (the shank), LEG_NAMES order
    foot_offset: wp.array  # [N, 4] vec3, foot-sphere centre in that body's frame
    anchors: wp.array  # [N] vec3, hinge anchors in the payload frame
    # MuJoCo Warp
    mj_dof: wp.array  # [N, 16] MuJoCo dof of each robot joint
    geom_category: wp.array  # [ngeom] robot.CAT_* of each MuJoCo geom
    geom_robot: wp.array  # [ngeom] robot of each geom, -1 for payload and terrain
    geom_foot: wp.array  # [ngeom] foot 0..3 of each foot geom, -1 otherwise
    geom_is_team: wp.array  # [ngeom] 1 for robot and payload geoms (friction randomized), 0 for terrain
    payload_mj_body: int
    nominal_payload_mass: float
    nominal_payload_inertia: wp.vec3  # principal inertia at the nominal mass
    # Poses (host)
    default_q: np.ndarray  # [16] joint positions of the stance; joint targets after a reset
    spawn_pose: np.ndarray  # [N + 1, 7] robot bases, then payload, in the spawn frame (x, y, z, qx, qy, qz, qw)
    spawn_q: np.ndarray  # [N, 16] joint angles at spawn


@dataclass(frozen=True)
class Scene:
    """What :func:`build_scene` makes: everything the simulator steps, built once."""

    model: newton.Model
    solver: newton.solvers.SolverMuJoCo
    terrain: TerrainGrid
    team: TeamHandles
    layout: TeamLayout
    terrain_contacts: CellTerrainCollider | None
    """Fills the solver's contacts each substep, or None where MuJoCo Warp collides itself."""


def build_scene(cfg: ModelConfig, friction_floor: float = 0.5) -> Scene:
    """Model, solver and layout of ``cfg.num_worlds`` worlds on ``cfg.sim.device``;
    ``friction_floor`` is the terrain's friction."""
    validate_model_config(cfg)
    device = wp.get_device(cfg.sim.device)
    team_builder, team = build_team(cfg.robot, cfg.team, gap=cfg.sim.contacts.contact_gap, device=device)
    terrain = build_terrain(cfg.terrain)
    cells = not terrain.is_flat and cfg.sim.contacts.terrain_collider == "cells"
    model = _build_model(cfg, team_builder, terrain, friction_floor, device, stand_in_heights=cells)
    solver = _build_solver(cfg, model, cells)
    set_hinge_solver_params(solver, hinge_eq_rows(solver, team.hinges, team_builder.joint_count),
                            cfg.sim.mujoco.hinge_solref, cfg.sim.mujoco.hinge_solimp)
    layout = _build_layout(cfg, team_builder, team, model, solver)
    collider = None
    if cells:
        n = cfg.team.num_robots
        collider = CellTerrainCollider(model, terrain, contact_max=solver.mjw_data.naconmax,
                                       contacts_per_world=cfg.sim.contacts.terrain_contacts(n),
                                       max_spacing=cfg.sim.contacts.proxy_spacing)
    return Scene(model=model, solver=solver, terrain=terrain, team=team, layout=layout, terrain_contacts=collider)


def _build_model(cfg: ModelConfig, team_builder: newton.ModelBuilder, grid: TerrainGrid, friction_floor: float,
                 device, stand_in_heights: bool = False) -> newton.Model:
    """``stand_in_heights``: the terrain's geom is a 2 x 2 heightfield over the grid's extent and
    height range. With the cell collider no solver reads the geom's samples, and Newton turns
    every heightfield into a triangle mesh with a BVH (2 GB for the 6.9 M samples of the mixed
    grid)."""
    scene = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
    scene.replicate(team_builder, cfg.num_worlds)
    ground = shape_config(cfg.sim.contacts.contact_gap)
    ground.mu = friction_floor
    if grid.is_flat:
        scene.add_ground_plane(cfg=ground)
    else:
        ny, nx = grid.heights.shape
        hx, hy = (nx - 1) * grid.spacing / 2, (ny - 1) * grid.spacing / 2
        lo, hi = float(grid.heights.min()), float(grid.heights.max())
        data = np.array([[lo, hi], [hi, lo]], dtype=np.float32) if stand_in_heights else grid.heights
        hf = newton.Heightfield(data=data, nrow=data.shape[0], ncol=data.shape[1], hx=hx, hy=hy, min_z=lo,
                                max_z=max(hi, lo + 1e-3))
        center = wp.vec3(grid.origin[0] + hx, grid.origin[1] + hy, 0.0)
        scene.add_shape_heightfield(xform=wp.transform(center, wp.quat_identity()), heightfield=hf, cfg=ground)
    return scene.finalize(device=device)


def _build_solver(cfg: ModelConfig, model: newton.Model, cell_contacts: bool) -> newton.solvers.SolverMuJoCo:
    mujoco_cfg, contacts, n = cfg.sim.mujoco, cfg.sim.contacts, cfg.team.num_robots
    # With cell contacts the solver holds Newton's contacts for the other pairs plus the terrain's.
    nconmax = contacts.nconmax(n) + (contacts.terrain_contacts(n) if cell_contacts else 0)
    solver = newton.solvers.SolverMuJoCo(
        model, **mujoco_cfg.solver_options(), njmax=contacts.njmax(n), nconmax=nconmax,
        kinematic_switchable_roots=False, use_mujoco_contacts=not cell_contacts,
    )
    mw = solver.mjw_model
    mw.opt.warn_overflow = 0  # reported per world through Readout.overflow
    if not mujoco_cfg.warmstart:
        mw.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    if cfg.num_worlds > 1:
        for name in PER_WORLD_MODEL_FIELDS:
            arr = getattr(mw, name)
            if arr.shape[0] != cfg.num_worlds:  # MuJoCo Warp keeps one row for fields no world changed
                setattr(mw, name, wp.array(np.repeat(arr.numpy(), cfg.num_worlds, axis=0), dtype=arr.dtype,
                                           device=model.device))
    return solver


def hinge_eq_rows(solver: newton.solvers.SolverMuJoCo, hinges, joints_per_world: int) -> np.ndarray:
    """``[W, neq]`` bool: the MuJoCo equality rows that ``SolverMuJoCo`` made from the revolute loop
    joints ``hinges`` (one world's Newton joint indices; world ``w``'s are offset by
    ``w * joints_per_world``), two CONNECT rows per hinge and world."""
    by_joint = solver.mjc_eq_to_newton_jnt.numpy()
    W = by_joint.shape[0]
    joints = (np.arange(W)[:, None] * joints_per_world + np.asarray(hinges)[None, :]).ravel()
    # jnt_connect_hinge_side is +-1 exactly on the CONNECT pairs of revolute loop joints
    rows = np.isin(by_joint, joints) & (solver.jnt_connect_hinge_side.numpy() != 0)
    if not np.all(rows.sum(axis=1) == 2 * len(hinges)):
        raise RuntimeError(f"expected two CONNECT rows per hinge and world, got {rows.sum(axis=1).tolist()}")
    return rows


def set_hinge_solver_params(solver: newton.solvers.SolverMuJoCo, rows: np.ndarray, solref, solimp) -> None:
    """Write ``solref``/``solimp`` into the equality ``rows`` (:func:`hinge_eq_rows`) of every world.
    Newton sets no solver parameters on loop-joint rows and never rewrites them (its
    ``notify_model_changed`` writes only rows of Newton equality constraints)."""
    mw = solver.mjw_model
    for arr, value in ((mw.eq_solref, solref), (mw.eq_solimp, solimp)):
        if arr.shape != rows.shape:
            raise RuntimeError(f"MuJoCo Warp's {arr.shape} equality parameters are not per world {rows.shape}")
        values = arr.numpy().copy()  # .copy(): a view on the CPU
        values[rows] = value
        arr.assign(values)
    # the CPU model's template world, for whoever reads it (its own step is not used)
    solver.mj_model.eq_solref[rows[0]] = solref
    solver.mj_model.eq_solimp[rows[0]] = solimp


def _build_layout(cfg: ModelConfig, tb: newton.ModelBuilder, h: TeamHandles, m: newton.Model,
                  s: newton.solvers.SolverMuJoCo) -> TeamLayout:
    W, N, dev = cfg.num_worlds, cfg.team.num_robots, m.device
    assert m.body_count == W * tb.body_count and m.joint_coord_count == W * tb.joint_coord_count
    i32 = lambda values: wp.array(values, dtype=wp.int32, device=dev)  # noqa: E731
    qs, ds = tb.joint_q_start, tb.joint_qd_start
    coord_local = np.array([[qs[j] for j in r.joints[1:]] for r in h.robots], dtype=np.int32)
    dof_local = np.array([[ds[j] for j in r.joints[1:]] for r in h.robots], dtype=np.int32)
    roots = [r.joints[0] for r in h.robots] + [h.payload_joint]

    # MuJoCo-side maps (template world 0; all worlds are identical).
    jnt_to_dof = s.mjc_jnt_to_newton_dof.numpy()[0]
    mj_dof_of_newton = {int(d): int(s.mj_model.jnt_dofadr[j]) for j, d in enumerate(jnt_to_dof) if d >= 0}
    geom_shape = s.mjc_geom_to_newton_shape.numpy()[0]
    shape_world = m.shape_world.numpy()
    cat = np.full(geom_shape.size, rb.CAT_NONE, dtype=np.int32)
    robot_of = np.full(geom_shape.size, -1, dtype=np.int32)
    foot_of = np.full(geom_shape.size, -1, dtype=np.int32)
    for g, shape in enumerate(geom_shape):
        if shape < 0:
            continue
        if shape_world[shape] < 0:
            cat[g] = rb.CAT_TERRAIN
            continue
        local = shape - shape_world[shape] * tb.shape_count
        cat[g], robot_of[g], foot_of[g] = h.shape_category[local], h.shape_robot[local], h.shape_foot[local]
    payload_mj_body = int(np.nonzero(s.mjc_body_to_newton.numpy()[0] == h.payload)[0][0])
    inertia = s.mjw_model.body_inertia.numpy()
    inertia = inertia.reshape(-1, inertia.shape[-2], 3)[0, payload_mj_body]

    # Spawn template: the reference pose (bases at stand height, arms holding).
    poses = [wp.transform(wp.vec3(x, y, h.base_height), wp.quat_identity()) for x, y in h.layout]
    poses.append(wp.transform(wp.vec3(0.0, 0.0, h.payload_height), wp.quat_identity()))
    default_q = rb.default_joint_positions(cfg.robot)
    feet = np.array([r.feet for r in h.robots])  # [N, 4] shapes of the template world
    foot_offset = np.array([[tb.shape_transform[f][:3] for f in row] for row in feet], dtype=np.float32)
    return TeamLayout(
        num_worlds=W, num_robots=N, bodies_per_world=tb.body_count, coords_per_world=tb.joint_coord_count,
        dofs_per_world=tb.joint_dof_count,
        coord_local=i32(coord_local), dof_local=i32(dof_local),
        root_coord_local=i32([qs[j] for j in roots]), root_dof_local=i32([ds[j] for j in roots]),
        payload_dof_local=ds[h.payload_joint], payload_body=h.payload,
        base_local=i32([r.base for r in h.robots]), fore_local=i32([r.fore for r in h.robots]),
        tip_local=wp.vec3(*h.robots[0].tip_local),
        foot_local=i32(np.array([[tb.shape_body[f] for f in row] for row in feet])),
        foot_offset=wp.array(foot_offset, dtype=wp.vec3, device=dev), anchors=wp.array(h.anchors, dtype=wp.vec3, device=dev),
        mj_dof=i32(np.vectorize(mj_dof_of_newton.__getitem__)(dof_local).astype(np.int32)),
        geom_category=i32(cat), geom_robot=i32(robot_of), geom_foot=i32(foot_of),
        geom_is_team=i32(((cat != rb.CAT_TERRAIN) & (cat != rb.CAT_NONE)).astype(np.int32)),
        payload_mj_body=payload_mj_body, nominal_payload_mass=float(cfg.team.payload_mass),
        nominal_payload_inertia=wp.vec3(*inertia),
        default_q=default_q,
        spawn_pose=np.array([[*p.p, *p.q] for p in poses], dtype=np.float32),
        spawn_q=np.tile(default_q, (N, 1)).astype(np.float32),
    )
