"""Warp set-up, done once by whoever builds a simulation (importing a module does nothing).

:func:`init` initialises Warp quietly: Warp otherwise prints a line for every kernel
module it loads (hundreds per simulation). ``NEWTONCARRY_VERBOSE=1`` keeps Warp's own
log level. Kernels are built without their adjoints (no gradients are taken through the
simulation). On a Warp build without a CPU compiler, it also gives
Newton a numpy version of the one CPU kernel step it needs (graph colouring groups).
"""

from __future__ import annotations

import functools
import os

import numpy as np
import warp as wp


def group_colors_numpy(node_colors, color_count, return_wp_array=False, device="cpu"):
    """numpy twin of ``wp.utils.graph_coloring_get_groups`` (node ids of each colour, ascending)."""
    colors = node_colors.numpy()
    groups = tuple(np.flatnonzero(colors == k).astype(np.int32) for k in range(color_count))
    if return_wp_array:
        return tuple(wp.array(g, dtype=wp.int32, device=device) for g in groups)
    return groups


@functools.cache
def init() -> None:
    """Initialise Warp for the project (idempotent): quiet unless ``NEWTONCARRY_VERBOSE=1``."""
    if os.environ.get("NEWTONCARRY_VERBOSE") != "1":
        # Warp 1.19 has no ``config.quiet``; its module-load lines are INFO messages.
        wp.config.log_level = wp.LOG_WARNING
    # Nothing here differentiates through Warp: without adjoint code every kernel module
    # compiles about a quarter faster (a fresh kernel cache: 127 s instead of 164 s on the CPU).
    wp.config.enable_backward = False
    if os.environ.get("NEWTONCARRY_VERBOSE") == "1":
        wp.init()
    else:
        _init_without_cuda_warning()
    if not wp.is_cpu_available():
        # SolverMuJoCo's collision colouring groups its colours with two tiny CPU kernels.
        wp.utils.graph_coloring_get_groups = group_colors_numpy


CUDA_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"


def _init_without_cuda_warning() -> None:
    """``wp.init()`` without its warning that a CPU machine has no CUDA driver (printed on the C
    side, so caught at file descriptor 2); anything else it prints goes through."""
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        for line in caught.read().decode(errors="replace").splitlines():
            if CUDA_DRIVER_WARNING not in line:
                print(line, file=sys.stderr)
