"""Peak device memory of this process: JAX's allocator and Warp's memory pool.

The two allocate separately on one GPU (the policy and PPO in JAX, the simulator in Warp), so a
run's footprint is their sum. CPU backends report nothing, and the result is then empty.
"""

from __future__ import annotations

import sys


def peak_memory() -> dict:
    """``{"jax_peak_bytes": ..., "warp_peak_bytes": ...}``, each only where its backend reports it."""
    import jax

    out = {}
    try:
        stats = jax.devices()[0].memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            out["jax_peak_bytes"] = int(stats["peak_bytes_in_use"])
    except Exception:  # noqa: BLE001 - CPU backends may not report memory
        pass
    wp = sys.modules.get("warp")  # a process that never imported Warp has no simulator memory
    try:
        dev = wp.get_cuda_device() if wp is not None and wp.is_cuda_available() else None
        if dev is not None and wp.is_mempool_enabled(dev):
            out["warp_peak_bytes"] = int(wp.get_mempool_used_mem_high(dev))
    except Exception:  # noqa: BLE001
        pass
    return out


def peak_memory_gb() -> float | None:
    """The sum of :func:`peak_memory` in GB (None where neither backend reports memory)."""
    peaks = peak_memory()
    return sum(peaks.values()) / 1e9 if peaks else None
