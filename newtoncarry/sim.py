"""The team simulation: W worlds of one N-robot team on Newton's ``SolverMuJoCo``.

This is the only module that touches Newton's ``Model``/``Solver``/``State``. Its
interface is a handful of Warp arrays:

- inputs: ``targets [W, N, 16]`` joint position targets and ``push [W, 3]`` payload
  velocity kicks, read by :meth:`TeamSim.step`; ``reset_mask [W]``, ``spawn [W, 4]``
  (x, y, z, yaw), ``friction [W]`` and ``payload_mass [W]``, read by :meth:`TeamSim.reset`.
- outputs: :class:`Readout`, a set of arrays refreshed after every step and reset.

Everything runs on the device with no host synchronisation, so one control step
(``substeps`` physics steps plus the read-out) is captured once as a Warp graph and
replayed. ``bridge.py`` hands these arrays to JAX without copies.

Choices worth knowing:

- Solver rows: ``njmax``/``nconmax`` grow with N (``SimConfig``); MuJoCo Warp's default
  overflows and the team collapses. Overflow bits of every substep are OR-ed into
  ``Readout.overflow`` so that the environment can count and reset such worlds.
- Randomization writes MuJoCo Warp's per-world ``geom_friction`` and the payload's
  ``body_mass``/``body_inertia`` directly for the reset worlds, inside the captured
  graph. The constraint-softness weights (``body_invweight0``) stay those of the
  nominal mass, which only rescales the payload contacts' regularisation slightly;
  a full ``notify_model_changed`` would recompute all worlds on every reset.
- Friction: MuJoCo takes the larger friction of a contact pair, so the terrain carries
  the lowest value of the randomization range and every robot and payload geom of a
  world carries that world's sampled value.
- The net force of the arms on the payload is measured from the payload's momentum
  over the control step, F = m dv/dt - m g: exact on average as long as the payload
  touches nothing else (payload-ground contact ends the episode).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import warp as wp

import newton
from mujoco_warp._src.support import contact_force_fn
from mujoco_warp._src.types import vec5

from . import robot as rb
from . import warp_setup
from .config import ModelConfig, validate_model_config
from .heightscan import SCAN_X, SCAN_Y, HeightScanner
from .team import TeamHandles, build_team, shape_config
from .terrain import TerrainGrid, build_terrain

GRAVITY = 9.81


@dataclass
class Readout:
    """Per-world state after a step or reset (Warp arrays on the simulation device).
    Poses are (x, y, z, qx, qy, qz, qw) in the world frame, velocities (linear, angular)
    in the world frame, linear at the centre of mass."""

    payload_pose: wp.array  # [W, 7]
    payload_vel: wp.array  # [W, 6]
    payload_force: wp.array  # [W, 3] net arm force on the payload over the last control step [N]
    payload_mass: wp.array  # [W]
    base_pose: wp.array  # [W, N, 7]
    base_vel: wp.array  # [W, N, 6]
    joint_q: wp.array  # [W, N, 16]
    joint_qd: wp.array  # [W, N, 16]
    joint_tau: wp.array  # [W, N, 16] actuator torques of the last substep [N m]
    foot_force: wp.array  # [W, N, 4] normal ground force on each foot [N]
    base_contact: wp.array  # [W, N] normal ground force on the base [N]
    leg_contact: wp.array  # [W, N] normal ground force on hips, thighs, shanks [N]
    payload_contact: wp.array  # [W] normal ground force on the payload [N]
    hinge_error: wp.array  # [W, N] distance of each arm tip from its payload anchor [m]
    height_scan: wp.array  # [W, N, 24, 12] terrain height minus base height [m]
    overflow: wp.array  # [W] int32, MuJoCo Warp overflow bits OR-ed over the control step

    @staticmethod
    def allocate(W: int, N: int, device) -> Readout:
        f32 = wp.float32
        z = lambda *shape: wp.zeros(shape, dtype=f32, device=device)  # noqa: E731
        return Readout(
            payload_pose=z(W, 7), payload_vel=z(W, 6), payload_force=z(W, 3), payload_mass=z(W),
            base_pose=z(W, N, 7), base_vel=z(W, N, 6), joint_q=z(W, N, 16), joint_qd=z(W, N, 16),
            joint_tau=z(W, N, 16), foot_force=z(W, N, 4), base_contact=z(W, N), leg_contact=z(W, N),
            payload_contact=z(W), hinge_error=z(W, N), height_scan=z(W, N, SCAN_X, SCAN_Y),
            overflow=wp.zeros(W, dtype=wp.int32, device=device),
        )

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in fields(self)]


# ----------------------------------------------------------------------------------------
# Kernels


@wp.kernel
def write_targets_kernel(
    targets: wp.array3d[wp.float32],  # [W, N, 16]
    coord_local: wp.array2d[wp.int32],  # [N, 16]
    coords_per_world: int,
    target_q: wp.array[wp.float32],
):
    w, r, k = wp.tid()
    target_q[w * coords_per_world + coord_local[r, k]] = targets[w, r, k]


@wp.kernel
def push_payload_kernel(
    push: wp.array2d[wp.float32],  # [W, 3]
    payload_dof: int,
    dofs_per_world: int,
    joint_qd: wp.array[wp.float32],
    prev_vel: wp.array2d[wp.float32],  # [W, 3] payload velocity at the start of the control step
):
    w = wp.tid()
    d = w * dofs_per_world + payload_dof
    for i in range(3):
        joint_qd[d + i] = joint_qd[d + i] + push[w, i]
        prev_vel[w, i] = joint_qd[d + i]


@wp.kernel
def accumulate_overflow_kernel(src: wp.array[wp.int32], dst: wp.array[wp.int32]):
    w = wp.tid()
    dst[w] = dst[w] | src[w]


@wp.kernel
def clear_contacts_kernel(
    foot_force: wp.array3d[wp.float32], base_contact: wp.array2d[wp.float32],
    leg_contact: wp.array2d[wp.float32], payload_contact: wp.array[wp.float32],
):
    w, r = wp.tid()
    for k in range(4):
        foot_force[w, r, k] = 0.0
    base_contact[w, r] = 0.0
    leg_contact[w, r] = 0.0
    if r == 0:
        payload_contact[w] = 0.0


@wp.kernel
def classify_contacts_kernel(
    opt_cone: int,
    contact_frame: wp.array[wp.mat33],
    contact_friction: wp.array[vec5],
    contact_dim: wp.array[int],
    contact_efc_address: wp.array2d[int],
    contact_adhesion: wp.array[float],
    contact_worldid: wp.array[int],
    contact_geom: wp.array[wp.vec2i],
    efc_force: wp.array2d[float],
    njmax: int,
    nacon: wp.array[int],
    geom_category: wp.array[wp.int32],  # [ngeom] category of each MuJoCo geom (template world)
    geom_robot: wp.array[wp.int32],
    geom_foot: wp.array[wp.int32],
    foot_force: wp.array3d[wp.float32],
    base_contact: wp.array2d[wp.float32],
    leg_contact: wp.array2d[wp.float32],
    payload_contact: wp.array[wp.float32],
):
    c = wp.tid()
    if c >= nacon[0]:
        return
    g = contact_geom[c]
    ca = geom_category[g[0]]
    cb = geom_category[g[1]]
    other = int(-1)
    if ca == rb.CAT_TERRAIN and cb != rb.CAT_TERRAIN:
        other = g[1]
    if cb == rb.CAT_TERRAIN and ca != rb.CAT_TERRAIN:
        other = g[0]
    if other < 0:
        return
    w = contact_worldid[c]
    f = contact_force_fn(opt_cone, contact_frame, contact_friction, contact_dim, contact_efc_address,
                         contact_adhesion, efc_force, njmax, nacon, w, c, False)
    fn = wp.max(f[0], 0.0)
    cat = geom_category[other]
    r = geom_robot[other]
    if cat == rb.CAT_FOOT:
        wp.atomic_add(foot_force, w, r, geom_foot[other], fn)
    elif cat == rb.CAT_BASE:
        wp.atomic_add(base_contact, w, r, fn)
    elif cat == rb.CAT_LEG:
        wp.atomic_add(leg_contact, w, r, fn)
    elif cat == rb.CAT_PAYLOAD:
        wp.atomic_add(payload_contact, w, fn)


@wp.func
def write_pose(out: wp.array3d[wp.float32], w: int, r: int, x: wp.transform):
    p = wp.transform_get_translation(x)
    q = wp.transform_get_rotation(x)
    for i in range(3):
        out[w, r, i] = p[i]
    for i in range(4):
        out[w, r, 3 + i] = q[i]


@wp.kernel
def readout_kernel(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    joint_q: wp.array[wp.float32],
    joint_qd: wp.array[wp.float32],
    qfrc_actuator: wp.array2d[wp.float32],  # [W, nv] MuJoCo Warp
    bodies_per_world: int,
    coords_per_world: int,
    dofs_per_world: int,
    base_local: wp.array[wp.int32],  # [N]
    fore_local: wp.array[wp.int32],  # [N]
    payload_local: int,
    coord_local: wp.array2d[wp.int32],  # [N, 16]
    dof_local: wp.array2d[wp.int32],  # [N, 16]
    mj_dof: wp.array2d[wp.int32],  # [N, 16]
    tip_local: wp.vec3,
    anchors: wp.array[wp.vec3],  # [N] in the payload frame
    control_dt: float,
    prev_payload_vel: wp.array2d[wp.float32],
    payload_mass: wp.array[wp.float32],
    # outputs
    payload_pose: wp.array2d[wp.float32],
    payload_vel: wp.array2d[wp.float32],
    payload_force: wp.array2d[wp.float32],
    base_pose: wp.array3d[wp.float32],
    base_vel: wp.array3d[wp.float32],
    q_out: wp.array3d[wp.float32],
    qd_out: wp.array3d[wp.float32],
    tau_out: wp.array3d[wp.float32],
    hinge_error: wp.array2d[wp.float32],
):
    w, r = wp.tid()
    b0 = w * bodies_per_world
    xb = body_q[b0 + base_local[r]]
    write_pose(base_pose, w, r, xb)
    vb = body_qd[b0 + base_local[r]]
    for i in range(6):
        base_vel[w, r, i] = vb[i]
    for k in range(16):
        q_out[w, r, k] = joint_q[w * coords_per_world + coord_local[r, k]]
        qd_out[w, r, k] = joint_qd[w * dofs_per_world + dof_local[r, k]]
        tau_out[w, r, k] = qfrc_actuator[w, mj_dof[r, k]]
    xp = body_q[b0 + payload_local]
    tip = wp.transform_point(body_q[b0 + fore_local[r]], tip_local)
    anchor = wp.transform_point(xp, anchors[r])
    hinge_error[w, r] = wp.length(tip - anchor)
    if r == 0:
        p = wp.transform_get_translation(xp)
        q = wp.transform_get_rotation(xp)
        vp = body_qd[b0 + payload_local]
        for i in range(3):
            payload_pose[w, i] = p[i]
        for i in range(4):
            payload_pose[w, 3 + i] = q[i]
        for i in range(6):
            payload_vel[w, i] = vp[i]
        m = payload_mass[w]
        for i in range(3):
            payload_force[w, i] = m * (vp[i] - prev_payload_vel[w, i]) / control_dt
        payload_force[w, 2] = payload_force[w, 2] + m * 9.81


@wp.kernel
def reset_worlds_kernel(
    mask: wp.array[wp.int32],  # [W]
    spawn: wp.array2d[wp.float32],  # [W, 4] x, y, z, yaw of the spawn frame
    root_pose: wp.array[wp.transform],  # [N + 1] robot bases, then payload, in the spawn frame
    spawn_q: wp.array2d[wp.float32],  # [N, 16] joint angles of the spawn template
    root_coord_local: wp.array[wp.int32],  # [N + 1] free joints (robots, then payload)
    root_dof_local: wp.array[wp.int32],
    coord_local: wp.array2d[wp.int32],
    dof_local: wp.array2d[wp.int32],
    default_q: wp.array[wp.float32],  # [16] joint targets after a reset
    coords_per_world: int,
    dofs_per_world: int,
    joint_q: wp.array[wp.float32],
    joint_qd: wp.array[wp.float32],
    target_q: wp.array[wp.float32],
    world_mask: wp.array[wp.bool],  # [W + 1] for SolverMuJoCo.reset
    prev_payload_vel: wp.array2d[wp.float32],
):
    w, r = wp.tid()  # r in 0..N (N = payload)
    n = spawn_q.shape[0]
    if r == 0:
        world_mask[w] = mask[w] != 0
        if w == 0:
            world_mask[mask.shape[0]] = False
    if mask[w] == 0:
        return
    frame = wp.transform(wp.vec3(spawn[w, 0], spawn[w, 1], spawn[w, 2]),
                         wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), spawn[w, 3]))
    x = wp.transform_multiply(frame, root_pose[r])
    p = wp.transform_get_translation(x)
    q = wp.transform_get_rotation(x)
    c = w * coords_per_world + root_coord_local[r]
    d = w * dofs_per_world + root_dof_local[r]
    for i in range(3):
        joint_q[c + i] = p[i]
    for i in range(4):
        joint_q[c + 3 + i] = q[i]
    for i in range(6):
        joint_qd[d + i] = 0.0
    if r < n:
        for k in range(16):
            idx = w * coords_per_world + coord_local[r, k]
            joint_q[idx] = spawn_q[r, k]
            target_q[idx] = default_q[k]
            joint_qd[w * dofs_per_world + dof_local[r, k]] = 0.0
    else:
        for i in range(3):
            prev_payload_vel[w, i] = 0.0


@wp.kernel
def scrub_nonfinite_kernel(mask: wp.array[wp.int32], values: wp.array2d[wp.float32]):
    w, i = wp.tid()
    if mask[w] != 0 and not wp.isfinite(values[w, i]):
        values[w, i] = 0.0


@wp.kernel
def expand_mask_kernel(mask: wp.array[wp.int32], per_world: int, out: wp.array[wp.bool]):
    i = wp.tid()
    out[i] = mask[i / per_world] != 0


@wp.kernel
def randomize_kernel(
    mask: wp.array[wp.int32],
    friction: wp.array[wp.float32],
    payload_mass: wp.array[wp.float32],
    nominal_mass: float,
    nominal_inertia: wp.vec3,
    geom_is_team: wp.array[wp.int32],  # [ngeom]
    payload_mj_body: int,
    geom_friction: wp.array2d[wp.vec3],
    body_mass: wp.array2d[wp.float32],
    body_inertia: wp.array2d[wp.vec3],
    mass_out: wp.array[wp.float32],
):
    w, g = wp.tid()
    if mask[w] == 0:
        return
    if geom_is_team[g] != 0:
        f = geom_friction[w, g]
        geom_friction[w, g] = wp.vec3(friction[w], f[1], f[2])
    if g == 0:
        m = payload_mass[w]
        body_mass[w, payload_mj_body] = m
        body_inertia[w, payload_mj_body] = nominal_inertia * (m / nominal_mass)
        mass_out[w] = m


# ----------------------------------------------------------------------------------------


class TeamSim:
    """W worlds of one N-robot team, stepped by ``SolverMuJoCo`` (MuJoCo Warp)."""

    def __init__(self, cfg: ModelConfig, friction_floor: float = 0.5):
        warp_setup.init()
        validate_model_config(cfg)
        self.cfg = cfg
        self.num_worlds = W = cfg.num_worlds
        self.num_robots = N = cfg.team.num_robots
        self.device = wp.get_device(cfg.sim.device)
        self.control_dt = cfg.sim.dt * cfg.sim.substeps

        team_builder, self.team = build_team(cfg.robot, cfg.team, gap=cfg.sim.contact_gap, device=self.device)
        self.terrain: TerrainGrid = build_terrain(cfg.terrain)
        self.model = self._build_model(team_builder, friction_floor)
        self.solver = newton.solvers.SolverMuJoCo(
            self.model, solver=cfg.sim.solver, integrator=cfg.sim.integrator, cone=cfg.sim.cone,
            iterations=cfg.sim.iterations, ls_iterations=cfg.sim.ls_iterations, impratio=cfg.sim.impratio,
            njmax=cfg.sim.njmax(N), nconmax=cfg.sim.nconmax(N), kinematic_switchable_roots=False,
        )
        self.solver.mjw_model.opt.warn_overflow = 0  # reported per world through Readout.overflow
        self.state_0, self.state_1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)

        self._init_indices(team_builder)
        self.scanner = HeightScanner(self.terrain.heights, self.terrain.origin, self.terrain.spacing, self.device)
        dev = self.device
        # Inputs, written by the caller (or by bridge.py from JAX) before step()/reset().
        self.targets = wp.array(np.tile(self.default_q, (W, N, 1)), dtype=wp.float32, device=dev)
        self.push = wp.zeros((W, 3), dtype=wp.float32, device=dev)
        self.reset_mask = wp.zeros(W, dtype=wp.int32, device=dev)
        self.spawn = wp.zeros((W, 4), dtype=wp.float32, device=dev)
        self.friction = wp.full(W, cfg.robot.foot_friction, dtype=wp.float32, device=dev)
        self.payload_mass = wp.full(W, cfg.team.payload_mass, dtype=wp.float32, device=dev)
        # Internal buffers.
        self._world_mask = wp.zeros(W + 1, dtype=wp.bool, device=dev)
        self._art_mask = wp.zeros(self.model.articulation_count, dtype=wp.bool, device=dev)
        self._prev_payload_vel = wp.zeros((W, 3), dtype=wp.float32, device=dev)
        self.readout = Readout.allocate(W, N, dev)
        self.readout.payload_mass.fill_(cfg.team.payload_mass)
        self._step_graph = None
        self._reset_graph = None
        self._refresh_readout()
        if cfg.sim.settle_time > 0.0:
            self._settle_spawn(int(round(cfg.sim.settle_time / self.control_dt)))

    def _settle_spawn(self, steps: int) -> None:
        """Let the team settle under the default targets on the flat pad of the first
        tile, then make that equilibrium the spawn template, so that episodes start at
        rest instead of sagging (about 8 cm with kp = 80) in their first half second."""
        W = self.num_worlds
        pad = self.terrain.tile_centers[0, 0]
        self.reset_worlds(range(W), spawn=np.tile([pad[0], pad[1], 0.0, 0.0], (W, 1)))
        for _ in range(steps):
            self.step()
        body_q = self.state_0.body_q.numpy()[: self.bodies_per_world]
        h = self.team
        payload = wp.transform(wp.vec3(*body_q[h.payload][:3]), wp.quat(*body_q[h.payload][3:]))
        fwd = wp.quat_rotate(wp.transform_get_rotation(payload), wp.vec3(1.0, 0.0, 0.0))
        frame = wp.transform(wp.vec3(payload.p[0], payload.p[1], 0.0),
                             wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(np.arctan2(fwd[1], fwd[0]))))
        inv = wp.transform_inverse(frame)
        bodies = [r.base for r in h.robots] + [h.payload]
        poses = [wp.transform_multiply(inv, wp.transform(wp.vec3(*body_q[b][:3]), wp.quat(*body_q[b][3:]))) for b in bodies]
        self.spawn_root_pose.assign(np.array([list(p.p) + list(p.q) for p in poses], dtype=np.float32))
        q = self.state_0.joint_q.numpy()[: self.coords_per_world]
        self.spawn_q.assign(q[self.coord_local.numpy()])
        self.reset_worlds(range(W), spawn=np.tile([pad[0], pad[1], 0.0, 0.0], (W, 1)))
        self.reset_mask.zero_()

    # ------------------------------------------------------------------ building
    def _build_model(self, team_builder: newton.ModelBuilder, friction_floor: float) -> newton.Model:
        cfg = self.cfg
        scene = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
        scene.replicate(team_builder, self.num_worlds)
        ground = shape_config(cfg.sim.contact_gap)
        ground.mu = friction_floor
        grid = self.terrain
        if grid.is_flat:
            self.terrain_shape = scene.add_ground_plane(cfg=ground)
        else:
            ny, nx = grid.heights.shape
            hx, hy = (nx - 1) * grid.spacing / 2, (ny - 1) * grid.spacing / 2
            lo, hi = float(grid.heights.min()), float(grid.heights.max())
            hf = newton.Heightfield(data=grid.heights, nrow=ny, ncol=nx, hx=hx, hy=hy, min_z=lo, max_z=max(hi, lo + 1e-3))
            center = wp.vec3(grid.origin[0] + hx, grid.origin[1] + hy, 0.0)
            self.terrain_shape = scene.add_shape_heightfield(xform=wp.transform(center, wp.quat_identity()),
                                                             heightfield=hf, cfg=ground)
        return scene.finalize(device=self.device)

    def _init_indices(self, tb: newton.ModelBuilder) -> None:
        W, N, m, dev = self.num_worlds, self.num_robots, self.model, self.device
        self.bodies_per_world = tb.body_count
        self.coords_per_world = tb.joint_coord_count
        self.dofs_per_world = tb.joint_dof_count
        assert m.body_count == W * tb.body_count and m.joint_coord_count == W * tb.joint_coord_count
        h = self.team
        qs, ds = tb.joint_q_start, tb.joint_qd_start
        coord_local = np.array([[qs[j] for j in r.joints[1:]] for r in h.robots], dtype=np.int32)
        dof_local = np.array([[ds[j] for j in r.joints[1:]] for r in h.robots], dtype=np.int32)
        roots = [r.joints[0] for r in h.robots] + [h.payload_joint]
        self.coord_local = wp.array(coord_local, dtype=wp.int32, device=dev)
        self.dof_local = wp.array(dof_local, dtype=wp.int32, device=dev)
        self.root_coord_local = wp.array([qs[j] for j in roots], dtype=wp.int32, device=dev)
        self.root_dof_local = wp.array([ds[j] for j in roots], dtype=wp.int32, device=dev)
        self.payload_dof_local = ds[h.payload_joint]
        self.base_local = wp.array([r.base for r in h.robots], dtype=wp.int32, device=dev)
        self.fore_local = wp.array([r.fore for r in h.robots], dtype=wp.int32, device=dev)
        self.anchors = wp.array(h.anchors, dtype=wp.vec3, device=dev)
        # Spawn template: the reference pose (bases at stand height, arms holding).
        poses = [wp.transform(wp.vec3(x, y, h.base_height), wp.quat_identity()) for x, y in h.layout]
        poses.append(wp.transform(wp.vec3(0.0, 0.0, h.payload_height), wp.quat_identity()))
        self.spawn_root_pose = wp.array(poses, dtype=wp.transform, device=dev)
        self.spawn_q = wp.array(np.tile(rb.default_joint_positions(self.cfg.robot), (N, 1)), dtype=wp.float32, device=dev)
        self.default_q = rb.default_joint_positions(self.cfg.robot)
        self.default_q_wp = wp.array(self.default_q, dtype=wp.float32, device=dev)

        # MuJoCo-side maps (template world 0; all worlds are identical).
        s = self.solver
        jnt_to_dof = s.mjc_jnt_to_newton_dof.numpy()[0]
        mj_dof_of_newton = {}
        for mj_jnt, newton_dof in enumerate(jnt_to_dof):
            if newton_dof >= 0:
                mj_dof_of_newton[int(newton_dof)] = int(s.mj_model.jnt_dofadr[mj_jnt])
        self.mj_dof = wp.array(np.vectorize(mj_dof_of_newton.__getitem__)(dof_local).astype(np.int32), dtype=wp.int32, device=dev)
        geom_shape = s.mjc_geom_to_newton_shape.numpy()[0]
        ngeom = geom_shape.size
        shape_world = m.shape_world.numpy()
        spw = tb.shape_count
        cat = np.full(ngeom, rb.CAT_NONE, dtype=np.int32)
        robot_of = np.full(ngeom, -1, dtype=np.int32)
        foot_of = np.full(ngeom, -1, dtype=np.int32)
        for g, shape in enumerate(geom_shape):
            if shape < 0:
                continue
            if shape_world[shape] < 0:
                cat[g] = rb.CAT_TERRAIN
                continue
            local = shape - shape_world[shape] * spw
            cat[g], robot_of[g], foot_of[g] = h.shape_category[local], h.shape_robot[local], h.shape_foot[local]
        self.geom_category = wp.array(cat, dtype=wp.int32, device=dev)
        self.geom_robot = wp.array(robot_of, dtype=wp.int32, device=dev)
        self.geom_foot = wp.array(foot_of, dtype=wp.int32, device=dev)
        team_geom = ((cat != rb.CAT_TERRAIN) & (cat != rb.CAT_NONE)).astype(np.int32)
        self.geom_is_team = wp.array(team_geom, dtype=wp.int32, device=dev)
        body_map = s.mjc_body_to_newton.numpy()[0]
        self.payload_mj_body = int(np.nonzero(body_map == h.payload)[0][0])
        inertia = s.mjw_model.body_inertia.numpy()
        self.nominal_payload_inertia = wp.vec3(*inertia.reshape(-1, inertia.shape[-2], 3)[0, self.payload_mj_body])
        self._check_batched_model_fields()
        self._scrub_views = self._per_world_float_views(self.solver.mjw_data)

    def _per_world_float_views(self, data) -> list[wp.array]:
        """Flat ``[W, k]`` float32 views of every per-world float buffer of MuJoCo Warp's
        data. A world that diverged leaves NaNs in solver scratch buffers (efc rows,
        factorizations) that are read before they are rewritten; the reset scrubs them."""
        import dataclasses

        views, stack = [], [data]
        while stack:
            obj = stack.pop()
            for f in dataclasses.fields(obj):
                a = getattr(obj, f.name)
                if dataclasses.is_dataclass(a):
                    stack.append(a)
                elif (isinstance(a, wp.array) and a.size > 0 and a.is_contiguous and a.ndim >= 2
                      and a.shape[0] == self.num_worlds and getattr(a.dtype, "_wp_scalar_type_", a.dtype) == wp.float32):
                    cols = a.size * wp.types.type_size(a.dtype) // self.num_worlds
                    views.append(wp.array(ptr=a.ptr, dtype=wp.float32, shape=(self.num_worlds, cols),
                                          device=a.device, copy=False))
                    views[-1]._ref = a  # keep the owner alive
        return views

    def _check_batched_model_fields(self) -> None:
        """Per-world randomization needs per-world copies of these MuJoCo Warp fields."""
        mw = self.solver.mjw_model
        for name in ("geom_friction", "body_mass", "body_inertia"):
            arr = getattr(mw, name)
            if arr.shape[0] != self.num_worlds and self.num_worlds > 1:
                # Expand to one row per world so that each world can hold its own value.
                setattr(mw, name, wp.array(np.repeat(arr.numpy(), self.num_worlds, axis=0), dtype=arr.dtype, device=self.device))

    # ------------------------------------------------------------------ stepping
    def _physics(self) -> None:
        cfg, s = self.cfg.sim, self.solver
        self.readout.overflow.zero_()
        for _ in range(cfg.substeps):
            s.step(self.state_0, self.state_1, self.control, None, cfg.dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            wp.launch(accumulate_overflow_kernel, dim=self.num_worlds, inputs=[s.mjw_data.overflow],
                      outputs=[self.readout.overflow], device=self.device)

    def _step_body(self) -> None:
        self._apply_inputs()
        self._physics()
        self._refresh_readout()

    def _apply_inputs(self) -> None:
        W, N = self.num_worlds, self.num_robots
        wp.launch(write_targets_kernel, dim=(W, N, 16), inputs=[self.targets, self.coord_local, self.coords_per_world],
                  outputs=[self.control.joint_target_q], device=self.device)
        wp.launch(push_payload_kernel, dim=W, inputs=[self.push, self.payload_dof_local, self.dofs_per_world],
                  outputs=[self.state_0.joint_qd, self._prev_payload_vel], device=self.device)

    def _reset_body(self) -> None:
        W, N, dev = self.num_worlds, self.num_robots, self.device
        wp.launch(reset_worlds_kernel, dim=(W, N + 1),
                  inputs=[self.reset_mask, self.spawn, self.spawn_root_pose, self.spawn_q, self.root_coord_local,
                          self.root_dof_local, self.coord_local, self.dof_local, self.default_q_wp, self.coords_per_world,
                          self.dofs_per_world],
                  outputs=[self.state_0.joint_q, self.state_0.joint_qd, self.control.joint_target_q, self._world_mask,
                           self._prev_payload_vel], device=dev)
        mw = self.solver.mjw_model
        wp.launch(randomize_kernel, dim=(W, self.geom_category.shape[0]),
                  inputs=[self.reset_mask, self.friction, self.payload_mass, float(self.cfg.team.payload_mass),
                          self.nominal_payload_inertia, self.geom_is_team, self.payload_mj_body],
                  outputs=[mw.geom_friction, mw.body_mass, mw.body_inertia, self.readout.payload_mass], device=dev)
        # flags=0: keep the joint state written above; clear MuJoCo's warm start, ctrl, act
        # and applied forces of the reset worlds.
        self.solver.reset(self.state_0, world_mask=self._world_mask, flags=0)
        for view in self._scrub_views:
            wp.launch(scrub_nonfinite_kernel, dim=view.shape, inputs=[self.reset_mask], outputs=[view], device=dev)
        per_world = self.model.articulation_count // W
        wp.launch(expand_mask_kernel, dim=self.model.articulation_count, inputs=[self.reset_mask, per_world],
                  outputs=[self._art_mask], device=dev)
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0, mask=self._art_mask)
        self._refresh_readout(contacts=False)

    def _refresh_readout(self, contacts: bool = True) -> None:
        W, N, ro, dev = self.num_worlds, self.num_robots, self.readout, self.device
        wp.launch(readout_kernel, dim=(W, N), inputs=[
            self.state_0.body_q, self.state_0.body_qd, self.state_0.joint_q, self.state_0.joint_qd,
            self.solver.mjw_data.qfrc_actuator, self.bodies_per_world, self.coords_per_world, self.dofs_per_world,
            self.base_local, self.fore_local, self.team.payload, self.coord_local, self.dof_local, self.mj_dof,
            wp.vec3(*self.team.robots[0].tip_local), self.anchors, self.control_dt, self._prev_payload_vel,
            ro.payload_mass,
        ], outputs=[ro.payload_pose, ro.payload_vel, ro.payload_force, ro.base_pose, ro.base_vel, ro.joint_q,
                    ro.joint_qd, ro.joint_tau, ro.hinge_error], device=dev)
        self.scanner.scan(ro.base_pose, ro.height_scan)
        if contacts:
            wp.launch(clear_contacts_kernel, dim=(W, N), inputs=[],
                      outputs=[ro.foot_force, ro.base_contact, ro.leg_contact, ro.payload_contact], device=dev)
            mw, d = self.solver.mjw_model, self.solver.mjw_data
            c = d.contact
            wp.launch(classify_contacts_kernel, dim=d.naconmax, inputs=[
                mw.opt.cone, c.frame, c.friction, c.dim, c.efc_address, c.adhesion, c.worldid, c.geom, d.efc.force,
                d.njmax, d.nacon, self.geom_category, self.geom_robot, self.geom_foot,
            ], outputs=[ro.foot_force, ro.base_contact, ro.leg_contact, ro.payload_contact], device=dev)

    def _run(self, body, graph_attr: str) -> None:
        """Run ``body`` eagerly the first time (Warp compiles its kernels), then capture it
        in a graph and replay that graph."""
        graph = getattr(self, graph_attr)
        if graph is not None:
            wp.capture_launch(graph)
            return
        body()
        if self.cfg.sim.use_graph:
            with wp.ScopedCapture(device=self.device) as cap:
                body()
            setattr(self, graph_attr, cap.graph)

    def warmup(self) -> None:
        """Compile every kernel of the step and the reset (no world is reset: the mask
        is left as it is) so that later graph captures compile nothing."""
        self._step_body()
        self._reset_body()

    def step(self) -> None:
        """One control step: write ``targets``, apply ``push``, run the substeps, refresh
        ``readout``. The caller sets ``push`` back to zero when a kick is done."""
        self._run(self._step_body, "_step_graph")

    def reset(self) -> None:
        """Reset the worlds selected by ``reset_mask`` to ``spawn`` with the default pose,
        apply ``friction`` and ``payload_mass`` there, and refresh ``readout``."""
        self._run(self._reset_body, "_reset_graph")

    # ------------------------------------------------------------------ host helpers (tests, tools)
    def set_inputs(self, **arrays) -> None:
        """Copy numpy values into the named input arrays (``targets``, ``push``, ...)."""
        for name, value in arrays.items():
            dst = getattr(self, name)
            dst.assign(np.asarray(value, dtype=dst.dtype if dst.dtype != wp.float32 else np.float32).reshape(dst.shape))

    def reset_worlds(self, worlds, spawn=None, friction=None, payload_mass=None) -> None:
        """Host convenience: reset the listed worlds (spawn defaults to the origin)."""
        mask = np.zeros(self.num_worlds, dtype=np.int32)
        mask[list(worlds)] = 1
        self.reset_mask.assign(mask)
        if spawn is not None:
            self.spawn.assign(np.asarray(spawn, dtype=np.float32).reshape(self.num_worlds, 4))
        if friction is not None:
            self.friction.assign(np.broadcast_to(np.asarray(friction, dtype=np.float32), (self.num_worlds,)).copy())
        if payload_mass is not None:
            self.payload_mass.assign(np.broadcast_to(np.asarray(payload_mass, dtype=np.float32), (self.num_worlds,)).copy())
        self.reset()

    def _persistent_arrays(self) -> dict[str, wp.array]:
        """Everything that carries over from one control step to the next."""
        mw, d = self.solver.mjw_model, self.solver.mjw_data
        arrays = {
            "joint_q": self.state_0.joint_q, "joint_qd": self.state_0.joint_qd,
            "joint_target_q": self.control.joint_target_q, "qacc_warmstart": d.qacc_warmstart,
            "geom_friction": mw.geom_friction, "body_mass": mw.body_mass, "body_inertia": mw.body_inertia,
            "prev_payload_vel": self._prev_payload_vel,
            # MuJoCo Warp reads these two before recomputing them in the next step
            # (found by restoring every buffer and removing them one at a time).
            "cvel": d.cvel, "cdof_dot": d.cdof_dot,
        }
        arrays.update({f"readout/{k}": v for k, v in self.readout.items()})
        return arrays

    def snapshot(self) -> dict[str, np.ndarray]:
        """Host copy of the simulator's persistent buffers (for exact resume)."""
        # .copy(): on the CPU device numpy() is a view of the live buffer
        return {k: v.numpy().copy() for k, v in self._persistent_arrays().items()}

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Write a :meth:`snapshot` back in place (captured graphs stay valid)."""
        for k, v in self._persistent_arrays().items():
            v.assign(snap[k])
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)

    def numpy_readout(self) -> dict[str, np.ndarray]:
        return {k: v.numpy() for k, v in self.readout.items()}


class MixedTeamSim:
    """A batch that holds several team sizes: one :class:`TeamSim` (model and solver)
    per N. ``SolverMuJoCo`` needs structurally identical worlds, so the other option
    pads every world to the largest team and parks the unused robots; parked robots
    still cost their full compute, and the measured padding cost (half N=2, half N=6,
    ``eval/results/mixed_cpu_w16.json``) was 1.55x this layout's.

    ``configs`` maps N to the ``ModelConfig`` of that group (its ``num_worlds`` worlds).
    Inputs and read-outs are those of each group's simulation: ``sims[N].targets``,
    ``sims[N].readout``, ...
    """

    def __init__(self, configs: dict[int, ModelConfig]):
        for n, cfg in configs.items():
            if cfg.team.num_robots != n:
                raise ValueError(f"config for key {n} builds teams of {cfg.team.num_robots} robots")
        self.sims = {n: TeamSim(cfg) for n, cfg in sorted(configs.items())}

    @property
    def num_worlds(self) -> dict[int, int]:
        return {n: s.num_worlds for n, s in self.sims.items()}

    def step(self) -> None:
        for sim in self.sims.values():
            sim.step()

    def reset(self) -> None:
        for sim in self.sims.values():
            sim.reset()

    def numpy_readout(self) -> dict[int, dict[str, np.ndarray]]:
        return {n: s.numpy_readout() for n, s in self.sims.items()}
