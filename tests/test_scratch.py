"""The scratch arena that lets XLA capture the team step (issue 3): after one warm call no
step asks the base allocator for memory, and the physics is unchanged by it."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import warp as wp

from newtoncarry.sim.bridge import SimFunctions
from newtoncarry.config import ModelConfig, TeamConfig
from newtoncarry.sim.scratch import ScratchArena
from newtoncarry.sim.simulator import TeamSim


class CountingAllocator:
    def __init__(self):
        self.next_ptr = itertools.count(4096, 4096)
        self.live: dict[int, int] = {}
        self.allocations = 0

    def allocate(self, size):
        ptr = next(self.next_ptr)
        self.live[ptr] = size
        self.allocations += 1
        return ptr

    def deallocate(self, ptr, size):
        assert self.live.pop(ptr) == size


def test_free_list_serves_a_repeated_pattern_without_new_blocks():
    base = CountingAllocator()
    arena = ScratchArena(base)

    def body():  # two blocks of one size alive at once, then one of another size
        a, b = arena.allocate(64), arena.allocate(64)
        arena.deallocate(a, 64)
        c = arena.allocate(128)
        arena.deallocate(b, 64)
        arena.deallocate(c, 128)
        return {a, b, c}

    first = body()
    assert base.allocations == 3 and arena.kept_bytes == 256
    assert body() == first and body() == first  # the same blocks come back
    assert base.allocations == 3
    arena.release()
    assert base.live == {} and arena.kept_bytes == 0


def test_a_new_size_during_capture_is_a_clear_error():
    capturing = [False]
    arena = ScratchArena(CountingAllocator(), is_capturing=lambda: capturing[0])
    arena.deallocate(arena.allocate(64), 64)
    capturing[0] = True
    assert arena.allocate(64)  # kept: fine inside a capture
    with pytest.raises(RuntimeError, match="during a graph capture"):
        arena.allocate(32)


def test_the_team_step_asks_for_the_same_blocks_every_time_and_steps_the_same(monkeypatch):
    # Warp takes custom allocators only on CUDA; on the CPU the arena is put in place of the
    # device's allocator directly, which is what Warp's array constructor consults.
    sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=2))
    rng = np.random.default_rng(3)
    targets = [sim.default_q + 0.2 * rng.normal(size=sim.targets.shape).astype(np.float32) for _ in range(3)]
    start = sim.snapshot()

    def rollout():
        out = []
        for t in targets:
            sim.set_inputs(targets=t)
            sim.step_body()
            out.append(sim.numpy_readout())
        return out

    plain = rollout()
    sim.restore(start)
    cpu = wp.get_device("cpu")
    arena = ScratchArena(cpu.default_allocator)
    monkeypatch.setattr(cpu, "get_allocator", lambda pinned=False: arena)
    sim.set_inputs(targets=targets[0])
    sim.step_body()
    warm, per_step = arena.base_allocations, arena.requests
    assert per_step > 100  # MuJoCo Warp's per-step scratch (228 arrays at N = 2) went through it
    assert 0 < warm < per_step  # blocks freed within the step already serve later requests
    sim.restore(start)
    with_arena = rollout()
    monkeypatch.undo()
    assert arena.requests == 4 * per_step
    assert arena.base_allocations == warm  # three more steps, not one new block
    for a, b in zip(plain, with_arena):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_arena_on_cpu_is_refused():
    sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1))
    with pytest.raises(ValueError, match="CUDA"):
        SimFunctions(sim, scratch_arena=True)


def test_python_calls_count_every_uncaptured_run_of_the_callables():
    # On the CPU nothing captures the callables, so each JAX call runs their Python body:
    # the count the bench reports as 0.03 (Warp's capture) and 0.11 (XLA's) per env step on the GPU.
    import jax.numpy as jnp

    sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1))
    fns = SimFunctions(sim)
    assert fns.graph_mode == wp.JaxCallableGraphMode.NONE and fns.python_calls == 0
    targets = jnp.asarray(sim.targets.numpy())
    push = jnp.zeros((1, 3), jnp.float32)
    for _ in range(3):
        fns.step(targets, push)["joint_q"].block_until_ready()
    fns.reset(jnp.zeros(1, jnp.int32), jnp.zeros((1, 4), jnp.float32), jnp.ones(1, jnp.float32),
              jnp.full(1, 15.0, jnp.float32))["joint_q"].block_until_ready()
    assert fns.python_calls == 4
