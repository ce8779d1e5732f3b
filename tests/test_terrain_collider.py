"""The cell terrain collider (``newtoncarry/sim/terrain_collider.py``): sphere contacts against
hand-made cell grids, the proxy spheres, the config switch, and a standing team on a flat
heightfield against the ground plane."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import newton
import newtoncarry.sim.warp_setup as warp_setup
from newtoncarry.config import ContactConfig, ModelConfig, SimConfig, TeamConfig, TerrainConfig, validate_model_config
from newtoncarry.sim.terrain import TerrainGrid
from newtoncarry.sim.terrain_collider import CellTerrainCollider, block_maxima, proxy_spheres


@pytest.fixture(autouse=True, scope="module")
def warp_as_the_simulator_sets_it_up():
    """Kernels built as a ``TeamSim`` builds them (the same cached modules)."""
    warp_setup.init()


CELL = 0.1
RADIUS = 0.03
GAP = 0.01


def cell_grid(cells, samples_per_cell: int = 2) -> TerrainGrid:
    """A grid of the given cell heights whose cell [0, 0] starts at the world origin."""
    k = samples_per_cell
    heights = np.repeat(np.repeat(np.asarray(cells, dtype=np.float32), k, 0), k, 1)
    spacing = CELL / k
    return TerrainGrid(heights=heights, spacing=spacing, origin=(spacing / 2, spacing / 2),
                       tile_centers=np.zeros((1, 1, 2)), columns=("rough",), is_flat=False,
                       tile_samples=heights.shape[0], border_samples=0, samples_per_cell=k)


def sphere_contacts(cells, center, worlds: int = 1, capsule_half_height: float | None = None):
    """``[(normal robot -> terrain, terrain point, separation [m]), ...]`` of one sphere of
    ``RADIUS`` at ``center`` (in every world) against the cells; with ``capsule_half_height``
    a capsule of that radius lying along x instead."""
    grid = cell_grid(cells)
    world = newton.ModelBuilder()
    body = world.add_body(xform=wp.transform(wp.vec3(*center), wp.quat_identity()), mass=1.0)
    shape_cfg = newton.ModelBuilder.ShapeConfig(gap=GAP, density=0.0)
    if capsule_half_height is None:
        world.add_shape_sphere(body, radius=RADIUS, cfg=shape_cfg)
    else:
        along_x = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), np.pi / 2)
        world.add_shape_capsule(body, xform=wp.transform(wp.vec3(0.0, 0.0, 0.0), along_x), radius=RADIUS,
                                half_height=capsule_half_height, cfg=shape_cfg)
    scene = newton.ModelBuilder()
    scene.replicate(world, worlds)
    ny, nx = grid.heights.shape
    hx, hy = (nx - 1) * grid.spacing / 2, (ny - 1) * grid.spacing / 2
    hf = newton.Heightfield(data=grid.heights, nrow=ny, ncol=nx, hx=hx, hy=hy, min_z=float(grid.heights.min()),
                            max_z=float(grid.heights.max()) + 1e-3)
    scene.add_shape_heightfield(xform=wp.transform(wp.vec3(grid.origin[0] + hx, grid.origin[1] + hy, 0.0),
                                                   wp.quat_identity()),
                                heightfield=hf, cfg=newton.ModelBuilder.ShapeConfig(gap=0.0))
    model = scene.finalize(device="cpu")
    collider = CellTerrainCollider(model, grid, contact_max=64, contacts_per_world=16, max_spacing=CELL)
    c = collider.collide(model.state())
    n = int(c.rigid_contact_count.numpy()[0])
    normal, point, margin = c.rigid_contact_normal.numpy()[:n], c.rigid_contact_point1.numpy()[:n], c.rigid_contact_margin0.numpy()[:n]
    centers = np.asarray(center) + c.rigid_contact_point0.numpy()[:n]  # the body is not rotated
    shape0 = c.rigid_contact_shape0.numpy()[:n]
    assert np.all(c.rigid_contact_shape1.numpy()[:n] == collider.terrain_shape)
    assert sorted(shape0 // collider.shapes_per_world) == sorted(list(range(worlds)) * (n // worlds))
    return [(normal[i], point[i], float(normal[i] @ (point[i] - centers[i]) - margin[i])) for i in range(n)]


FLAT = np.zeros((5, 5))


@pytest.mark.parametrize("xy", [(0.25, 0.25), (0.2, 0.25), (0.2, 0.2), (0.2999, 0.2001)])
def test_sphere_on_a_flat_patch_gets_one_vertical_contact_at_its_depth(xy):
    # inside a cell, on a cell edge, on a corner, near one: always one contact, as on a plane
    (normal, point, separation), = sphere_contacts(FLAT, (*xy, RADIUS - 0.004))
    np.testing.assert_allclose(normal, [0.0, 0.0, -1.0], atol=1e-6)
    assert separation == pytest.approx(-0.004, abs=1e-6)
    np.testing.assert_allclose(point, [*xy, 0.0], atol=1e-6)


def test_sphere_on_a_raised_cell_top_gets_the_depth_of_that_top():
    cells = FLAT.copy()
    cells[2, 2] = 0.05
    (normal, _, separation), = sphere_contacts(cells, (0.25, 0.25, 0.05 + RADIUS - 0.002))
    np.testing.assert_allclose(normal, [0.0, 0.0, -1.0], atol=1e-6)
    assert separation == pytest.approx(-0.002, abs=1e-6)


def test_sphere_against_a_taller_neighbour_gets_a_horizontal_contact_on_its_side():
    cells = FLAT.copy()
    cells[:, 3:] = 0.07  # a 7 cm step up at x = 0.3
    contacts = sphere_contacts(cells, (0.3 - RADIUS + 0.01, 0.25, RADIUS))
    normals = np.array([c[0] for c in contacts])
    side = np.flatnonzero(np.abs(normals[:, 0]) > 0.99)
    assert len(contacts) == 2 and len(side) == 1
    normal, point, separation = contacts[side[0]]
    np.testing.assert_allclose(normal, [1.0, 0.0, 0.0], atol=1e-6)  # from the sphere into the riser
    assert separation == pytest.approx(-0.01, abs=1e-6)
    assert point[0] == pytest.approx(0.3) and 0.0 < point[2] < 0.07


def test_sphere_over_a_step_edge_gets_the_edge_normal():
    cells = FLAT.copy()
    cells[:, 3:] = 0.07
    # centre beyond the top edge of the step, over the lower tread, closer to the edge than r
    (normal, point, separation), = sphere_contacts(cells, (0.29, 0.25, 0.08))
    np.testing.assert_allclose(point, [0.3, 0.25, 0.07], atol=1e-6)
    expected = np.array([0.01, 0.0, -0.01]) / np.hypot(0.01, 0.01)
    np.testing.assert_allclose(normal, expected, atol=1e-5)
    assert separation == pytest.approx(np.hypot(0.01, 0.01) - RADIUS, abs=1e-6)


def test_centre_inside_a_column_leaves_through_the_nearest_exposed_face():
    cells = FLAT.copy()
    cells[2, 2] = 0.2  # a tall pillar
    # 1 cm inside its -x side, 10 cm below its top: out sideways, not up
    (normal, _, separation), = sphere_contacts(cells, (0.21, 0.25, 0.1))
    np.testing.assert_allclose(normal, [1.0, 0.0, 0.0], atol=1e-6)
    assert separation == pytest.approx(-0.01 - RADIUS, abs=1e-6)


def test_far_above_the_cells_and_outside_the_grid_there_are_no_contacts():
    assert sphere_contacts(FLAT, (0.25, 0.25, RADIUS + GAP + 0.01)) == []
    assert sphere_contacts(FLAT, (-0.2, 0.25, 0.0)) == []


def test_a_capsule_lying_on_cells_gets_one_contact_per_proxy_sphere_on_the_highest_cells():
    cells = FLAT.copy()
    cells[:, 2] = 0.02  # a raised row across the capsule's middle
    contacts = sphere_contacts(cells, (0.25, 0.25, 0.02 + RADIUS - 0.003), capsule_half_height=0.15)
    spheres = proxy_spheres(int(newton.GeoType.CAPSULE), (RADIUS, 0.15, 0.0), CELL)
    assert 0 < len(contacts) <= len(spheres)
    deepest = min(c[2] for c in contacts)
    assert deepest == pytest.approx(-0.003, abs=1e-5)  # resting on the raised row, not on the floor
    assert all(c[2] > -0.02 for c in contacts)


def test_every_world_gets_its_own_contacts():
    assert len(sphere_contacts(FLAT, (0.25, 0.25, 0.02), worlds=3)) == 3


def test_block_maxima_bound_every_cell_within_a_block():
    rng = np.random.default_rng(0)
    cells = rng.uniform(-1, 1, size=(37, 21)).astype(np.float32)
    blocks = block_maxima(cells, 8)
    for i in range(37):
        for j in range(21):
            for di in range(-8, 9):
                for dj in range(-8, 9):
                    bi, bj = (i + di) // 8, (j + dj) // 8
                    if 0 <= bi < blocks.shape[0] and 0 <= bj < blocks.shape[1]:
                        assert blocks[bi, bj] >= cells[i, j]


@pytest.mark.parametrize("geo_type, scale, extent", [
    (newton.GeoType.BOX, (0.29, 0.07, 0.09), (0.29, 0.07, 0.09)),
    (newton.GeoType.CAPSULE, (0.04, 0.11, 0.0), (0.04, 0.04, 0.15)),
    (newton.GeoType.CYLINDER, (0.0175, 0.14, 0.0), (0.0175, 0.0175, 0.14)),
    (newton.GeoType.CYLINDER, (0.06, 0.02, 0.0), (0.06, 0.06, 0.02)),
])
def test_proxy_spheres_stay_inside_their_geom_and_reach_its_extent(geo_type, scale, extent):
    spheres = proxy_spheres(int(geo_type), scale, CELL)
    centers = np.array([c for c, _ in spheres])
    radii = np.array([r for _, r in spheres])
    reach = np.abs(centers) + radii[:, None]
    assert np.all(reach <= np.array(extent) + 1e-9)
    np.testing.assert_allclose(reach.max(axis=0), extent, atol=1e-9)  # the lowest face is covered
    # neighbours no farther apart than the larger of their radius and the cell
    if len(centers) > 1:
        gaps = np.linalg.norm(centers[:, None] - centers[None], axis=-1) + np.eye(len(centers)) * 1e9
        assert gaps.min(axis=1).max() <= max(radii.max(), CELL) + 1e-9


def test_a_bad_terrain_collider_is_one_clear_error():
    with pytest.raises(ValueError, match=r"^sim.contacts.terrain_collider must be one of \('mujoco', 'cells'\), got 'gjk'$"):
        validate_model_config(ModelConfig(sim=SimConfig(contacts=ContactConfig(terrain_collider="gjk"))))


def test_a_standing_team_holds_the_same_height_on_flat_cells_as_on_the_plane():
    from newtoncarry.sim.simulator import TeamSim

    def stand(kind: str):
        cfg = ModelConfig(team=TeamConfig(num_robots=2), num_worlds=2,
                          terrain=TerrainConfig(kind=kind, num_levels=1 if kind == "flat" else 2, tile_size=6.0),
                          sim=SimConfig(settle_time=0.5))
        sim = TeamSim(cfg)
        center = sim.terrain.tile_centers[0, 0]  # level 0: rough cells at height 0
        sim.reset_worlds([0, 1], spawn=np.tile([center[0], center[1], 0.0, 0.0], (2, 1)), payload_mass=[8.0, 22.0])
        overflow = 0
        for _ in range(50):
            sim.step()
            overflow |= int(np.bitwise_or.reduce(sim.numpy_readout()["overflow"]))
        return sim, sim.numpy_readout(), overflow

    cells, on_cells, cells_overflow = stand("rough")
    plane, on_plane, _ = stand("flat")
    assert cells.solver.mjw_model.opt.run_collision_detection is False  # MuJoCo's heightfield collider is off
    # so the terrain's geom is a 2 x 2 stand-in: Newton meshes no 6.9 M-sample grid that nothing reads
    assert [m.points.shape[0] for m in cells.model.heightfield_meshes] == [8]
    np.testing.assert_allclose(on_cells["base_pose"][..., 2], on_plane["base_pose"][..., 2], atol=0.003)
    np.testing.assert_allclose(on_cells["payload_pose"][:, 2], on_plane["payload_pose"][:, 2], atol=0.003)
    # the contacts keep MuJoCo geom ids: the read-out finds the feet carrying the team, nothing else
    np.testing.assert_allclose(on_cells["foot_force"].sum(axis=(1, 2)), on_plane["foot_force"].sum(axis=(1, 2)), rtol=0.05)
    assert on_cells["base_contact"].max() == 0.0 and on_cells["leg_contact"].max() == 0.0
    assert on_cells["hinge_error"].max() < 0.005
    assert cells_overflow & 0b111111 == 0  # no dropped contacts or constraint rows


def test_mujocos_heightfield_collider_gets_every_terrain_sample():
    from newtoncarry.sim.builder import build_scene

    cfg = ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1,
                      terrain=TerrainConfig(kind="rough", num_levels=2, tile_size=6.0),
                      sim=SimConfig(contacts=ContactConfig(terrain_collider="mujoco")))
    scene = build_scene(cfg)
    ny, nx = scene.terrain.heights.shape
    assert tuple(scene.solver.mj_model.hfield_nrow) == (ny,) and tuple(scene.solver.mj_model.hfield_ncol) == (nx,)
