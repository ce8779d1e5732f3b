"""The team simulation at run time: W worlds of one N-robot team, stepped by Newton's
``SolverMuJoCo`` (MuJoCo Warp).

``config.ModelConfig`` -> ``builder.build_scene`` (model, solver, :class:`builder.TeamLayout`)
-> :class:`TeamSim` (this module) -> ``bridge.SimFunctions`` (the same steps as JAX functions).

The interface is a handful of Warp arrays:

- inputs: ``targets [W, N, 16]`` joint position targets and ``push [W, 3]`` payload
  velocity kicks, read by :meth:`TeamSim.step`; ``reset_mask [W]``, ``spawn [W, 4]``
  (x, y, z, yaw), ``friction [W]`` and ``payload_mass [W]``, read by :meth:`TeamSim.reset`.
- outputs: :class:`Readout`, a set of arrays refreshed after every step and reset.

Everything runs on the device with no host synchronisation, so one control step
(``substeps`` physics steps plus the read-out) is captured once as a Warp graph and
replayed. Whoever captures for themselves (``bridge.py``, ``eval/``) captures the public
bodies :meth:`TeamSim.step_body`, :meth:`TeamSim.reset_body` or :meth:`TeamSim.physics`,
and picks MuJoCo Warp's solver loop for its own calls with :meth:`TeamSim.solver_loop`.

Choices worth knowing:

- Overflow bits of every substep are OR-ed into ``Readout.overflow`` so that the
  environment can count and reset such worlds.
- Randomization writes MuJoCo Warp's per-world ``geom_friction`` and the payload's
  ``body_mass``/``body_inertia``/``body_subtreemass`` directly for the reset worlds, inside the captured
  graph. The constraint-softness weights (``body_invweight0``) stay those of the
  nominal mass, which only rescales the payload contacts' regularisation slightly;
  a full ``notify_model_changed`` would recompute all worlds on every reset.
- The net force of the arms on the payload is measured from the payload's momentum
  over the control step, F = m dv/dt - m g: exact on average as long as the payload
  touches nothing else (payload-ground contact ends the episode).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, fields

import mujoco_warp
import numpy as np
import warp as wp

import newton

import newtoncarry.sim.kernels as kernels
import newtoncarry.sim.warp_setup as warp_setup
from newtoncarry.sim.builder import build_scene
from newtoncarry.config import ModelConfig
from newtoncarry.sim.heightscan import SCAN_X, SCAN_Y, HeightScanner
from newtoncarry.joints import NUM_JOINTS
from newtoncarry.sim.robot import FOOT_RADIUS
from newtoncarry.sim.terrain import TerrainGrid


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
    foot_clearance: wp.array  # [W, N, 4] lowest point of each foot sphere above the terrain under it [m]
    foot_speed: wp.array  # [W, N, 4] horizontal speed of each foot-sphere centre [m/s]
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
            base_pose=z(W, N, 7), base_vel=z(W, N, 6), joint_q=z(W, N, NUM_JOINTS), joint_qd=z(W, N, NUM_JOINTS),
            joint_tau=z(W, N, NUM_JOINTS), foot_force=z(W, N, 4), foot_clearance=z(W, N, 4),
            foot_speed=z(W, N, 4), base_contact=z(W, N), leg_contact=z(W, N),
            payload_contact=z(W), hinge_error=z(W, N), height_scan=z(W, N, SCAN_X, SCAN_Y),
            overflow=wp.zeros(W, dtype=wp.int32, device=device),
        )

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in fields(self)]



class TeamSim:
    """W worlds of one N-robot team, stepped by ``SolverMuJoCo`` (MuJoCo Warp)."""

    def __init__(self, cfg: ModelConfig, friction_floor: float = 0.5):
        warp_setup.init()
        scene = build_scene(cfg, friction_floor)
        self.cfg = cfg
        self.model, self.solver, self.team, self.layout = scene.model, scene.solver, scene.team, scene.layout
        self._terrain_contacts = scene.terrain_contacts
        self.terrain: TerrainGrid = scene.terrain
        self.num_worlds = W = cfg.num_worlds
        self.num_robots = N = cfg.team.num_robots
        self.device = dev = wp.get_device(cfg.sim.device)
        self.control_dt = cfg.sim.dt * cfg.sim.substeps
        self.default_q = self.layout.default_q
        self.state_0, self.state_1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)
        self._scanner = HeightScanner(self.terrain.heights, self.terrain.origin, self.terrain.spacing, dev)

        # Inputs, written by the caller (or by bridge.py from JAX) before step()/reset().
        self.targets = wp.array(np.tile(self.default_q, (W, N, 1)), dtype=wp.float32, device=dev)
        self.push = wp.zeros((W, 3), dtype=wp.float32, device=dev)
        self.reset_mask = wp.zeros(W, dtype=wp.int32, device=dev)
        self.spawn = wp.zeros((W, 4), dtype=wp.float32, device=dev)
        self.friction = wp.full(W, cfg.robot.foot_friction, dtype=wp.float32, device=dev)
        self.payload_mass = wp.full(W, cfg.team.payload_mass, dtype=wp.float32, device=dev)
        # Internal buffers. The spawn template starts as the layout's and is settled below.
        self._spawn_pose = wp.array(self.layout.spawn_pose, dtype=wp.transform, device=dev)
        self._spawn_q = wp.array(self.layout.spawn_q, dtype=wp.float32, device=dev)
        self._default_q = wp.array(self.default_q, dtype=wp.float32, device=dev)
        self._world_mask = wp.zeros(W + 1, dtype=wp.bool, device=dev)
        self._art_mask = wp.zeros(self.model.articulation_count, dtype=wp.bool, device=dev)
        self._prev_payload_vel = wp.zeros((W, 3), dtype=wp.float32, device=dev)
        naconmax = self.solver.mjw_data.naconmax
        self._contact_ids = wp.array(np.arange(naconmax, dtype=np.int32), dtype=int, device=dev)
        self._contact_force = wp.zeros(naconmax, dtype=wp.spatial_vector, device=dev)
        self._scrub_views = _per_world_float_views(self.solver.mjw_data, W)
        self.readout = Readout.allocate(W, N, dev)
        self.readout.payload_mass.fill_(cfg.team.payload_mass)
        self._graphs: dict[tuple[str, bool], wp.Graph] = {}
        self._refresh_readout()
        if cfg.sim.settle_time > 0.0:
            self._settle_spawn(int(round(cfg.sim.settle_time / self.control_dt)))

    def _settle_spawn(self, steps: int) -> None:
        """Let the team settle under the default targets on the flat pad of the first
        tile, then make that equilibrium the spawn template, so that episodes start at
        rest instead of sagging (about 8 cm with kp = 80) in their first half second."""
        W, L = self.num_worlds, self.layout
        pad = self.terrain.tile_centers[0, 0]
        self.reset_worlds(range(W), spawn=np.tile([pad[0], pad[1], 0.0, 0.0], (W, 1)))
        for _ in range(steps):
            self.step()
        body_q = self.state_0.body_q.numpy()[: L.bodies_per_world]
        h = self.team
        payload = wp.transform(wp.vec3(*body_q[h.payload][:3]), wp.quat(*body_q[h.payload][3:]))
        fwd = wp.quat_rotate(wp.transform_get_rotation(payload), wp.vec3(1.0, 0.0, 0.0))
        frame = wp.transform(wp.vec3(payload.p[0], payload.p[1], 0.0),
                             wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(np.arctan2(fwd[1], fwd[0]))))
        inv = wp.transform_inverse(frame)
        bodies = [r.base for r in h.robots] + [h.payload]
        poses = [wp.transform_multiply(inv, wp.transform(wp.vec3(*body_q[b][:3]), wp.quat(*body_q[b][3:]))) for b in bodies]
        self._spawn_pose.assign(np.array([list(p.p) + list(p.q) for p in poses], dtype=np.float32))
        q = self.state_0.joint_q.numpy()[: L.coords_per_world]
        self._spawn_q.assign(q[L.coord_local.numpy()])
        self.reset_worlds(range(W), spawn=np.tile([pad[0], pad[1], 0.0, 0.0], (W, 1)))
        self.reset_mask.zero_()

    # ------------------------------------------------------------------ bodies (what gets captured)
    def physics(self) -> None:
        """The ``substeps`` solver steps of one control step, overflow bits OR-ed into the read-out."""
        cfg, s = self.cfg.sim, self.solver
        self.readout.overflow.zero_()
        collider = self._terrain_contacts
        for _ in range(cfg.substeps):
            contacts = None if collider is None else collider.collide(self.state_0)
            s.step(self.state_0, self.state_1, self.control, contacts, cfg.dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            wp.launch(kernels.accumulate_overflow_kernel, dim=self.num_worlds, inputs=[s.mjw_data.overflow],
                      outputs=[self.readout.overflow], device=self.device)
            if collider is not None:
                wp.launch(kernels.accumulate_overflow_kernel, dim=self.num_worlds, inputs=[collider.overflow],
                          outputs=[self.readout.overflow], device=self.device)

    def apply_inputs(self) -> None:
        """Write ``targets`` into the joint targets and add ``push`` to the payload velocity."""
        W, N, L = self.num_worlds, self.num_robots, self.layout
        wp.launch(kernels.write_targets_kernel, dim=(W, N, NUM_JOINTS), inputs=[self.targets, L.coord_local, L.coords_per_world],
                  outputs=[self.control.joint_target_q], device=self.device)
        wp.launch(kernels.push_payload_kernel, dim=W, inputs=[self.push, L.payload_dof_local, L.dofs_per_world],
                  outputs=[self.state_0.joint_qd, self._prev_payload_vel], device=self.device)

    def step_body(self) -> None:
        """One control step, uncaptured: :meth:`apply_inputs`, :meth:`physics`, read-out."""
        self.apply_inputs()
        self.physics()
        self._refresh_readout()

    def reset_body(self) -> None:
        """The reset of the worlds in ``reset_mask``, uncaptured (see :meth:`reset`)."""
        W, N, L, dev = self.num_worlds, self.num_robots, self.layout, self.device
        wp.launch(kernels.reset_worlds_kernel, dim=(W, N + 1),
                  inputs=[self.reset_mask, self.spawn, self._spawn_pose, self._spawn_q, L.root_coord_local,
                          L.root_dof_local, L.coord_local, L.dof_local, self._default_q, L.coords_per_world,
                          L.dofs_per_world],
                  outputs=[self.state_0.joint_q, self.state_0.joint_qd, self.control.joint_target_q, self._world_mask,
                           self._prev_payload_vel], device=dev)
        mw = self.solver.mjw_model
        wp.launch(kernels.randomize_kernel, dim=(W, L.geom_category.shape[0]),
                  inputs=[self.reset_mask, self.friction, self.payload_mass, L.nominal_payload_mass,
                          L.nominal_payload_inertia, L.geom_is_team, L.payload_mj_body],
                  outputs=[mw.geom_friction, mw.body_mass, mw.body_inertia, mw.body_subtreemass, self.readout.payload_mass],
                  device=dev)
        # flags=0: keep the joint state written above; clear MuJoCo's warm start, ctrl, act
        # and applied forces of the reset worlds.
        self.solver.reset(self.state_0, world_mask=self._world_mask, flags=0)
        for view, _ in self._scrub_views:
            wp.launch(kernels.scrub_nonfinite_kernel, dim=view.shape, inputs=[self.reset_mask], outputs=[view], device=dev)
        per_world = self.model.articulation_count // W
        wp.launch(kernels.expand_mask_kernel, dim=self.model.articulation_count, inputs=[self.reset_mask, per_world],
                  outputs=[self._art_mask], device=dev)
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0, mask=self._art_mask)
        self._refresh_readout(contacts=False)

    def _refresh_readout(self, contacts: bool = True) -> None:
        W, N, L, ro, dev = self.num_worlds, self.num_robots, self.layout, self.readout, self.device
        wp.launch(kernels.readout_kernel, dim=(W, N), inputs=[
            self.state_0.body_q, self.state_0.body_qd, self.state_0.joint_q, self.state_0.joint_qd,
            self.solver.mjw_data.qfrc_actuator, L.bodies_per_world, L.coords_per_world, L.dofs_per_world,
            L.base_local, L.fore_local, L.payload_body, L.coord_local, L.dof_local, L.mj_dof,
            L.tip_local, L.anchors, self.control_dt, self._prev_payload_vel, ro.payload_mass,
        ], outputs=[ro.payload_pose, ro.payload_vel, ro.payload_force, ro.base_pose, ro.base_vel, ro.joint_q,
                    ro.joint_qd, ro.joint_tau, ro.hinge_error], device=dev)
        self._scanner.scan(ro.base_pose, ro.height_scan)
        sc = self._scanner
        wp.launch(kernels.foot_readout_kernel, dim=(W, N, 4), inputs=[
            self.state_0.body_q, self.state_0.body_qd, self.model.body_com, L.bodies_per_world, L.foot_local,
            L.foot_offset, FOOT_RADIUS, sc.heights, sc.origin, sc.spacing,
        ], outputs=[ro.foot_clearance, ro.foot_speed], device=dev)
        if contacts:
            wp.launch(kernels.clear_contacts_kernel, dim=(W, N), inputs=[],
                      outputs=[ro.foot_force, ro.base_contact, ro.leg_contact, ro.payload_contact], device=dev)
            mw, d = self.solver.mjw_model, self.solver.mjw_data
            with wp.ScopedDevice(dev):  # mujoco_warp launches on the current device
                mujoco_warp.contact_force(mw, d, self._contact_ids, False, self._contact_force)
            wp.launch(kernels.classify_contacts_kernel, dim=d.naconmax, inputs=[
                d.nacon, d.contact.worldid, d.contact.geom, self._contact_force,
                L.geom_category, L.geom_robot, L.geom_foot,
            ], outputs=[ro.foot_force, ro.base_contact, ro.leg_contact, ro.payload_contact], device=dev)

    # ------------------------------------------------------------------ stepping
    @contextlib.contextmanager
    def solver_loop(self, conditional: bool):
        """MuJoCo Warp's solver loop for what runs inside the block: a conditional graph
        node that stops once every world converged (``True``, MuJoCo Warp's default) or
        all ``iterations`` (``False``; XLA's capture nests no conditional nodes)."""
        # The flag is read while a body runs (and is recorded into a capture), so setting
        # it only here keeps one capturer's choice out of every other user's steps.
        opt = self.solver.mjw_model.opt
        outside = opt.graph_conditional
        opt.graph_conditional = conditional
        try:
            yield
        finally:
            opt.graph_conditional = outside

    def _run(self, name: str, body) -> None:
        """Run ``body`` eagerly the first time (Warp compiles its kernels), then capture it
        in a graph and replay that graph: one graph per body and solver loop."""
        key = (name, self.solver.mjw_model.opt.graph_conditional)
        graph = self._graphs.get(key)
        if graph is not None:
            wp.capture_launch(graph)
            return
        body()
        if self.cfg.sim.capture.use_graph:
            with wp.ScopedCapture(device=self.device) as cap:
                body()
            self._graphs[key] = cap.graph

    def warmup(self) -> None:
        """Compile every kernel of the step and the reset (no world is reset: the mask
        is left as it is) so that later graph captures compile nothing."""
        self.step_body()
        self.reset_body()

    def step(self) -> None:
        """One control step: write ``targets``, apply ``push``, run the substeps, refresh
        ``readout``. The caller sets ``push`` back to zero when a kick is done."""
        self._run("step", self.step_body)

    def reset(self) -> None:
        """Reset the worlds selected by ``reset_mask`` to ``spawn`` with the default pose,
        apply ``friction`` and ``payload_mass`` there, and refresh ``readout``."""
        self._run("reset", self.reset_body)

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
            "body_subtreemass": mw.body_subtreemass,
            "prev_payload_vel": self._prev_payload_vel,
            # MuJoCo Warp reads these two before recomputing them in the next step
            # (found by restoring every buffer and removing them one at a time).
            "cvel": d.cvel, "cdof_dot": d.cdof_dot,
        }
        arrays.update({f"readout/{k}": v for k, v in self.readout.items()})
        return arrays

    def body_labels(self) -> list[str]:
        """Newton's names of one world's bodies (``robot0/base``, ..., ``payload``)."""
        return list(self.model.body_label[: self.layout.bodies_per_world])

    def body_poses(self, world: int = 0) -> np.ndarray:
        """Every body's current world pose in ``world``, ``[bodies, 7]`` (x, y, z, qx, qy, qz, qw);
        Newton lays the worlds' bodies out one world after the other."""
        b = self.layout.bodies_per_world
        return self.state_0.body_q.numpy()[world * b:(world + 1) * b].copy()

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
        """Host view of every read-out array, by field name."""
        return {k: v.numpy() for k, v in self.readout.items()}


def _per_world_float_views(data, num_worlds: int) -> list[tuple[wp.array, wp.array]]:
    """(view, owner) pairs: a flat ``[W, k]`` float32 view of every per-world float buffer
    of MuJoCo Warp's data, and the buffer itself (which keeps the memory alive). A world
    that diverged leaves NaNs in solver scratch buffers (efc rows, factorizations) that
    are read before they are rewritten; the reset scrubs them."""
    views, stack = [], [data]
    while stack:
        obj = stack.pop()
        for f in dataclasses.fields(obj):
            a = getattr(obj, f.name)
            if dataclasses.is_dataclass(a):
                stack.append(a)
            elif (isinstance(a, wp.array) and a.size > 0 and a.is_contiguous and a.ndim >= 2
                  and a.shape[0] == num_worlds and getattr(a.dtype, "_wp_scalar_type_", a.dtype) == wp.float32):
                cols = a.size * wp.types.type_size(a.dtype) // num_worlds
                view = wp.array(ptr=a.ptr, dtype=wp.float32, shape=(num_worlds, cols), device=a.device, copy=False)
                views.append((view, a))
    return views


class MixedTeamSim:
    """A batch that holds several team sizes: one :class:`TeamSim` (model and solver)
    per N. ``SolverMuJoCo`` needs structurally identical worlds, so the other option
    pads every world to the largest team and parks the unused robots; parked robots
    still cost their full compute, so padding is slower than this layout (``eval/perf/bench.py
    --sections mixed``; the numbers: ``docs/results/README.md``).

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
