"""The team in plain MuJoCo (the C engine, CPU): K independent copies, read out like the simulator.

:class:`MujocoTeam` builds one model from ``export_mjcf.team_spec`` (the MJCF that
``SolverMuJoCo`` itself compiles) plus the terrain of the config: the ground plane on flat
ground, else the terrain's cells as boxes (as the simulator's ``"cells"`` collider) or one
heightfield of its samples (:func:`add_terrain`). The height scan reads the samples the
simulator's reads (``terrain.build_terrain``). Each world is its own ``MjModel`` copy and
``MjData`` (friction and payload mass are per world). :meth:`MujocoTeam.readout` fills the
:class:`simulator.Readout` fields that the observation spec, the terminations and the walking
metrics read, as numpy arrays in the simulator's conventions (quaternions x, y, z, w; world
frame velocities, linear at the centre of mass), so ``mdp.observations`` and ``env``'s
termination terms run on them unchanged.
"""

from __future__ import annotations

import copy

import numpy as np

from newtoncarry.config import EnvConfig
from newtoncarry.frames import quat_multiply, quat_rotate
from newtoncarry.joints import JOINT_NAMES, LEG_NAMES
from newtoncarry.sim.heightscan import scan_points_local
from newtoncarry.sim.robot import CAT_BASE, CAT_FOOT, CAT_LEG, CAT_PAYLOAD, CAT_TERRAIN, FOOT_RADIUS
from newtoncarry.sim.terrain import build_terrain

HFIELD_BASE = 0.5
"""Thickness of the heightfield's solid base below its lowest sample [m]."""


def _wxyz_to_xyzw(q):
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _xyzw_to_wxyz(q):
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _yaw_quat(yaw: float) -> np.ndarray:
    """x, y, z, w."""
    return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


TERRAIN_GEOMS = ("boxes", "hfield")


def add_terrain(spec, grid, friction: float, geoms: str = "boxes", region=None) -> None:
    """Replace the spec's ground plane by ``grid``, or keep the plane for a flat grid; the
    terrain's friction is ``friction`` either way (the simulator's ``friction_floor``).
    ``geoms="boxes"``: one box per cell of ``grid.cells()`` inside ``region`` (``[[x0, y0], [x1,
    y1]]``, default the whole grid; equal cells along x merged), exact steps as the simulator's
    ``"cells"`` collider has them; ``"hfield"``: one heightfield of the samples (row = y), whose
    prisms make every cell edge a ramp one sample wide."""
    import mujoco

    if geoms not in TERRAIN_GEOMS:
        raise ValueError(f"terrain geoms must be one of {TERRAIN_GEOMS}, got {geoms!r}")
    plane = next(g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_PLANE)
    plane.friction = [friction, plane.friction[1], plane.friction[2]]
    if grid.is_flat:
        return
    if geoms == "boxes":
        _add_cells(spec, grid, plane, region)
        return
    h = np.asarray(grid.heights, np.float64)
    lo, hi = float(h.min()), float(h.max())
    ny, nx = h.shape
    (ex, ey) = grid.extent
    field = spec.add_hfield(name="terrain", nrow=ny, ncol=nx, size=[ex / 2, ey / 2, max(hi - lo, 1e-6), HFIELD_BASE])
    field.userdata = ((h - lo) / max(hi - lo, 1e-6)).astype(np.float32).ravel().tolist()
    geom = spec.worldbody.add_geom(name="terrain", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                                   pos=[grid.origin[0] + ex / 2, grid.origin[1] + ey / 2, lo])
    geom.contype, geom.conaffinity, geom.gap = plane.contype, plane.conaffinity, plane.gap
    geom.friction, geom.condim = plane.friction, plane.condim
    # the plane stays (removing it would renumber the team's geoms) under the field, colliding with nothing
    plane.contype = plane.conaffinity = 0
    plane.pos = [0.0, 0.0, lo - HFIELD_BASE - 1.0]


def _add_cells(spec, grid, plane, region) -> None:
    import mujoco

    cells, corner, edge = grid.cells()
    lo = float(cells.min()) - HFIELD_BASE
    if region is not None:
        (x0, y0), (x1, y1) = region
        j0, j1 = max(int((x0 - corner[0]) // edge), 0), min(int(np.ceil((x1 - corner[0]) / edge)), cells.shape[1])
        i0, i1 = max(int((y0 - corner[1]) // edge), 0), min(int(np.ceil((y1 - corner[1]) / edge)), cells.shape[0])
    else:
        i0, i1, j0, j1 = 0, cells.shape[0], 0, cells.shape[1]
    for i in range(i0, i1):
        row, j = cells[i], j0
        while j < j1:
            k = j + 1
            while k < j1 and row[k] == row[j]:
                k += 1
            top = float(row[j])
            geom = spec.worldbody.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX, size=[(k - j) * edge / 2, edge / 2, (top - lo) / 2],
                pos=[corner[0] + (j + k) * edge / 2, corner[1] + (i + 0.5) * edge, (top + lo) / 2])
            geom.contype, geom.conaffinity, geom.gap = plane.contype, plane.conaffinity, plane.gap
            geom.friction, geom.condim = plane.friction, plane.condim
            j = k
    plane.contype = plane.conaffinity = 0
    plane.pos = [0.0, 0.0, lo - 1.0]


class MujocoTeam:
    """``worlds`` copies of the team of ``cfg`` in plain MuJoCo (see the module docstring)."""

    def __init__(self, cfg: EnvConfig, worlds: int, terrain_geoms: str = "boxes", reach: float | None = None):
        """``terrain_geoms``: see :func:`add_terrain`; ``reach`` [m]: boxes only within this
        distance of the tiles a world can spawn on (None: the whole grid), and ``bounds`` the
        xy box a team must stay in (a truncation at its edge, as at the terrain's)."""
        import mujoco

        from newtoncarry.sim.export_mjcf import team_spec

        m = cfg.model
        exported = team_spec(m.robot, m.team, m.sim, device="cpu")
        self.grid = build_terrain(m.terrain)
        names = [g.name for g in exported.spec.geoms]
        if len(set(names)) != len(names) or not all(names):
            raise ValueError("the exported team's geoms need unique names")
        self.region = None if reach is None or self.grid.is_flat else spawn_region(cfg, self.grid, reach)
        add_terrain(exported.spec, self.grid, cfg.randomization.friction_range[0], terrain_geoms, self.region)
        self.model = exported.spec.compile()
        self.cfg, self.num_worlds = cfg, worlds
        self.num_robots = N = m.team.num_robots
        self.substeps = m.sim.substeps
        self.control_dt = m.sim.dt * m.sim.substeps
        self.default_q = exported.default_q
        self.anchors = exported.anchors
        self.tip_local = np.asarray(exported.tip_local)
        # by name: the heightfield is a world geom, so it comes before the team's in the compiled model
        labels = dict(zip(names, zip(exported.geom_category, exported.geom_robot, exported.geom_foot)))
        rows = np.array([labels.get(self.model.geom(g).name, (CAT_TERRAIN, -1, -1)) for g in range(self.model.ngeom)],
                        np.int32)
        self._category, self._robot, self._foot = rows[:, 0], rows[:, 1], rows[:, 2]
        M = self.model
        body = lambda name: mujoco.mj_name2id(M, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        joint = lambda name: mujoco.mj_name2id(M, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        self.base = np.array([body(f"robot{r}_base") for r in range(N)])
        self.fore = np.array([body(f"robot{r}_arm_fore") for r in range(N)])
        self.payload = body("payload")
        joints = np.array([[joint(f"robot{r}_{j}") for j in JOINT_NAMES] for r in range(N)])
        if (joints < 0).any() or (self.base < 0).any() or self.payload < 0:
            raise ValueError("the exported team lacks a joint or body this reader expects")
        self.qadr, self.dadr = M.jnt_qposadr[joints], M.jnt_dofadr[joints]
        by_joint = {int(M.actuator_trnid[a, 0]): a for a in range(M.nu)}
        self.actuator = np.vectorize(by_joint.__getitem__)(joints)  # [N, 16] actuator of each joint
        self.free = [M.jnt_qposadr[M.body_jntadr[b]] for b in (*self.base, self.payload)]
        self.free_dof = [M.jnt_dofadr[M.body_jntadr[b]] for b in (*self.base, self.payload)]
        self.foot_geoms = np.array([[np.flatnonzero((self._category == CAT_FOOT) & (self._robot == r)
                                                    & (self._foot == k))[0] for k in range(len(LEG_NAMES))]
                                    for r in range(N)])
        self.team_geoms = np.flatnonzero((self._category != CAT_TERRAIN) & (self._category != 0))
        self.nominal_mass = float(M.body_mass[self.payload])
        self.nominal_inertia = np.array(M.body_inertia[self.payload])
        self.stand = np.array(M.key("stand").qpos)
        self.models = [copy.copy(M) for _ in range(worlds)]
        self.datas = [mujoco.MjData(mm) for mm in self.models]
        self._prev_payload_vel = np.zeros((worlds, 3))
        self.template = self._settle(int(round(m.sim.settle_time / self.control_dt)))

    # ------------------------------------------------------------------ reset
    def _settle(self, steps: int) -> np.ndarray:
        """The spawn template: the stand pose settled under the default targets on a flat pad
        (as ``TeamSim._settle_spawn``), its free bodies relative to the payload's yaw frame."""
        import mujoco

        M, d = self.model, mujoco.MjData(self.model)
        mujoco.mj_resetDataKeyframe(M, d, M.key("stand").id)
        # a spawn tile's flat pad (every pad is flat at z = 0, as the simulator's first tile's)
        cc = self.cfg.curriculum
        pad = self.grid.tile_centers[min(cc.initial_min_level, cc.initial_max_level, self.grid.num_levels - 1), 0]
        qpos = self._placed(self.stand, pad[0], pad[1], 0.0)
        d.qpos[:] = qpos
        d.ctrl[:] = self._ctrl(np.tile(self.default_q, (self.num_robots, 1)))
        for _ in range(steps * self.substeps):
            mujoco.mj_step(M, d)
        q = np.array(d.qpos)
        p = q[self.free[-1]:self.free[-1] + 7]
        fwd = quat_rotate(_wxyz_to_xyzw(p[3:]), np.array([1.0, 0.0, 0.0]), np)
        yaw = np.arctan2(fwd[1], fwd[0])
        return self._placed(q, *(-_rot2(-yaw) @ p[:2]), -yaw)

    def _placed(self, qpos, x: float, y: float, yaw: float) -> np.ndarray:
        """``qpos`` with every free body turned by ``yaw`` about z and moved by (x, y)."""
        q = np.array(qpos, np.float64)
        rot, turn = _rot2(yaw), _yaw_quat(yaw)
        for a in self.free:
            q[a:a + 2] = rot @ q[a:a + 2] + (x, y)
            q[a + 3:a + 7] = _xyzw_to_wxyz(quat_multiply(turn, _wxyz_to_xyzw(q[a + 3:a + 7]), np))
        return q

    def _ctrl(self, targets) -> np.ndarray:
        ctrl = np.zeros(self.model.nu)
        ctrl[self.actuator.ravel()] = np.asarray(targets).reshape(-1)
        return ctrl

    def reset(self, w: int, spawn, friction: float, payload_mass: float) -> None:
        """World ``w`` at ``spawn`` (x, y, z, yaw) in the settled pose at rest, default targets, its
        team's friction and payload mass (inertia scaled with it, as ``kernels.randomize_kernel``)."""
        import mujoco

        mm, d = self.models[w], self.datas[w]
        mm.geom_friction[self.team_geoms, 0] = friction
        mm.body_mass[self.payload] = payload_mass
        mm.body_inertia[self.payload] = self.nominal_inertia * (payload_mass / self.nominal_mass)
        mm.body_subtreemass[self.payload] = payload_mass
        mujoco.mj_resetData(mm, d)
        q = self._placed(self.template, spawn[0], spawn[1], spawn[3])
        for a in self.free:
            q[a + 2] += spawn[2]
        d.qpos[:] = q
        d.ctrl[:] = self._ctrl(np.tile(self.default_q, (self.num_robots, 1)))
        mujoco.mj_forward(mm, d)
        self._prev_payload_vel[w] = 0.0

    def set_state(self, w: int, qpos, qvel) -> None:
        import mujoco

        self.datas[w].qpos[:], self.datas[w].qvel[:] = qpos, qvel
        mujoco.mj_forward(self.models[w], self.datas[w])

    # ------------------------------------------------------------------ stepping
    def step(self, w: int, targets, push=None) -> None:
        """One control step of world ``w``: joint targets ``[N, 16]``, an optional payload velocity kick."""
        import mujoco

        mm, d = self.models[w], self.datas[w]
        self._prev_payload_vel[w] = self.body_velocity(w, self.payload)[3:]
        if push is not None and np.any(push):
            d.qvel[self.free_dof[-1]:self.free_dof[-1] + 3] += push
            self._prev_payload_vel[w] += push
        d.ctrl[:] = self._ctrl(targets)
        for _ in range(self.substeps):
            mujoco.mj_step(mm, d)
        mujoco.mj_forward(mm, d)  # positions, velocities and contacts of the state stepped to

    def body_velocity(self, w: int, b: int) -> np.ndarray:
        """(angular, linear) world-frame velocity of body ``b``, linear at its centre of mass."""
        import mujoco

        out = np.zeros(6)
        mujoco.mj_objectVelocity(self.models[w], self.datas[w], mujoco.mjtObj.mjOBJ_BODY, b, out, 0)
        return out

    # ------------------------------------------------------------------ read-out
    def readout(self) -> dict:
        """The :class:`simulator.Readout` fields of every world (numpy, float32)."""
        worlds = [self._world_readout(w) for w in range(self.num_worlds)]
        return {k: np.stack([r[k] for r in worlds]) for k in worlds[0]}

    def _world_readout(self, w: int) -> dict:
        mm, d = self.models[w], self.datas[w]
        pose = lambda b: np.concatenate([d.xpos[b], _wxyz_to_xyzw(d.xquat[b])])  # noqa: E731
        vel = lambda b: np.roll(self.body_velocity(w, b), 3)  # noqa: E731  (linear, angular)
        base_pose = np.stack([pose(b) for b in self.base])
        payload_vel = vel(self.payload)
        tips = np.stack([d.xpos[f] + d.xmat[f].reshape(3, 3) @ self.tip_local for f in self.fore])
        anchors = d.xpos[self.payload] + self.anchors @ d.xmat[self.payload].reshape(3, 3).T
        contacts = self._contact_forces(w)
        feet = d.geom_xpos[self.foot_geoms]  # [N, 4, 3]
        mass = mm.body_mass[self.payload]
        force = mass * (payload_vel[:3] - self._prev_payload_vel[w]) / self.control_dt + [0.0, 0.0, mass * 9.81]
        out = {
            "payload_pose": pose(self.payload), "payload_vel": payload_vel, "payload_force": force,
            "payload_mass": np.asarray(mass),
            "base_pose": base_pose, "base_vel": np.stack([vel(b) for b in self.base]),
            "joint_q": d.qpos[self.qadr], "joint_qd": d.qvel[self.dadr],
            "joint_tau": d.qfrc_actuator[self.dadr],
            "foot_clearance": feet[..., 2] - FOOT_RADIUS - self.grid.height_at(feet[..., 0], feet[..., 1]),
            "hinge_error": np.linalg.norm(tips - anchors, axis=1),
            "height_scan": self.height_scan(base_pose),
            "overflow": np.asarray(0, np.int32),
            **contacts,
        }
        return {k: np.asarray(v, np.int32 if k == "overflow" else np.float32) for k, v in out.items()}

    def height_scan(self, base_pose) -> np.ndarray:
        """``[N, 24, 12]`` terrain minus base height under the yaw-aligned scan points
        (``heightscan.height_scan_kernel``), read from the same terrain samples."""
        local = scan_points_local()  # [24, 12, 2]
        fwd = quat_rotate(base_pose[:, 3:], np.array([1.0, 0.0, 0.0]), np)
        yaw = np.arctan2(fwd[:, 1], fwd[:, 0])
        c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
        x = base_pose[:, 0, None, None] + c * local[..., 0] - s * local[..., 1]
        y = base_pose[:, 1, None, None] + s * local[..., 0] + c * local[..., 1]
        return self.grid.height_at(x, y) - base_pose[:, 2, None, None]

    def _contact_forces(self, w: int) -> dict:
        """Normal ground forces on feet, bases, legs and payload (``kernels.classify_contacts_kernel``)."""
        import mujoco

        mm, d, N = self.models[w], self.datas[w], self.num_robots
        out = {"foot_force": np.zeros((N, 4)), "base_contact": np.zeros(N), "leg_contact": np.zeros(N),
               "payload_contact": np.zeros(())}
        f = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = con.geom
            c1, c2 = self._category[g1], self._category[g2]
            if (c1 == CAT_TERRAIN) == (c2 == CAT_TERRAIN):
                continue
            other = g2 if c1 == CAT_TERRAIN else g1
            mujoco.mj_contactForce(mm, d, i, f)
            fn, cat, r = max(f[0], 0.0), self._category[other], self._robot[other]
            if cat == CAT_FOOT:
                out["foot_force"][r, self._foot[other]] += fn
            elif cat == CAT_BASE:
                out["base_contact"][r] += fn
            elif cat == CAT_LEG:
                out["leg_contact"][r] += fn
            elif cat == CAT_PAYLOAD:
                out["payload_contact"] += fn
        return out


def spawn_region(cfg: EnvConfig, grid, reach: float) -> np.ndarray:
    """``[[x0, y0], [x1, y1]]``: the box ``reach`` m around the centres of the tiles worlds spawn on."""
    cc = cfg.curriculum
    top = min(cc.initial_max_level, grid.num_levels - 1)
    centers = grid.tile_centers[min(cc.initial_min_level, top):top + 1].reshape(-1, 2)
    return np.stack([centers.min(axis=0) - reach, centers.max(axis=0) + reach])


def _rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])
