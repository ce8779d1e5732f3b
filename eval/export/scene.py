"""The team's geometry as the simulator has it, for the tools that draw it (``eval.viewer``,
``eval.export.record``), and the payload's velocity arrows (:func:`velocity_arrows`).

:func:`primitives` lists world 0's collision shapes of the Newton model (type, size, body,
local transform), each with a colour, plus one marker per payload hinge at its anchor, along
its axis; :func:`terrain_mesh` is the terrain's height grid as triangles; :func:`world_poses`
places the primitives at the simulated body poses. Poses are ``[7]`` arrays (x, y, z, qx,
qy, qz, qw), Newton's layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from newtoncarry import frames

#: RGB colours [0, 1] by role: the robots' base, legs, feet, arms; the payload; the hinges; the terrain
COLORS = {"base": (0.85, 0.55, 0.25), "leg": (0.55, 0.55, 0.6), "foot": (0.2, 0.2, 0.22),
          "arm": (0.95, 0.8, 0.35), "payload": (0.3, 0.45, 0.7), "hinge": (0.85, 0.15, 0.15),
          "terrain": (0.55, 0.6, 0.55)}
#: shape categories of ``newtoncarry.sim.robot`` (``CAT_BASE`` .. ``CAT_PAYLOAD``) by role
ROLES = {1: "base", 2: "leg", 3: "foot", 4: "arm", 5: "payload"}
KINDS = {"BOX": "box", "SPHERE": "sphere", "CAPSULE": "capsule", "CYLINDER": "cylinder"}
HINGE_RADIUS, HINGE_HALF_LENGTH = 0.025, 0.05
ARROW_HEIGHT = 0.35  # [m] the velocity arrows start this far above the payload's centre
#: RGB [0, 1] of the commanded and the actual payload velocity arrows (:func:`velocity_arrows`)
ARROW_COLORS = ((0.16, 0.71, 0.24), (0.16, 0.35, 0.86))
#: the caption every picture of the team carries
ARMS_NOTE = "The arms pass through the plate by design: arm-payload collisions are off, the hinges carry the load."


@dataclass(frozen=True)
class Primitive:
    """One solid of a world's bodies. ``size``: box half extents (x, y, z); sphere (radius,);
    capsule and cylinder (radius, half height) along the local z axis."""

    name: str  # e.g. "robot0/base/0", "payload/0", "robot1/hinge"
    body: int  # index of the body within the world (``body_labels``)
    kind: str  # box, sphere, capsule or cylinder
    size: tuple[float, ...]
    pose: np.ndarray  # [7] in the body's frame
    color: tuple[float, float, float]
    role: str  # a key of COLORS


def primitives(env) -> list[Primitive]:
    """World 0's collision shapes on bodies (the terrain is :func:`terrain_mesh`) and the hinges."""
    import newton

    model, sim = env.sim.model, env.sim
    labels = sim.body_labels()
    kinds, scales = model.shape_type.numpy(), model.shape_scale.numpy()
    bodies, xforms, worlds = model.shape_body.numpy(), model.shape_transform.numpy(), model.shape_world.numpy()
    category = np.asarray(sim.team.shape_category)
    out, count = [], {}
    for s in np.flatnonzero((worlds == 0) & (bodies >= 0)):
        kind = KINDS.get(newton.GeoType(int(kinds[s])).name)
        if kind is None:
            raise ValueError(f"shape {s} of body {labels[bodies[s]]} is a {newton.GeoType(int(kinds[s])).name}: "
                             "no primitive draws it")
        body = int(bodies[s])
        role = ROLES.get(int(category[s]) if s < len(category) else 0, "leg")
        n = count[body] = count.get(body, -1) + 1
        size = {"box": 3, "sphere": 1}.get(kind, 2)
        out.append(Primitive(f"{labels[body]}/{n}", body, kind, tuple(float(x) for x in scales[s][:size]),
                             xforms[s].astype(np.float64), COLORS[role], role))
    return out + hinge_primitives(env)


def hinge_primitives(env) -> list[Primitive]:
    """A short cylinder per payload hinge at its anchor on the payload, along its axis."""
    model, team = env.sim.model, env.sim.team
    child, x_c = model.joint_child.numpy(), model.joint_X_c.numpy()
    axes, dof_start = model.joint_axis.numpy(), model.joint_qd_start.numpy()
    out = []
    for i, j in enumerate(team.hinges):
        axis = axes[dof_start[j]] / np.linalg.norm(axes[dof_start[j]])
        pose = compose(x_c[j].astype(np.float64), np.r_[0.0, 0.0, 0.0, z_to(axis)])
        out.append(Primitive(f"robot{i}/hinge", int(child[j]), "cylinder", (HINGE_RADIUS, HINGE_HALF_LENGTH),
                             pose, COLORS["hinge"], "hinge"))
    return out


def z_to(axis) -> np.ndarray:
    """The quaternion (xyzw) turning the z axis onto the unit vector ``axis``."""
    return turn_onto(np.array([0.0, 0.0, 1.0]), axis)


def turn_onto(start, axis) -> np.ndarray:
    """The quaternion (xyzw) turning the unit vector ``start`` onto the unit vector ``axis``."""
    cross, dot = np.cross(start, axis), float(np.dot(start, axis))
    if dot < -1 + 1e-9:  # half a turn about an axis normal to start
        normal = np.cross(start, [1.0, 0.0, 0.0] if abs(start[0]) < 0.9 else [0.0, 1.0, 0.0])
        return np.r_[normal / np.linalg.norm(normal), 0.0]
    q = np.r_[cross, 1.0 + dot]
    return q / np.linalg.norm(q)


def velocity_arrows(payload_pose: np.ndarray, info: dict) -> np.ndarray:
    """``[2, 2, 3]`` start and end of the commanded and the actual payload xy velocity arrows
    (:data:`ARROW_COLORS`; m/s drawn as m), in the world frame, :data:`ARROW_HEIGHT` above the
    payload: ``info``'s ``command`` and ``payload_lin_vel``, both in the payload frame."""
    start = payload_pose[:3] + np.array([0.0, 0.0, ARROW_HEIGHT])
    q = np.asarray(payload_pose[3:], np.float64)
    ends = [start + frames.quat_rotate(q, np.r_[np.asarray(v, np.float64)[:2], 0.0], np)
            for v in (info["command"], info["payload_lin_vel"])]
    return np.array([[start, end] for end in ends], np.float32)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The pose ``a`` then ``b`` (``b`` given in ``a``'s frame), ``[..., 7]``."""
    return np.concatenate([a[..., :3] + frames.quat_rotate(a[..., 3:], b[..., :3], np), frames.quat_multiply(a[..., 3:], b[..., 3:], np)], -1)


def world_poses(prims: list[Primitive], body_poses: np.ndarray) -> np.ndarray:
    """``[primitives, 7]`` world poses of ``prims`` on bodies at ``body_poses [bodies, 7]``."""
    body = np.array([p.body for p in prims])
    return compose(np.asarray(body_poses, np.float64)[body], np.stack([p.pose for p in prims]))


def terrain_mesh(grid, max_cells: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V, 3], triangles [T, 3])`` of the terrain's height grid, every k-th sample
    so that neither side has more than ``max_cells`` cells; a flat terrain is a 40 m square."""
    if grid.is_flat:
        h = 20.0
        vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        return vertices, np.array([[0, 1, 2], [0, 2, 3]])
    heights = np.asarray(grid.heights, np.float64)  # rows along y, as TeamSim lays it
    k = max(1, int(np.ceil((max(heights.shape) - 1) / max_cells)))
    rows, cols = np.arange(0, heights.shape[0], k), np.arange(0, heights.shape[1], k)
    z = heights[np.ix_(rows, cols)]
    x, y = np.meshgrid(grid.origin[0] + cols * grid.spacing, grid.origin[1] + rows * grid.spacing)
    vertices = np.stack([x, y, z], -1).reshape(-1, 3)
    ny, nx = z.shape
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    triangles = np.concatenate([np.stack([i, i + 1, i + nx + 1], 1), np.stack([i, i + nx + 1, i + nx], 1)])
    return vertices, triangles
