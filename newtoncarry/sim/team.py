"""A team: N robots under one rectangular payload, each arm tip hinged to it.

Layout (payload frame: x forward, y left; every robot faces +x). Robots stand in rows
along x, ``row_spacing`` apart, at most two robots a row ``lateral_spacing`` apart; the
front row holds a single centred robot when N is odd::

    N=2: 1-1   N=3: 1-2   N=4: 2-2   N=5: 1-2-2   N=6: 2-2-2

Each arm tip meets the payload's underside straight above its robot's base origin
(the baked holding pose, see ``robot.py``). The hinge is a revolute *loop joint*: made
with ``add_joint_revolute`` but left out of every articulation, so ``SolverMuJoCo``
enforces it as two CONNECT equalities 5 cm apart along the hinge axis. Its anchors are
taken at the reference pose, which is why the holding pose is the arms' zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

import newton

import newtoncarry.sim.robot as rb
from newtoncarry.config import MAX_ROBOTS, MIN_ROBOTS, RobotConfig, TeamConfig

ROW_PATTERNS = {2: (1, 1), 3: (1, 2), 4: (2, 2), 5: (1, 2, 2), 6: (2, 2, 2)}


def team_layout(cfg: TeamConfig) -> np.ndarray:
    """Robot base positions (x, y) in the payload frame, ``[N, 2]``, front row first."""
    n = cfg.num_robots
    if n not in ROW_PATTERNS:
        raise ValueError(f"num_robots must be an integer in {MIN_ROBOTS}..{MAX_ROBOTS}, got {n!r}")
    rows = ROW_PATTERNS[n]
    xs = (np.arange(len(rows))[::-1] - (len(rows) - 1) / 2.0) * cfg.row_spacing
    out = []
    for x, count in zip(xs, rows):
        ys = [0.0] if count == 1 else [0.5 * cfg.lateral_spacing, -0.5 * cfg.lateral_spacing]
        out.extend((x, y) for y in ys)
    return np.array(out, dtype=np.float64)


def payload_extents(cfg: TeamConfig) -> tuple[float, float, float]:
    """Payload box extents (x, y, z) [m]: the configured size, or the anchors' bounding
    box plus the margin. A configured payload must cover every anchor."""
    xy = team_layout(cfg)
    if cfg.payload_size is None:
        span = xy.max(0) - xy.min(0) + 2.0 * cfg.payload_margin
        return float(span[0]), float(span[1]), 0.05
    sx, sy, sz = cfg.payload_size
    if np.any(np.abs(xy[:, 0]) > sx / 2) or np.any(np.abs(xy[:, 1]) > sy / 2):
        raise ValueError(f"payload_size {cfg.payload_size} does not cover the hinge anchors {xy.tolist()}")
    return float(sx), float(sy), float(sz)


def box_inertia(mass: float, extents) -> wp.mat33:
    x, y, z = extents
    return wp.mat33(mass * (y * y + z * z) / 12.0, 0.0, 0.0,
                    0.0, mass * (x * x + z * z) / 12.0, 0.0,
                    0.0, 0.0, mass * (x * x + y * y) / 12.0)


@dataclass
class TeamHandles:
    """Indices of one team inside its (single-world) builder."""

    robots: list[rb.RobotHandles]
    payload: int
    payload_joint: int
    hinges: list[int]
    layout: np.ndarray
    """``[N, 2]`` base positions in the payload frame."""
    anchors: np.ndarray
    """``[N, 3]`` hinge anchors in the payload frame."""
    payload_extents: tuple[float, float, float]
    base_height: float
    """Spawn height of the base origins above the ground [m]."""
    payload_height: float
    """Spawn height of the payload centre [m]."""
    shape_category: np.ndarray
    """``[shapes]`` category of each shape (``robot.CAT_*``)."""
    shape_robot: np.ndarray
    """``[shapes]`` robot index of each shape, -1 for the payload."""
    shape_foot: np.ndarray
    """``[shapes]`` foot index 0..3 of each foot shape, -1 otherwise."""


def shape_config(gap: float) -> newton.ModelBuilder.ShapeConfig:
    """Collision shapes carry no density (masses are given per link)."""
    return newton.ModelBuilder.ShapeConfig(density=0.0, mu=1.0, gap=gap)


def build_team(robot_cfg: RobotConfig, team_cfg: TeamConfig, gap: float = 0.01,
               device=None) -> tuple[newton.ModelBuilder, TeamHandles]:
    """One world's builder with N robots, the payload and the N hinges."""
    layout = team_layout(team_cfg)
    extents = payload_extents(team_cfg)
    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    cfg = shape_config(gap)
    base_z = rb.stand_height(robot_cfg, device)
    robots = [
        rb.add_robot(builder, robot_cfg, wp.transform(wp.vec3(x, y, base_z), wp.quat_identity()), f"robot{i}", cfg)
        for i, (x, y) in enumerate(layout)
    ]
    # Bake the stance into the reference joint positions and targets (coordinate layout).
    default_q = rb.default_joint_positions(robot_cfg)
    for r in robots:
        for j, q in zip(r.joints[1:], default_q):
            start = builder.joint_q_start[j]
            builder.joint_q[start] = float(q)
            builder.joint_target_q[start] = float(q)

    tip_z = base_z + rb.ARM_TIP_HEIGHT
    payload_z = tip_z + extents[2] / 2
    payload = builder.add_link(
        xform=wp.transform(wp.vec3(0.0, 0.0, payload_z), wp.quat_identity()), mass=team_cfg.payload_mass,
        inertia=box_inertia(team_cfg.payload_mass, extents), label="payload",
    )
    payload_shape = builder.add_shape_box(payload, hx=extents[0] / 2, hy=extents[1] / 2, hz=extents[2] / 2, cfg=cfg,
                                          label="payload_box")
    payload_joint = builder.add_joint_free(payload, label="payload_root")
    builder.add_articulation([payload_joint], label="payload")

    axis = (0.0, 1.0, 0.0) if team_cfg.hinge_axis == "y" else (1.0, 0.0, 0.0)
    anchors = np.column_stack([layout, np.full(len(layout), -extents[2] / 2)])
    hinges = []
    for i, r in enumerate(robots):
        # Left out of every articulation: SolverMuJoCo turns it into two CONNECT rows.
        hinges.append(builder.add_joint_revolute(
            r.fore, payload,
            parent_xform=wp.transform(wp.vec3(*r.tip_local), wp.quat_identity()),
            child_xform=wp.transform(wp.vec3(*anchors[i]), wp.quat_identity()),
            axis=axis, label=f"robot{i}/payload_hinge", collision_filter_parent=True,
        ))
        # The arm holding the payload never collides with it.
        for s, (cat, _) in r.shape_category.items():
            if cat == rb.CAT_ARM:
                builder.add_shape_collision_filter_pair(s, payload_shape)

    shape_count = builder.shape_count
    category = np.zeros(shape_count, dtype=np.int32)
    robot_of = np.full(shape_count, -1, dtype=np.int32)
    foot_of = np.full(shape_count, -1, dtype=np.int32)
    for i, r in enumerate(robots):
        for s, (cat, foot) in r.shape_category.items():
            category[s], robot_of[s], foot_of[s] = cat, i, foot
    category[payload_shape] = rb.CAT_PAYLOAD
    handles = TeamHandles(
        robots=robots, payload=payload, payload_joint=payload_joint, hinges=hinges, layout=layout,
        anchors=anchors, payload_extents=extents, base_height=base_z, payload_height=payload_z,
        shape_category=category, shape_robot=robot_of, shape_foot=foot_of,
    )
    return builder, handles


def team_mass(handles: TeamHandles, payload_mass: float) -> float:
    return len(handles.robots) * rb.ROBOT_MASS + payload_mass
