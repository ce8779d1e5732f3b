"""The Warp kernels of the team simulation (:mod:`newtoncarry.sim.simulator`).

Each kernel works on all W worlds at once and indexes world ``w``'s entries as
``w * <count per world> + <index in the template world>`` (the indices come from
:class:`newtoncarry.sim.builder.TeamLayout`). They cover the simulator's jobs around the
solver step: inputs (joint targets, payload kicks), resets with per-world randomization,
and the read-out (poses, joints, hinge gaps, ground contact forces by body part).
"""

from __future__ import annotations

import warp as wp

import newtoncarry.joints as joints
import newtoncarry.sim.robot as rb
from newtoncarry.sim.heightscan import bilinear_height

NUM_JOINTS = wp.constant(joints.NUM_JOINTS)  # actuated joints per robot, as a kernel constant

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
    nacon: wp.array[int],
    contact_worldid: wp.array[int],
    contact_geom: wp.array[wp.vec2i],
    contact_force: wp.array[wp.spatial_vector],  # [naconmax] contact frame, normal first (mujoco_warp.contact_force)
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
    fn = wp.max(contact_force[c][0], 0.0)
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
    for k in range(NUM_JOINTS):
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
def foot_readout_kernel(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    body_com: wp.array[wp.vec3],
    bodies_per_world: int,
    foot_local: wp.array2d[wp.int32],  # [N, 4] shank body of each foot
    foot_offset: wp.array2d[wp.vec3],  # [N, 4] foot-sphere centre in that body's frame
    foot_radius: float,
    heights: wp.array2d[wp.float32],
    origin: wp.vec2,
    spacing: float,
    # outputs
    clearance: wp.array3d[wp.float32],
    speed: wp.array3d[wp.float32],
):
    w, r, k = wp.tid()
    b = w * bodies_per_world + foot_local[r, k]
    x = body_q[b]
    centre = wp.transform_point(x, foot_offset[r, k])
    clearance[w, r, k] = centre[2] - foot_radius - bilinear_height(heights, origin, spacing, centre[0], centre[1])
    # body_qd's linear part is the centre of mass's velocity
    v = body_qd[b]
    arm = centre - wp.transform_point(x, body_com[b])
    vel = wp.spatial_top(v) + wp.cross(wp.spatial_bottom(v), arm)
    speed[w, r, k] = wp.sqrt(vel[0] * vel[0] + vel[1] * vel[1])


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
        for k in range(NUM_JOINTS):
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
    body_subtreemass: wp.array2d[wp.float32],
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
        # MuJoCo divides by the subtree mass for the centre of mass that its dynamics are taken
        # about; left nominal, that centre lands (1 - m / nominal) x the payload's distance from
        # the world origin away, and float32 round-off there blows up tiles tens of metres out.
        # The payload is a root with no children: its subtree is itself.
        body_subtreemass[w, payload_mj_body] = m
        mass_out[w] = m

