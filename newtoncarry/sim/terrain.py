"""Terrain grid in the style of Rudin et al. (legged_gym): rows are difficulty levels,
columns are terrain types, one square tile each. The grid is one height array shared by
all worlds; a world stands on one tile, chosen by the terrain curriculum.

Tile types, with difficulty d = level / (levels - 1) in [0, 1]:

- ``flat``: height 0.
- ``rough``: 10 cm cells with heights ~ U[-h, h], h = d * rough_max_height (0.1 m).
- ``stairs_up`` / ``stairs_down``: square "pyramid" stairs around the tile centre with
  step height d * stair_max_height (7 cm) and ``stair_tread`` depth; going out of the
  centre climbs (up) or descends (down).

Every tile has a flat spawn pad at height 0 around its centre, large enough for a
six-robot team at any yaw, so that a reset never drops a team onto cells.

Collision: all-flat grids use a ground plane (cheapest). Anything else is a single
``newton.Heightfield`` sampled ``samples_per_cell`` times per 10 cm cell; it is the terrain's
geom in the model, and its contacts come from ``terrain_collider.py`` (``sim.contacts.terrain_collider
= "cells"``: the cells as boxes, from :meth:`TerrainGrid.cells`) or from MuJoCo Warp's
heightfield collider (``"mujoco"``, unsound in 3.17: ``docs/terrain-contacts.md``).
The same sample array serves the height scan (``heightscan.py``): scans are exact
wherever the surface is flat between samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from newtoncarry.config import TERRAIN_CHOICES, TERRAIN_COLUMNS, TerrainConfig

SPAWN_PAD = 4.4
"""Edge of the flat pad at each tile centre [m]: a 6-robot team spans about 3.7 x 1.7 m."""


@dataclass(frozen=True)
class TerrainGrid:
    heights: np.ndarray
    """``[ny, nx]`` sample heights [m]; row index = y, column index = x."""
    spacing: float
    """Distance between samples [m]."""
    origin: tuple[float, float]
    """World (x, y) of sample ``[0, 0]``."""
    tile_centers: np.ndarray
    """``[levels, columns, 2]`` world (x, y) of each tile's centre."""
    columns: tuple[str, ...]
    """Tile type of each column."""
    is_flat: bool
    """True when every sample is 0 (a ground plane is used)."""
    tile_samples: int
    """Samples along one tile edge."""
    border_samples: int
    """Samples in the flat border on each side."""
    samples_per_cell: int = 1
    """Samples along one cell edge: heights are constant on blocks of this many samples a side."""

    @property
    def num_levels(self) -> int:
        return self.tile_centers.shape[0]

    @property
    def extent(self) -> tuple[float, float]:
        ny, nx = self.heights.shape
        return (nx - 1) * self.spacing, (ny - 1) * self.spacing

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height at world points (numpy; the device version is the height scan); points
        off the grid take its edge's height."""
        # float64: in float32 the clip's bound rounds up to the last sample, one past the last cell
        fx = np.clip((np.asarray(x, np.float64) - self.origin[0]) / self.spacing, 0.0, self.heights.shape[1] - 1.000001)
        fy = np.clip((np.asarray(y, np.float64) - self.origin[1]) / self.spacing, 0.0, self.heights.shape[0] - 1.000001)
        i, j = np.floor(fy).astype(int), np.floor(fx).astype(int)
        ty, tx = fy - i, fx - j
        h = self.heights
        return ((1 - ty) * ((1 - tx) * h[i, j] + tx * h[i, j + 1]) + ty * ((1 - tx) * h[i + 1, j] + tx * h[i + 1, j + 1]))

    def cells(self) -> tuple[np.ndarray, tuple[float, float], float]:
        """The terrain as cells: ``([rows, cols] cell heights [m], world (x, y) of cell [0, 0]'s
        lower corner, cell edge [m])``. Samples sit at cell-centred offsets, so a cell's edge
        lies half a sample spacing before its first sample."""
        k = self.samples_per_cell
        ny, nx = self.heights.shape
        if ny % k or nx % k:
            raise ValueError(f"a {ny} x {nx} sample grid does not hold whole cells of {k} x {k} samples")
        blocks = self.heights.reshape(ny // k, k, nx // k, k)
        cells = blocks[:, 0, :, 0]
        if not np.all(blocks == cells[:, None, :, None]):
            raise ValueError("terrain heights are not constant on cells")
        corner = (self.origin[0] - self.spacing / 2, self.origin[1] - self.spacing / 2)
        return np.ascontiguousarray(cells, dtype=np.float32), corner, self.spacing * k

    def inner_bounds(self, margin: float) -> np.ndarray:
        """``[[x_lo, y_lo], [x_hi, y_hi]]`` [m]: the grid's xy extent shrunk by ``margin`` on each side."""
        lo = np.asarray(self.origin, dtype=np.float64)
        return np.stack([lo + margin, lo + np.asarray(self.extent) - margin])

    def tile_slice(self, level: int, column: int) -> tuple[slice, slice]:
        """Sample index ranges (rows, cols) of one tile."""
        i0 = self.border_samples + level * self.tile_samples
        j0 = self.border_samples + column * self.tile_samples
        return slice(i0, i0 + self.tile_samples), slice(j0, j0 + self.tile_samples)


def difficulty(level: int, num_levels: int) -> float:
    return level / max(num_levels - 1, 1)


def _cell_coords(cfg: TerrainConfig) -> np.ndarray:
    """Sample offsets from the tile centre along one axis [m]."""
    n = int(round(cfg.tile_size / cfg.cell_size)) * cfg.samples_per_cell
    return (np.arange(n) + 0.5) * (cfg.cell_size / cfg.samples_per_cell) - cfg.tile_size / 2


def flat_tile(cfg: TerrainConfig, d: float, rng: np.random.Generator) -> np.ndarray:
    n = _cell_coords(cfg).size
    return np.zeros((n, n), dtype=np.float32)


def rough_tile(cfg: TerrainConfig, d: float, rng: np.random.Generator) -> np.ndarray:
    """10 cm cells, heights ~ U[-h, h]; each cell repeated samples_per_cell^2 times."""
    cells = int(round(cfg.tile_size / cfg.cell_size))
    h = d * cfg.rough_max_height
    heights = rng.uniform(-h, h, size=(cells, cells)).astype(np.float32)
    k = cfg.samples_per_cell
    tile = np.repeat(np.repeat(heights, k, axis=0), k, axis=1)
    return _with_pad(cfg, tile)


def stairs_tile(cfg: TerrainConfig, d: float, up: bool) -> np.ndarray:
    """Square pyramid stairs: step k (counted out of the spawn pad) stands k*rise high."""
    c = _cell_coords(cfg)
    dist = np.maximum(np.abs(c)[None, :], np.abs(c)[:, None])
    step = np.maximum(np.floor((dist - SPAWN_PAD / 2) / cfg.stair_tread) + 1.0, 0.0)
    rise = d * cfg.stair_max_height
    return (step * rise * (1.0 if up else -1.0)).astype(np.float32)


def _with_pad(cfg: TerrainConfig, tile: np.ndarray) -> np.ndarray:
    c = _cell_coords(cfg)
    inside = (np.abs(c)[None, :] < SPAWN_PAD / 2) & (np.abs(c)[:, None] < SPAWN_PAD / 2)
    return np.where(inside, 0.0, tile).astype(np.float32)


def make_tile(cfg: TerrainConfig, kind: str, d: float, rng: np.random.Generator) -> np.ndarray:
    if kind == "flat":
        return flat_tile(cfg, d, rng)
    if kind == "rough":
        return rough_tile(cfg, d, rng)
    if kind in ("stairs_up", "stairs_down"):
        return stairs_tile(cfg, d, up=kind == "stairs_up")
    raise ValueError(f"unknown tile type {kind!r}")


def build_terrain(cfg: TerrainConfig) -> TerrainGrid:
    """The whole grid: tiles side by side (levels along y, types along x) in a flat border."""
    if cfg.kind not in TERRAIN_COLUMNS:
        raise ValueError(f"unknown terrain {cfg.kind!r}; choose one of {TERRAIN_CHOICES}")
    if cfg.tile_size < SPAWN_PAD + 2 * cfg.stair_tread:
        raise ValueError(f"tile_size must be at least {SPAWN_PAD + 2 * cfg.stair_tread} m, got {cfg.tile_size}")
    columns = TERRAIN_COLUMNS[cfg.kind]
    rng = np.random.default_rng(cfg.seed)
    spacing = cfg.cell_size / cfg.samples_per_cell
    n_tile = _cell_coords(cfg).size
    border = int(round(cfg.flat_border / spacing))
    ny = cfg.num_levels * n_tile + 2 * border
    nx = len(columns) * n_tile + 2 * border
    heights = np.zeros((ny, nx), dtype=np.float32)
    for level in range(cfg.num_levels):
        for col, kind in enumerate(columns):
            tile = make_tile(cfg, kind, difficulty(level, cfg.num_levels), rng)
            i0, j0 = border + level * n_tile, border + col * n_tile
            heights[i0:i0 + n_tile, j0:j0 + n_tile] = tile
    # Centre the grid on the world origin; samples sit at cell-centred offsets.
    origin = (-(nx - 1) * spacing / 2, -(ny - 1) * spacing / 2)
    centers = np.zeros((cfg.num_levels, len(columns), 2))
    for level in range(cfg.num_levels):
        for col in range(len(columns)):
            centers[level, col] = (
                origin[0] + (border + col * n_tile + (n_tile - 1) / 2) * spacing,
                origin[1] + (border + level * n_tile + (n_tile - 1) / 2) * spacing,
            )
    return TerrainGrid(heights=heights, spacing=spacing, origin=origin, tile_centers=centers, columns=columns,
                       is_flat=not np.any(heights), tile_samples=n_tile, border_samples=border,
                       samples_per_cell=cfg.samples_per_cell)
