"""Terrain contacts computed from the known cell heights, without GJK/EPA.

MuJoCo Warp 3.17's heightfield collider is unsound on this terrain (``docs/terrain-contacts.md``).
The terrain is piecewise constant on cells, so it is modelled here exactly as what it is: the
union of one box per cell, whose top is the cell's height and which extends downward.

- Spheres against the union are exact. The distance to a union is the smallest distance to
  its members, and a member's closest point is ``(clamp x to the cell, clamp y to the cell,
  min(z, top))``. One contact is emitted per cell within radius + gap, unless that point lies
  on a neighbouring column at least as high: then it is no edge of the union (two cells of
  equal height join in a plane) and the neighbour's own contact is the one that counts. So a
  sphere on a flat patch gets one vertical contact, as on a plane; at a step it gets the
  tread's vertical contact and the riser's horizontal one. A centre inside a column leaves
  through the nearest exposed face (the top, or a side above the neighbour).
- Every other geom is covered by proxy spheres (:func:`proxy_spheres`), a documented
  approximation: capsules and long cylinders by spheres of their radius along the axis, flat
  cylinders by a ring (spheres at most their radius apart), boxes by a grid of spheres of the
  smallest half extent ``max_spacing`` apart (a box's faces sag between them; the boxes are
  the bases, thighs and payload, whose ground contact ends the episode or is penalized). A proxy
  keeps only its deepest contact and detects within :data:`PROXY_GAP`, so that shanks and
  bases do not crowd the feet out of the world's contact budget.

:class:`CellTerrainCollider` fills one ``newton.Contacts`` buffer per substep for
``SolverMuJoCo(use_mujoco_contacts=False)``: Newton's collision pipeline writes the pairs that
do not involve the terrain (self, robot-robot, robot-payload), then one kernel appends the
terrain contacts. Everything runs on the device, so a CUDA graph can hold it.
"""

from __future__ import annotations

import math

import mujoco_warp
import numpy as np
import warp as wp

import newton

from newtoncarry.sim.terrain import TerrainGrid

BLOCK_CELLS = wp.constant(8)
"""Cells along one edge of the coarse blocks whose (dilated) maximum height lets a proxy sphere
far above the terrain skip the cell loop after one look-up."""
OVERFLOW_BIT = wp.constant(int(mujoco_warp.OverflowType.NARROWPHASE))
"""Set in :attr:`CellTerrainCollider.overflow` for a world whose terrain contacts exceeded its budget
(MuJoCo Warp's own "contacts dropped" bit, so the simulator's read-out reports it the same way)."""
NO_CELL = wp.constant(-1.0e9)
"""Height of the missing cells outside the grid: the terrain ends there, as the heightfield does."""
PROXY_GAP = 0.005
"""Detection gap [m] of proxy spheres (sphere geoms keep the model's): contacts are found anew
every substep, and 5 mm covers a 1 m/s approach within one 5 ms substep; a larger gap fills the
budget with idle contacts of shanks standing beside a riser."""


def proxy_spheres(geo_type: int, scale, max_spacing: float) -> list[tuple[tuple[float, float, float], float]]:
    """Spheres ``[((x, y, z) in the shape frame, radius), ...]`` that stand in for one convex
    geom against the terrain (Newton's ``GeoType`` and ``shape_scale``; capsule and cylinder axes
    along local z). Spheres are exact; the rest lie inside the geom and touch its surface."""

    def line(half: float, spacing: float) -> np.ndarray:
        """Points from -half to half, at most ``spacing`` apart."""
        if half <= 0.0:
            return np.zeros(1)
        return np.linspace(-half, half, int(math.ceil(2.0 * half / spacing - 1e-9)) + 1)

    if geo_type == newton.GeoType.SPHERE:
        return [((0.0, 0.0, 0.0), float(scale[0]))]
    if geo_type == newton.GeoType.CAPSULE:
        r, h = float(scale[0]), float(scale[1])
        return [((0.0, 0.0, float(z)), r) for z in line(h, min(r, max_spacing))]
    if geo_type == newton.GeoType.CYLINDER:
        r, h = float(scale[0]), float(scale[1])
        if h >= r:  # a long cylinder: spheres of its radius along the axis, flush with the end caps
            return [((0.0, 0.0, float(z)), r) for z in line(h - r, min(r, max_spacing))]
        # a flat one: a ring of spheres of its half height, flush with the rim, and one at the centre
        ring = r - h
        count = 4 * int(math.ceil(2.0 * math.pi * ring / min(h, max_spacing) / 4.0))  # the rim on both axes
        angles = 2.0 * math.pi * np.arange(count) / count
        return [((0.0, 0.0, 0.0), h)] + [((ring * math.cos(a), ring * math.sin(a), 0.0), h) for a in angles]
    if geo_type == newton.GeoType.BOX:
        half = np.asarray(scale[:3], dtype=float)
        r = float(half.min())
        axes = [line(e - r, max_spacing) for e in half]  # base and payload: ground contact is terminal
        return [((float(x), float(y), float(z)), r) for x in axes[0] for y in axes[1] for z in axes[2]]
    raise ValueError(f"no proxy spheres for shape type {newton.GeoType(geo_type).name}")


def block_maxima(cells: np.ndarray, block: int) -> np.ndarray:
    """``[rows / block, cols / block]`` (rounded up) highest cell of each block and its eight
    neighbours: an upper bound for any point within one block's edge of the block."""
    rows, cols = -(-cells.shape[0] // block), -(-cells.shape[1] // block)
    padded = np.full((rows * block, cols * block), NO_CELL, dtype=np.float32)
    padded[: cells.shape[0], : cells.shape[1]] = cells
    coarse = padded.reshape(rows, block, cols, block).max(axis=(1, 3))
    ring = np.pad(coarse, 1, constant_values=NO_CELL)
    return np.max([ring[1 + di: 1 + di + rows, 1 + dj: 1 + dj + cols] for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)


@wp.func
def cell_top(cells: wp.array2d[wp.float32], i: int, j: int) -> float:
    if i < 0 or j < 0 or i >= cells.shape[0] or j >= cells.shape[1]:
        return NO_CELL
    return cells[i, j]


@wp.func
def side_of(v: float, lo: float, hi: float) -> int:
    """-1 below the interval, +1 above it, 0 inside. Half open, [lo, hi): a centre right above
    the line between two equal cells belongs to one of them, which makes one contact, not two."""
    if v < lo:
        return -1
    if v >= hi:
        return 1
    return 0


@wp.func
def emit_contact(
    w: int, shape0: int, terrain_shape: int, center_body: wp.vec3, rotation: wp.quat, r: float,
    q: wp.vec3, out_dir: wp.vec3, shape_margin: wp.array[wp.float32], budget: int,
    world_count: wp.array[wp.int32], contact_max: int, contact_count: wp.array[wp.int32],
    out_shape0: wp.array[wp.int32], out_shape1: wp.array[wp.int32], out_point0: wp.array[wp.vec3],
    out_point1: wp.array[wp.vec3], out_normal: wp.array[wp.vec3], out_offset0: wp.array[wp.vec3],
    out_offset1: wp.array[wp.vec3], out_margin0: wp.array[wp.float32], out_margin1: wp.array[wp.float32],
    overflow: wp.array[wp.int32],
):
    """Append one contact of the sphere (centre ``center_body`` in its body's frame, radius r)
    with terrain point q, ``out_dir`` pointing from the terrain to the centre."""
    slot = wp.atomic_add(world_count, w, 1)
    if slot >= budget:
        overflow[w] = OVERFLOW_BIT
        return
    k = wp.atomic_add(contact_count, 0, 1)
    if k >= contact_max:
        overflow[w] = OVERFLOW_BIT
        return
    # Newton's convention: normal from shape 0 (the robot) to shape 1 (the terrain), points in
    # each body's frame (the terrain is static: world frame), the sphere's radius as thickness.
    n = -out_dir
    out_shape0[k] = shape0
    out_shape1[k] = terrain_shape
    out_point0[k] = center_body
    out_point1[k] = q
    out_normal[k] = n
    out_offset0[k] = wp.quat_rotate_inv(rotation, n * r)
    out_offset1[k] = wp.vec3(0.0, 0.0, 0.0)
    out_margin0[k] = r + shape_margin[shape0]
    out_margin1[k] = shape_margin[terrain_shape]


@wp.kernel(enable_backward=False)
def terrain_contacts_kernel(
    body_q: wp.array[wp.transform],
    proxy_shape: wp.array[wp.int32],  # [P] shape of each proxy sphere in the template world
    proxy_body: wp.array[wp.int32],  # [P] its body in the template world
    proxy_center: wp.array[wp.vec3],  # [P] its centre in the body frame
    proxy_radius: wp.array[wp.float32],
    proxy_exact: wp.array[wp.int32],  # [P] 1 where the sphere is the geom itself
    shapes_per_world: int,
    bodies_per_world: int,
    terrain_shape: int,
    shape_margin: wp.array[wp.float32],
    gap: float,
    proxy_gap: float,
    cells: wp.array2d[wp.float32],  # [rows (y), cols (x)] cell heights
    corner: wp.vec2,  # world (x, y) of cell [0, 0]'s lower corner
    cell_size: float,
    blocks: wp.array2d[wp.float32],  # block_maxima(cells, BLOCK_CELLS)
    budget: int,  # terrain contacts per world
    world_count: wp.array[wp.int32],  # [W] terrain contacts asked for per world this substep
    contact_max: int,
    contact_count: wp.array[wp.int32],
    out_shape0: wp.array[wp.int32],
    out_shape1: wp.array[wp.int32],
    out_point0: wp.array[wp.vec3],
    out_point1: wp.array[wp.vec3],
    out_normal: wp.array[wp.vec3],
    out_offset0: wp.array[wp.vec3],
    out_offset1: wp.array[wp.vec3],
    out_margin0: wp.array[wp.float32],
    out_margin1: wp.array[wp.float32],
    overflow: wp.array[wp.int32],  # [W]
):
    w, p = wp.tid()
    X = body_q[w * bodies_per_world + proxy_body[p]]
    rotation = wp.transform_get_rotation(X)
    c = wp.transform_point(X, proxy_center[p])
    r = proxy_radius[p]
    exact = proxy_exact[p] != 0
    reach = r + wp.where(exact, gap, proxy_gap)
    bi = wp.clamp(int(wp.floor((c[1] - corner[1]) / (cell_size * float(BLOCK_CELLS)))), 0, blocks.shape[0] - 1)
    bj = wp.clamp(int(wp.floor((c[0] - corner[0]) / (cell_size * float(BLOCK_CELLS)))), 0, blocks.shape[1] - 1)
    if c[2] - reach > blocks[bi, bj]:
        return
    i0 = int(wp.floor((c[1] - reach - corner[1]) / cell_size))
    i1 = int(wp.floor((c[1] + reach - corner[1]) / cell_size))
    j0 = int(wp.floor((c[0] - reach - corner[0]) / cell_size))
    j1 = int(wp.floor((c[0] + reach - corner[0]) / cell_size))
    shape0 = w * shapes_per_world + proxy_shape[p]
    best = float(1.0e9)  # a proxy keeps only its deepest contact
    best_q = wp.vec3(0.0, 0.0, 0.0)
    best_dir = wp.vec3(0.0, 0.0, 1.0)
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            top = cell_top(cells, i, j)
            if top == NO_CELL:
                continue
            lo = wp.vec2(corner[0] + float(j) * cell_size, corner[1] + float(i) * cell_size)
            hi = lo + wp.vec2(cell_size, cell_size)
            sx = side_of(c[0], lo[0], hi[0])
            sy = side_of(c[1], lo[1], hi[1])
            q = wp.vec3(wp.clamp(c[0], lo[0], hi[0]), wp.clamp(c[1], lo[1], hi[1]), wp.min(c[2], top))
            out_dir = wp.vec3(0.0, 0.0, 1.0)  # from the terrain toward the centre
            separation = float(0.0)  # of the centre from the surface, negative inside
            if sx == 0 and sy == 0 and c[2] < top:
                # The centre is inside this column: leave through the nearest exposed face.
                separation = c[2] - top
                faces = wp.vec4(hi[0] - c[0], c[0] - lo[0], hi[1] - c[1], c[1] - lo[1])
                for f in range(4):
                    ni = i + wp.where(f == 2, 1, wp.where(f == 3, -1, 0))
                    nj = j + wp.where(f == 0, 1, wp.where(f == 1, -1, 0))
                    if cell_top(cells, ni, nj) < c[2] and -faces[f] > separation:
                        separation = -faces[f]
                        out_dir = wp.vec3(float(nj - j), float(ni - i), 0.0)
                q = c - separation * out_dir
            else:
                # Not an edge of the union when a neighbouring column across the clamped
                # side(s) holds the point too: that column's contact is at least as close.
                if sx != 0 and cell_top(cells, i, j + sx) >= q[2]:
                    continue
                if sy != 0 and cell_top(cells, i + sy, j) >= q[2]:
                    continue
                if sx != 0 and sy != 0 and cell_top(cells, i + sy, j + sx) >= q[2]:
                    continue
                delta = c - q
                separation = wp.length(delta)
                if separation > reach or separation == 0.0:
                    continue
                out_dir = delta / separation
            if exact:
                emit_contact(w, shape0, terrain_shape, proxy_center[p], rotation, r, q, out_dir, shape_margin, budget,
                             world_count, contact_max, contact_count, out_shape0, out_shape1, out_point0, out_point1,
                             out_normal, out_offset0, out_offset1, out_margin0, out_margin1, overflow)
            elif separation < best:
                best = separation
                best_q = q
                best_dir = out_dir
    if best < 1.0e9:
        emit_contact(w, shape0, terrain_shape, proxy_center[p], rotation, r, best_q, best_dir, shape_margin, budget,
                     world_count, contact_max, contact_count, out_shape0, out_shape1, out_point0, out_point1,
                     out_normal, out_offset0, out_offset1, out_margin0, out_margin1, overflow)


@wp.kernel(enable_backward=False)
def clear_world_counts_kernel(world_count: wp.array[wp.int32], overflow: wp.array[wp.int32]):
    w = wp.tid()
    world_count[w] = 0
    overflow[w] = 0


class CellTerrainCollider:
    """All contacts of W worlds on cell terrain, in one ``newton.Contacts`` buffer for
    ``SolverMuJoCo(use_mujoco_contacts=False)``: :meth:`collide` once per substep, then pass
    :attr:`contacts` to ``solver.step``. :attr:`overflow` ``[W]`` holds :data:`OVERFLOW_BIT` for
    a world whose terrain contacts exceeded ``contacts_per_world`` in the last :meth:`collide`."""

    def __init__(self, model: newton.Model, grid: TerrainGrid, contact_max: int, contacts_per_world: int,
                 max_spacing: float):
        device = model.device
        W = model.world_count
        bodies = model.shape_body.numpy()
        terrain, moving = np.flatnonzero(bodies < 0), np.flatnonzero(bodies >= 0)
        if terrain.size != 1:
            raise ValueError(f"cell terrain needs exactly one static (terrain) shape, the model has {terrain.size}")
        shapes_per_world = moving.size // W
        if moving.size % W or not np.array_equal(moving, np.arange(moving.size)):
            raise ValueError("cell terrain needs the worlds' shapes first, world by world, and the terrain after them")
        collides = (model.shape_flags.numpy() & int(newton.ShapeFlags.COLLIDE_SHAPES)) != 0
        types, scales = model.shape_type.numpy(), model.shape_scale.numpy()
        xforms = model.shape_transform.numpy()
        shape, body, center, radius, exact = [], [], [], [], []
        for s in range(shapes_per_world):
            if not collides[s]:
                continue
            X = wp.transform(wp.vec3(*xforms[s][:3]), wp.quat(*xforms[s][3:]))
            for local, rad in proxy_spheres(int(types[s]), scales[s], max_spacing):
                shape.append(s)
                body.append(bodies[s])
                center.append(list(wp.transform_point(X, wp.vec3(*local))))
                radius.append(rad)
                exact.append(int(types[s]) == newton.GeoType.SPHERE)
        i32 = lambda v: wp.array(np.asarray(v, dtype=np.int32), dtype=wp.int32, device=device)  # noqa: E731
        self.proxy_shape, self.proxy_body, self.proxy_exact = i32(shape), i32(body), i32(exact)
        self.proxy_center = wp.array(np.asarray(center, dtype=np.float32), dtype=wp.vec3, device=device)
        self.proxy_radius = wp.array(np.asarray(radius, dtype=np.float32), dtype=wp.float32, device=device)
        self.num_worlds, self.shapes_per_world = W, shapes_per_world
        self.bodies_per_world = model.body_count // W
        self.terrain_shape = int(terrain[0])
        gaps = model.shape_gap.numpy()
        self.gap = float(gaps[: shapes_per_world].max() + gaps[self.terrain_shape])  # the pair's gaps add up
        cells, corner, self.cell_size = grid.cells()
        self.cells = wp.array(cells, dtype=wp.float32, device=device)
        self.blocks = wp.array(block_maxima(cells, int(BLOCK_CELLS)), dtype=wp.float32, device=device)
        self.corner = wp.vec2(*corner)
        self.budget = int(contacts_per_world)
        self.model = model
        # Everything but the terrain goes through Newton's pipeline: its pairs minus the terrain's.
        pairs = model.shape_contact_pairs.numpy()
        pairs = pairs[~np.any(pairs == self.terrain_shape, axis=1)]
        self.pipeline = newton.CollisionPipeline(
            model, broad_phase="explicit", rigid_contact_max=int(contact_max),
            shape_pairs_filtered=wp.array(pairs.astype(np.int32), dtype=wp.vec2i, device=device))
        self.contacts = self.pipeline.contacts()
        self.world_count = wp.zeros(W, dtype=wp.int32, device=device)
        self.overflow = wp.zeros(W, dtype=wp.int32, device=device)

    @property
    def proxies_per_world(self) -> int:
        return self.proxy_shape.shape[0]

    def collide(self, state: newton.State) -> newton.Contacts:
        """Fill :attr:`contacts` for ``state`` (no host synchronisation)."""
        c, dev = self.contacts, self.model.device
        self.pipeline.collide(state, c)  # clears the buffer and bumps its generation
        wp.launch(clear_world_counts_kernel, dim=self.num_worlds, outputs=[self.world_count, self.overflow], device=dev)
        wp.launch(terrain_contacts_kernel, dim=(self.num_worlds, self.proxies_per_world), inputs=[
            state.body_q, self.proxy_shape, self.proxy_body, self.proxy_center, self.proxy_radius, self.proxy_exact,
            self.shapes_per_world, self.bodies_per_world, self.terrain_shape, self.model.shape_margin, self.gap,
            min(self.gap, PROXY_GAP),
            self.cells, self.corner, self.cell_size, self.blocks, self.budget, self.world_count,
            c.rigid_contact_max, c.rigid_contact_count,
        ], outputs=[
            c.rigid_contact_shape0, c.rigid_contact_shape1, c.rigid_contact_point0, c.rigid_contact_point1,
            c.rigid_contact_normal, c.rigid_contact_offset0, c.rigid_contact_offset1, c.rigid_contact_margin0,
            c.rigid_contact_margin1, self.overflow,
        ], device=dev)
        return c
