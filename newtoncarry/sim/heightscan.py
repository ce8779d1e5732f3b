"""Per-robot height scan: a 24 x 12 grid at 10 cm around each base, aligned with the
robot's yaw, giving terrain height minus base height.

Computed on the device by bilinear lookup in the terrain's known sample array (no ray
casts, which ``newton.intersect_ray`` makes several times slower). Points: x_k = (k - 11.5) * 0.1 forward, y_l = (l - 5.5) * 0.1
left of the base, rotated by the base yaw only (roll and pitch ignored, as legged_gym).
The output is ``[W, N, 24, 12]`` (x index, then y index).
"""

from __future__ import annotations

import numpy as np
import warp as wp

SCAN_X = 24
SCAN_Y = 12
SCAN_RESOLUTION = 0.1


@wp.func
def bilinear_height(heights: wp.array2d[wp.float32], origin: wp.vec2, spacing: float, x: float, y: float) -> float:
    nrow = heights.shape[0]
    ncol = heights.shape[1]
    fx = wp.clamp((x - origin[0]) / spacing, 0.0, float(ncol - 1) - 1.0e-4)
    fy = wp.clamp((y - origin[1]) / spacing, 0.0, float(nrow - 1) - 1.0e-4)
    j = int(fx)
    i = int(fy)
    tx = fx - float(j)
    ty = fy - float(i)
    low = (1.0 - tx) * heights[i, j] + tx * heights[i, j + 1]
    high = (1.0 - tx) * heights[i + 1, j] + tx * heights[i + 1, j + 1]
    return (1.0 - ty) * low + ty * high


@wp.kernel
def height_scan_kernel(
    base_pose: wp.array3d[wp.float32],  # [W, N, 7] pos + quat (x, y, z, w)
    heights: wp.array2d[wp.float32],
    origin: wp.vec2,
    spacing: float,
    resolution: float,
    out: wp.array4d[wp.float32],  # [W, N, SCAN_X, SCAN_Y]
):
    w, r, k = wp.tid()
    ix = k / out.shape[3]
    iy = k - ix * out.shape[3]
    p = wp.vec3(base_pose[w, r, 0], base_pose[w, r, 1], base_pose[w, r, 2])
    q = wp.quat(base_pose[w, r, 3], base_pose[w, r, 4], base_pose[w, r, 5], base_pose[w, r, 6])
    fwd = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    yaw = wp.atan2(fwd[1], fwd[0])
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    lx = (float(ix) - 0.5 * float(out.shape[2] - 1)) * resolution
    ly = (float(iy) - 0.5 * float(out.shape[3] - 1)) * resolution
    x = p[0] + c * lx - s * ly
    y = p[1] + s * lx + c * ly
    out[w, r, ix, iy] = bilinear_height(heights, origin, spacing, x, y) - p[2]


def scan_points_local() -> np.ndarray:
    """``[SCAN_X, SCAN_Y, 2]`` scan points in the base's yaw frame [m] (for plots)."""
    ix, iy = np.meshgrid(np.arange(SCAN_X), np.arange(SCAN_Y), indexing="ij")
    return np.stack([(ix - (SCAN_X - 1) / 2) * SCAN_RESOLUTION, (iy - (SCAN_Y - 1) / 2) * SCAN_RESOLUTION], -1)


class HeightScanner:
    """Holds the terrain sample array on the device and fills scans from base poses."""

    def __init__(self, heights: np.ndarray, origin: tuple[float, float], spacing: float, device=None):
        self.heights = wp.array(np.ascontiguousarray(heights, dtype=np.float32), dtype=wp.float32, device=device)
        self.origin = wp.vec2(*origin)
        self.spacing = float(spacing)

    def scan(self, base_pose: wp.array, out: wp.array) -> None:
        W, N = base_pose.shape[0], base_pose.shape[1]
        wp.launch(height_scan_kernel, dim=(W, N, out.shape[2] * out.shape[3]),
                  inputs=[base_pose, self.heights, self.origin, self.spacing, SCAN_RESOLUTION], outputs=[out],
                  device=self.heights.device)
