"""A Warp allocator that keeps a repeated body's scratch memory, so XLA can capture the body.

MuJoCo Warp allocates its scratch (collision and solver contexts: 228 arrays a control
step at N = 2) afresh inside every step and frees it again. Under a graph capture each of
those becomes a CUDA memory node, and CUDA will not nest a graph with memory nodes as a
child graph of XLA's command buffer: ``CUDA_ERROR_NOT_SUPPORTED`` when JAX captures the
team step (``docs/results/graph_capture_gpu_h200_n2_w256_no_arena.json``, every ``jax`` variant).

The step asks for the same sizes in the same order every time, so a free list keyed by
size, filled by one uncaptured call, serves every later call with blocks that already
exist: nothing is allocated or freed while XLA records. The blocks are freed when the
arena is :meth:`release`-d. The price is memory: one step's scratch stays resident (it
would sit in the CUDA memory pool anyway).

Warp takes custom allocators on CUDA devices only; the free-list logic itself is
device-agnostic and tested on CPU with a stand-in base allocator.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict

import warp as wp


class ScratchArena:
    """Free list over a base Warp allocator: ``deallocate`` keeps the block, ``allocate``
    hands back a kept block of the same size before it asks the base allocator."""

    deallocate_requires_context_guard = True

    def __init__(self, base, is_capturing=lambda: False):
        """``base``: the allocator blocks come from. ``is_capturing()``: True while a graph
        records; a new block then is an error (it would become a memory node)."""
        self.base = base
        self.memory_kind = getattr(base, "memory_kind", None)
        self._is_capturing = is_capturing
        self._free: dict[int, list[int]] = defaultdict(list)
        self._owned: dict[int, int] = {}
        self.base_allocations = 0
        """Blocks taken from the base allocator so far (flat once the body is warm)."""
        self.requests = 0
        """Blocks asked of the arena so far."""

    def allocate(self, size_in_bytes: int) -> int:
        self.requests += 1
        kept = self._free.get(size_in_bytes)
        if kept:
            return kept.pop()
        if self._is_capturing():
            raise RuntimeError(
                f"ScratchArena: a {size_in_bytes}-byte block was asked for during a graph capture and none is kept. "
                "Run the body once uncaptured, with the same shapes, inside the arena first.")
        ptr = self.base.allocate(size_in_bytes)
        self._owned[ptr] = size_in_bytes
        self.base_allocations += 1
        return ptr

    def deallocate(self, ptr: int, size_in_bytes: int) -> None:
        if ptr not in self._owned:  # released already, or never ours
            return
        self._free[size_in_bytes].append(ptr)

    @property
    def kept_bytes(self) -> int:
        return sum(self._owned.values())

    def release(self) -> None:
        """Give every block that is free back to the base allocator."""
        for size, blocks in self._free.items():
            for ptr in blocks:
                self.base.deallocate(ptr, size)
                del self._owned[ptr]
        self._free.clear()

    @contextlib.contextmanager
    def installed(self, device):
        """Make this the allocator of CUDA ``device`` for the block's duration."""
        device = wp.get_device(device)
        previous = wp.get_device_allocator(device)
        wp.set_device_allocator(device, self)
        try:
            yield self
        finally:
            builtin = previous is device.current_allocator
            wp.set_device_allocator(device, None if builtin else previous)

    @classmethod
    def for_device(cls, device) -> ScratchArena:
        device = wp.get_device(device)
        return cls(wp.get_device_allocator(device), is_capturing=lambda: bool(device.is_capturing))
