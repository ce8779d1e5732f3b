"""ANYmal C with a 4-DoF arm, built from ``shared/facts/anymal_c.md`` with Newton's builder.

Frames: the base frame has x forward, y left, z up (the public model's 180 deg spawn yaw
is not used: a robot's heading is set by the team layout). Body poses are relative to
the parent body, as in MuJoCo; each joint sits at its child body's origin with its axis
in the child frame, so ``parent_xform`` = the body's pose and ``child_xform`` = identity.

The arm is this project's design (the paper gives no dimensions), chosen so that the
robot's total mass matches the paper's totals (about 57-61 kg a robot):

==============  =====  =======================================================
link            mass   geometry
==============  =====  =======================================================
arm_turret      5.0    mount + yaw drive on top of the base, cylinder r 6 cm
arm_shoulder    1.5    pitch drive, cylinder r 5 cm along y
arm_upper       3.5    0.30 m, capsule r 4 cm
arm_fore        2.5    0.30 m, capsule r 3.5 cm; the tip holds the payload hinge
==============  =====  =======================================================

Arm joints: yaw (z) at the top of the base, pitch (y), roll (about the upper arm's long
axis) and elbow (y). The *holding pose* is baked into the joint frames: at zero arm
angles the upper arm leans 45 deg forward and the elbow bends 90 deg back, so the tip
stands 0.594 m straight above the base origin. Newton's loop joints take their anchors
at this reference pose (all revolute coordinates zero), so zero must be the hold pose.

Collision: every primitive listed in the facts, plus the arm's. Drive-housing
cylinders whose axis the facts leave open are aligned with their joint axis (local x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

import newton

from newtoncarry.config import RobotConfig
from newtoncarry.joints import LEG_NAMES, NUM_JOINTS, NUM_LEG_JOINTS


FOOT_RADIUS = 0.03

# Shape categories, used to classify ground contacts (see ``simulator.py``).
CAT_NONE, CAT_BASE, CAT_LEG, CAT_FOOT, CAT_ARM, CAT_PAYLOAD, CAT_TERRAIN = range(7)

# ----------------------------------------------------------------------------------------
# ANYmal C facts (units m, kg, kg m^2; quaternions written (w, x, y, z) as in the facts).
BASE_MASS = 19.2035
BASE_COM = (0.0025, 0.0, 0.0502071)
BASE_PRINCIPAL_INERTIA = (0.639559, 0.624031, 0.217374)
BASE_INERTIA_QUAT = (0.5, 0.5, 0.5, 0.5)
BASE_HALF_HEIGHT = 0.09  # top of the base box
HIP_MASS, THIGH_MASS, SHANK_MASS = 2.781, 3.071, 0.58842
ANYMAL_MASS = BASE_MASS + 4 * (HIP_MASS + THIGH_MASS + SHANK_MASS)  # 44.97 kg

# per leg: hip pos in base, hip quat, HAA axis sign, HAA range, thigh quat, HFE/KFE axis sign,
_LEGS = {
    "LF": ((0.2999, 0.104, 0.0), (0.258819, 0.965926, 0.0, 0.0), +1.0, (-0.72, 0.49),
           (0.183013, -0.683013, 0.683013, 0.183013), +1.0),
    "RF": ((0.2999, -0.104, 0.0), (0.258819, -0.965926, 0.0, 0.0), +1.0, (-0.49, 0.72),
           (0.183013, 0.683013, 0.683013, -0.183013), -1.0),
    "LH": ((-0.2999, 0.104, 0.0), (0.0, 0.0, 0.965926, -0.258819), -1.0, (-0.72, 0.49),
           (0.183013, 0.683013, 0.683013, -0.183013), +1.0),
    "RH": ((-0.2999, -0.104, 0.0), (0.0, 0.0, -0.965926, -0.258819), -1.0, (-0.49, 0.72),
           (-0.183013, 0.683013, -0.683013, -0.183013), -1.0),
}
THIGH_POS = (0.0599, 0.0725816, -0.041905)  # y: - for LF and RH, + for RF and LH
SHANK_POS = (0.1003, 0.0, -0.285)
HFE_KFE_RANGE = 9.42478
FOOT_POS = (0.01305, -0.08795, -0.31547 + 0.02325)  # LF; y flips with the leg's sign

HIP_INERTIAL = (0.05666, -0.015294, -0.0082978), (0.005857, 0.004919, 0.003291)
THIGH_INERTIAL = (0.0308147, 4.65e-5, -0.245696), (0.03025, 0.02989, 0.004185)
SHANK_INERTIAL = (0.005462, -0.0612528, -0.0806598), (0.010164, 0.009238, 0.001119)

# ----------------------------------------------------------------------------------------
# Arm (this project's design, see the module docstring).
ARM_MOUNT = (0.0, 0.0, BASE_HALF_HEIGHT)
TURRET_HEIGHT = 0.08
UPPER_LENGTH = 0.30
FORE_LENGTH = 0.30
HOLD_TILT = math.radians(45.0)
TURRET_MASS, SHOULDER_MASS, UPPER_MASS, FORE_MASS = 5.0, 1.5, 3.5, 2.5
ARM_MASS = TURRET_MASS + SHOULDER_MASS + UPPER_MASS + FORE_MASS
ROBOT_MASS = ANYMAL_MASS + ARM_MASS
ARM_TIP_HEIGHT = ARM_MOUNT[2] + TURRET_HEIGHT + (UPPER_LENGTH + FORE_LENGTH) * math.cos(HOLD_TILT)
"""Height of the arm tip above the base origin in the holding pose [m]."""


def wxyz(q) -> wp.quat:
    """A unit Warp quaternion (x, y, z, w) from the facts' (w, x, y, z) order."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return wp.quat(x / n, y / n, z / n, w / n)


def _rotated_inertia(principal, quat_wxyz) -> wp.mat33:
    R = np.array(wp.quat_to_matrix(wxyz(quat_wxyz)), dtype=np.float64).reshape(3, 3)
    inertia = R @ np.diag(principal) @ R.T
    return wp.mat33(*inertia.reshape(-1).tolist())


def _diag(principal) -> wp.mat33:
    return wp.mat33(principal[0], 0.0, 0.0, 0.0, principal[1], 0.0, 0.0, 0.0, principal[2])


def _flip_y(v, sign):
    """Facts give LF values; legs with sign +1 flip the y component."""
    return (v[0], -v[1] if sign > 0 else v[1], v[2])


def _cylinder_inertia(mass, radius, half_height) -> wp.mat33:
    ixx = mass * (3.0 * radius**2 + (2.0 * half_height) ** 2) / 12.0
    return _diag((ixx, ixx, 0.5 * mass * radius**2))


@dataclass
class RobotHandles:
    """Indices of one robot inside its builder."""

    base: int
    joints: list[int]
    """Free root joint first, then the 16 actuated joints in ``JOINT_NAMES`` order."""
    fore: int
    """Forearm body, which carries the payload hinge at ``tip_local``."""
    tip_local: tuple[float, float, float]
    feet: list[int]
    """Foot sphere shapes in ``LEG_NAMES`` order."""
    arm_bodies: list[int]
    shape_category: dict[int, tuple[int, int]] = field(default_factory=dict)
    """shape index -> (category, foot index or -1)."""


def default_joint_positions(cfg: RobotConfig) -> np.ndarray:
    """The 16 default joint angles: legged_gym's stance for the legs, zero (the baked
    holding pose) for the arm. Front and hind legs mirror each other."""
    q = np.zeros(NUM_JOINTS, dtype=np.float32)
    for i, leg in enumerate(LEG_NAMES):
        front = leg.endswith("F")
        q[3 * i + 1] = cfg.stand_hfe if front else -cfg.stand_hfe
        q[3 * i + 2] = cfg.stand_kfe if front else -cfg.stand_kfe
    return q


def effort_limits(cfg: RobotConfig) -> np.ndarray:
    return np.array([cfg.leg_effort_limit] * NUM_LEG_JOINTS + [cfg.arm_effort_limit] * 4, dtype=np.float32)


def stand_height(cfg: RobotConfig, device=None) -> float:
    """Base height [m] at which the feet of the default pose touch flat ground.
    ``device``: where to run the forward kinematics (a Warp build without a CPU compiler
    cannot run it on the CPU, so this follows the simulation's device)."""
    b = newton.ModelBuilder()
    h = add_robot(b, cfg, wp.transform_identity(), "probe", newton.ModelBuilder.ShapeConfig())
    q = np.array(b.joint_q, dtype=np.float32)
    q[7:] = default_joint_positions(cfg)
    model = b.finalize(device=device)
    state = model.state()
    newton.eval_fk(model, wp.array(q, dtype=float, device=model.device), model.joint_qd, state)
    body_q = state.body_q.numpy()
    shape_body = model.shape_body.numpy()
    shape_xf = model.shape_transform.numpy()
    lowest = min(
        np.array(wp.transform_point(wp.transform(*_split(body_q[shape_body[f]])), wp.vec3(*shape_xf[f][:3])))[2]
        for f in h.feet
    )
    return float(-lowest + FOOT_RADIUS)


def _split(x):
    return wp.vec3(*x[:3]), wp.quat(*x[3:])


def add_robot(
    builder: newton.ModelBuilder,
    cfg: RobotConfig,
    base_xform: wp.transform,
    prefix: str,
    shape_cfg: newton.ModelBuilder.ShapeConfig,
) -> RobotHandles:
    """Add one robot as an articulation with a free base; returns its indices."""
    parts = _RobotParts(builder, cfg, prefix, shape_cfg)
    base = parts.add_base(base_xform)
    joints = [builder.add_joint_free(base, label=f"{prefix}/root")]
    feet = []
    for k, leg in enumerate(LEG_NAMES):
        leg_joints, foot = parts.add_leg(base, k, leg)
        joints += leg_joints
        feet.append(foot)
    arm_joints, arm_bodies = parts.add_arm(base)
    joints += arm_joints
    builder.add_articulation(joints, label=prefix)
    parts.filter_collisions(base, joints)
    return RobotHandles(
        base=base, joints=joints, fore=arm_bodies[-1], tip_local=(0.0, 0.0, FORE_LENGTH), feet=feet,
        arm_bodies=arm_bodies, shape_category=parts.shapes,
    )


class _RobotParts:
    """Adds one robot's links, shapes and joints to ``builder`` (the order of the calls is the
    order of the model's indices) and records each shape's category."""

    def __init__(self, builder: newton.ModelBuilder, cfg: RobotConfig, prefix: str,
                 shape_cfg: newton.ModelBuilder.ShapeConfig):
        self.b, self.cfg, self.prefix, self.shape_cfg = builder, cfg, prefix, shape_cfg
        self.shapes: dict[int, tuple[int, int]] = {}
        # Made here, not at import: calling a Warp builtin initialises Warp.
        self.along_x = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), math.pi / 2)  # shape z -> body x
        self.along_y = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), math.pi / 2)  # shape z -> body y
        self.identity = wp.quat_identity()

    def shape(self, kind, body, category, foot=-1, **kw):
        cfg_ = self.shape_cfg
        if category == CAT_FOOT:
            cfg_ = self.shape_cfg.copy()
            cfg_.mu = self.cfg.foot_friction
        s = getattr(self.b, f"add_shape_{kind}")(body, cfg=cfg_, **kw)
        self.shapes[s] = (category, foot)
        return s

    def xf(self, pos, quat=None):
        return wp.transform(wp.vec3(*pos), self.identity if quat is None else quat)

    def revolute(self, parent, child, pos, quat, axis, name, kp, kd, effort, limits=None):
        lo, hi = limits if limits is not None else (None, None)
        return self.b.add_joint_revolute(
            parent, child, parent_xform=self.xf(pos, quat), axis=axis, target_ke=kp, target_kd=kd,
            effort_limit=effort, armature=self.cfg.armature, damping=self.cfg.joint_damping,
            limit_lower=lo, limit_upper=hi, label=f"{self.prefix}/{name}",
        )

    def add_base(self, base_xform: wp.transform) -> int:
        """The base link and its collision shapes (box, bumpers, drive housings, the top cylinder)."""
        b, shape, xf, prefix = self.b, self.shape, self.xf, self.prefix
        base = b.add_link(
            xform=base_xform, mass=BASE_MASS, com=wp.vec3(*BASE_COM),
            inertia=_rotated_inertia(BASE_PRINCIPAL_INERTIA, BASE_INERTIA_QUAT), label=f"{prefix}/base",
        )
        shape("box", base, CAT_BASE, hx=0.29, hy=0.07, hz=0.09, label=f"{prefix}/base_box")
        for sx in (-1.0, 1.0):
            shape("box", base, CAT_BASE, xform=xf((sx * 0.4695, 0.0, 0.0)), hx=0.055, hy=0.07, hz=0.09)
            for sy in (-1.0, 1.0):
                shape("cylinder", base, CAT_BASE, xform=xf((sx * 0.2175, sy * 0.07, 0.0), self.along_y), radius=0.09,
                      half_height=0.0725)
                shape("cylinder", base, CAT_BASE, xform=xf((sx * 0.4695, sy * 0.07, 0.0), self.along_y), radius=0.09,
                      half_height=0.055)
        shape("cylinder", base, CAT_BASE, xform=xf((-0.364, 0.0, 0.1335)), radius=0.07, half_height=0.06)
        return base

    def add_leg(self, base: int, k: int, leg: str) -> tuple[list[int], int]:
        """Hip, thigh and shank of leg ``k`` with their HAA, HFE and KFE joints: ``(joints, foot shape)``."""
        b, shape, xf, prefix, along_x = self.b, self.shape, self.xf, self.prefix, self.along_x
        kp, kd, eff = self.cfg.leg_kp, self.cfg.leg_kd, self.cfg.leg_effort_limit
        hip_pos, hip_quat, haa_sign, haa_range, thigh_quat, fe_sign = _LEGS[leg]
        mirror = 1.0 if leg in ("RF", "LH") else -1.0  # facts: "the y sign flips for RF and LH"
        com, inertia = HIP_INERTIAL
        hip = b.add_link(mass=HIP_MASS, com=wp.vec3(*_flip_y(com, mirror)), inertia=_diag(inertia),
                         label=f"{prefix}/{leg}_HIP")
        shape("cylinder", hip, CAT_LEG, xform=xf(_flip_y((0.0599, -0.01196, -0.0069), mirror), along_x), radius=0.05,
              half_height=0.07)
        haa = self.revolute(base, hip, hip_pos, wxyz(hip_quat), (haa_sign, 0.0, 0.0), f"{leg}_HAA", kp, kd, eff,
                            haa_range)

        com, inertia = THIGH_INERTIAL
        thigh = b.add_link(mass=THIGH_MASS, com=wp.vec3(*_flip_y(com, mirror)), inertia=_diag(inertia),
                           label=f"{prefix}/{leg}_THIGH")
        shape("cylinder", thigh, CAT_LEG, xform=xf((0.04, 0.0, 0.0), along_x), radius=0.065, half_height=0.04)
        shape("box", thigh, CAT_LEG, xform=xf((0.03, 0.0, -0.141314)), hx=0.0375, hy=0.03, hz=0.141314)
        shape("cylinder", thigh, CAT_LEG, xform=xf((0.0303, 0.0, -0.285), along_x), radius=0.05, half_height=0.07)
        thigh_pos = (THIGH_POS[0], THIGH_POS[1] * (1.0 if mirror > 0 else -1.0), THIGH_POS[2])
        hfe = self.revolute(hip, thigh, thigh_pos, wxyz(thigh_quat), (fe_sign, 0.0, 0.0), f"{leg}_HFE", kp, kd, eff,
                            (-HFE_KFE_RANGE, HFE_KFE_RANGE))

        com, inertia = SHANK_INERTIAL
        shank = b.add_link(mass=SHANK_MASS, com=wp.vec3(*_flip_y(com, mirror)), inertia=_diag(inertia),
                           label=f"{prefix}/{leg}_SHANK")
        shape("cylinder", shank, CAT_LEG, xform=xf((0.02, 0.0, 0.0), along_x), radius=0.06, half_height=0.02)
        shape("box", shank, CAT_LEG, xform=xf(_flip_y((0.02, -0.0575, 0.0), mirror)), hx=0.0575, hy=0.03375, hz=0.019)
        shape("cylinder", shank, CAT_LEG, xform=xf(_flip_y((0.01305, -0.08795, -0.168985), mirror)), radius=0.0175,
              half_height=0.141252)
        foot = shape("sphere", shank, CAT_FOOT, foot=k, xform=xf(_flip_y(FOOT_POS, mirror)), radius=FOOT_RADIUS,
                     label=f"{prefix}/{leg}_foot")
        kfe = self.revolute(thigh, shank, SHANK_POS, self.identity, (fe_sign, 0.0, 0.0), f"{leg}_KFE", kp, kd, eff,
                            (-HFE_KFE_RANGE, HFE_KFE_RANGE))
        return [haa, hfe, kfe], foot

    def add_arm(self, base: int) -> tuple[list[int], list[int]]:
        """Turret, shoulder, upper arm and forearm with the yaw, pitch, roll and elbow joints, the
        holding pose baked into their frames: ``(joints, bodies)``."""
        b, shape, xf, prefix, identity = self.b, self.shape, self.xf, self.prefix, self.identity
        kp, kd, eff = self.cfg.arm_kp, self.cfg.arm_kd, self.cfg.arm_effort_limit
        turret = b.add_link(mass=TURRET_MASS, com=wp.vec3(0.0, 0.0, TURRET_HEIGHT / 2),
                            inertia=_cylinder_inertia(TURRET_MASS, 0.06, TURRET_HEIGHT / 2), label=f"{prefix}/arm_turret")
        shape("cylinder", turret, CAT_ARM, xform=xf((0.0, 0.0, TURRET_HEIGHT / 2)), radius=0.06,
              half_height=TURRET_HEIGHT / 2 - 0.005)
        yaw = self.revolute(base, turret, ARM_MOUNT, identity, (0.0, 0.0, 1.0), "arm_yaw", kp, kd, eff,
                            (-math.pi, math.pi))

        shoulder = b.add_link(mass=SHOULDER_MASS, inertia=_cylinder_inertia(SHOULDER_MASS, 0.05, 0.05),
                              label=f"{prefix}/arm_shoulder")
        pitch = self.revolute(turret, shoulder, (0.0, 0.0, TURRET_HEIGHT), identity, (0.0, 1.0, 0.0), "arm_pitch", kp,
                              kd, eff, (-1.5, 1.5))

        tilt = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), HOLD_TILT)
        upper = b.add_link(mass=UPPER_MASS, com=wp.vec3(0.0, 0.0, UPPER_LENGTH / 2),
                           inertia=_cylinder_inertia(UPPER_MASS, 0.04, UPPER_LENGTH / 2), label=f"{prefix}/arm_upper")
        shape("capsule", upper, CAT_ARM, xform=xf((0.0, 0.0, UPPER_LENGTH / 2)), radius=0.04,
              half_height=UPPER_LENGTH / 2 - 0.04)
        roll = self.revolute(shoulder, upper, (0.0, 0.0, 0.0), tilt, (0.0, 0.0, 1.0), "arm_roll", kp, kd, eff,
                             (-math.pi, math.pi))

        bend = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), -2.0 * HOLD_TILT)
        fore = b.add_link(mass=FORE_MASS, com=wp.vec3(0.0, 0.0, FORE_LENGTH / 2),
                          inertia=_cylinder_inertia(FORE_MASS, 0.035, FORE_LENGTH / 2), label=f"{prefix}/arm_fore")
        shape("capsule", fore, CAT_ARM, xform=xf((0.0, 0.0, FORE_LENGTH / 2)), radius=0.035,
              half_height=FORE_LENGTH / 2 - 0.035)
        elbow = self.revolute(upper, fore, (0.0, 0.0, UPPER_LENGTH), bend, (0.0, 1.0, 0.0), "arm_elbow", kp, kd, eff,
                              (-2.0, 2.0))
        return [yaw, pitch, roll, elbow], [turret, shoulder, upper, fore]

    def filter_collisions(self, base: int, joints: list[int]) -> None:
        """No contacts within the arm chain; without ``self_collisions`` none between any two of the
        robot's bodies, with them none between the base and the thighs."""
        b, shapes = self.b, self.shapes
        arm_shapes = [sh for sh, (cat, _) in shapes.items() if cat == CAT_ARM]
        for i, sa in enumerate(arm_shapes):
            # The upper arm's root sits inside the turret (through the shoulder link):
            # links of the arm chain never collide with each other.
            for sb in arm_shapes[i + 1:]:
                b.add_shape_collision_filter_pair(sa, sb)
        if not self.cfg.self_collisions:
            bodies = [base] + [b.joint_child[j] for j in joints[1:]]
            robot_shapes = [s for s in shapes if b.shape_body[s] in bodies]
            for i, sa in enumerate(robot_shapes):
                for sb in robot_shapes[i + 1:]:
                    if b.shape_body[sa] != b.shape_body[sb]:
                        b.add_shape_collision_filter_pair(sa, sb)
        else:
            # The public model excludes base-thigh contacts: the thigh drive housings
            # overlap the base at rest.
            thighs = [b.joint_child[j] for j in joints[2::3][:4]]
            base_shapes = [s for s in shapes if b.shape_body[s] == base]
            for s in shapes:
                if b.shape_body[s] in thighs:
                    for sb in base_shapes:
                        b.add_shape_collision_filter_pair(s, sb)
