"""Warp <-> JAX bridge: the team simulation as two JAX functions.

``SimFunctions(sim).step(targets, push)`` and ``.reset(mask, spawn, friction, mass)``
are ordinary JAX functions (jit, ``lax.scan``) that run the Newton simulation through
``wp.jax_callable``: Warp receives JAX's buffers and stream, so nothing crosses the host
and no copy is made beyond the read-out itself. Each returns the :class:`sim.Readout`
fields as a dict of JAX arrays.

Graph capture: on CUDA the whole callable (input copies, all substeps, read-out) is
captured by Warp against staging buffers (``WARP_STAGED``): one graph launch per control
step inside the jitted program, no host sync. XLA's own capture (``JAX`` mode) would nest
that work as a child graph, and CUDA takes no conditional nodes in a child graph and memory
nodes only when their ownership moves to the parent: MuJoCo Warp's solver loop is a
conditional node (unless ``opt.graph_conditional`` is off) and one control step allocates
228 Warp arrays of scratch (N = 2, ``eval/results/graph_capture_cpu_n2_w2.json``;
``eval/graph_capture.py`` counts them and tries each mode on the GPU). On CPU the callable
runs the simulation's pre-captured Warp CPU graph.

Also here: ``to_jax``/``from_jax`` re-exports for zero-copy views of single arrays.
"""

from __future__ import annotations

import inspect

import jax
import numpy as np
import warp as wp

from .sim import Readout, TeamSim

to_jax = wp.to_jax
from_jax = wp.from_jax

_ARRAY_TYPES = {1: wp.array, 2: wp.array2d, 3: wp.array3d, 4: wp.array4d}


def _annotation(arr: wp.array):
    return _ARRAY_TYPES[arr.ndim][arr.dtype]


def _with_signature(func, params: list[tuple[str, object]]):
    """Give ``func(*args)`` named, annotated parameters, as ``jax_callable`` reads them."""
    kind = inspect.Parameter.POSITIONAL_OR_KEYWORD
    func.__signature__ = inspect.Signature([inspect.Parameter(n, kind, annotation=a) for n, a in params])
    func.__annotations__ = {n: a for n, a in params} | {"return": None}
    return func


class SimFunctions:
    """JAX entry points of one :class:`TeamSim`. Create once per simulation."""

    def __init__(self, sim: TeamSim, graph_mode: wp.JaxCallableGraphMode | None = None):
        """``graph_mode`` defaults to ``WARP_STAGED`` on CUDA (``NONE`` on CPU). ``JAX`` hands
        the capture to XLA (see ``eval/graph_capture.py`` for what that does with MuJoCo Warp)."""
        self.sim = sim
        on_cuda = sim.device.is_cuda
        if graph_mode is None:
            graph_mode = wp.JaxCallableGraphMode.WARP_STAGED if on_cuda else wp.JaxCallableGraphMode.NONE
        warp_captures = on_cuda and graph_mode != wp.JaxCallableGraphMode.NONE
        names = [name for name, _ in sim.readout.items()]
        outputs = [(name, _annotation(arr)) for name, arr in sim.readout.items()]
        self.readout_names = names
        self._output_dims = {name: arr.shape for name, arr in sim.readout.items()}
        # Compile every kernel eagerly: nothing may compile inside a graph capture.
        sim.warmup()
        # Inside a capture (Warp's or XLA's) run the plain bodies; otherwise replay the
        # simulation's own pre-captured Warp graph.
        run_step = sim._step_body if warp_captures else sim.step
        run_reset = sim._reset_body if warp_captures else sim.reset

        def copy_out(outs):
            for dst, (_, src) in zip(outs, sim.readout.items()):
                wp.copy(dst, src)

        def step(targets, push, *outs):
            wp.copy(sim.targets, targets)
            wp.copy(sim.push, push)
            run_step()
            copy_out(outs)

        def reset(mask, spawn, friction, payload_mass, *outs):
            wp.copy(sim.reset_mask, mask)
            wp.copy(sim.spawn, spawn)
            wp.copy(sim.friction, friction)
            wp.copy(sim.payload_mass, payload_mass)
            run_reset()
            copy_out(outs)

        step_in = [(f"in_{n}", _annotation(getattr(sim, n))) for n in ("targets", "push")]
        reset_in = [(f"in_{n}", _annotation(getattr(sim, n))) for n in ("reset_mask", "spawn", "friction", "payload_mass")]
        mode = graph_mode
        make = lambda f, ins: wp.jax_callable(  # noqa: E731
            _with_signature(f, ins + outputs), num_outputs=len(outputs), graph_mode=mode,
            output_dims=self._output_dims, has_side_effect=True, vmap_method=None,
        )
        self._step = make(step, step_in)
        self._reset = make(reset, reset_in)

    def step(self, targets: jax.Array, push: jax.Array) -> dict[str, jax.Array]:
        """targets ``[W, N, 16]`` f32, push ``[W, 3]`` f32 -> read-out dict."""
        return dict(zip(self.readout_names, self._step(targets, push)))

    def reset(self, mask: jax.Array, spawn: jax.Array, friction: jax.Array, payload_mass: jax.Array) -> dict[str, jax.Array]:
        """mask ``[W]`` int32, spawn ``[W, 4]``, friction ``[W]``, payload_mass ``[W]`` -> read-out dict."""
        return dict(zip(self.readout_names, self._reset(mask, spawn, friction, payload_mass)))


def readout_views(readout: Readout) -> dict[str, jax.Array]:
    """Zero-copy JAX views of the current read-out (for host-loop tools and tests)."""
    return {name: to_jax(arr) for name, arr in readout.items()}


def numpy_tree(tree) -> dict:
    return jax.tree_util.tree_map(np.asarray, tree)
