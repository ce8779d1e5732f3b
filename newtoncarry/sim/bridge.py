"""Warp <-> JAX bridge: the team simulation as two JAX functions.

``SimFunctions(sim).step(targets, push)`` and ``.reset(mask, spawn, friction, mass)``
are ordinary JAX functions (jit, ``lax.scan``) that run the Newton simulation through
``wp.jax_callable``: Warp receives JAX's buffers and stream, so nothing crosses the host
and no copy is made beyond the read-out itself. Each returns the :class:`sim.Readout`
fields as a dict of JAX arrays.

Graph capture on CUDA, two ways (``graph_mode``, from ``CaptureConfig.graph_mode``):

- ``"warp"`` -> ``WARP_STAGED`` (default): Warp captures the whole callable (input copies,
  all substeps, read-out) against staging buffers; each control step is XLA's own kernels
  around one Warp graph launch, no host sync. MuJoCo Warp's solver loop stops early per
  step through a conditional graph node.
- ``"xla"`` -> ``JAX``: XLA records the callable into its own command buffer together
  with its kernels, so the jitted environment step is one CUDA graph. CUDA nests no
  conditional nodes and no memory nodes in that child graph, so this mode turns MuJoCo
  Warp's conditional loop off for its own calls (``TeamSim.solver_loop``: the solver then
  runs its fixed ``iterations``; other users of the same simulation keep theirs) and
  serves MuJoCo Warp's per-step scratch (228 arrays at N = 2) from a
  :class:`scratch.ScratchArena` filled at warm-up. XLA records the callable again whenever
  its buffers move (``python_calls`` counts how often that happened).
  ``eval/perf/graph_capture.py`` probes every variant; the two modes' speeds are in
  ``docs/results/README.md``.

On CPU the callable runs the simulation's pre-captured Warp CPU graph.

Also here: ``to_jax``/``from_jax`` re-exports for zero-copy views of single arrays.
"""

from __future__ import annotations

import contextlib
import inspect
import weakref

import jax
import numpy as np
import warp as wp

from newtoncarry.sim.scratch import ScratchArena
from newtoncarry.sim.simulator import Readout, TeamSim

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
    """JAX entry points of one :class:`TeamSim`. Create once per simulation; the caller keeps this
    object and the simulation alive (the registered callables hold both weakly)."""

    def __init__(self, sim: TeamSim, graph_mode: str | wp.JaxCallableGraphMode | None = None,
                 scratch_arena: bool | None = None, conditional_loop: bool | None = None):
        """``graph_mode``: ``"warp"`` (``WARP_STAGED``) or ``"xla"`` (``JAX``) on CUDA, ``NONE``
        on CPU; by default the one ``sim.cfg.sim.capture.graph_mode`` names.
        ``scratch_arena`` (default: on exactly for ``JAX`` on CUDA) keeps MuJoCo Warp's
        scratch between steps so that no capture allocates.
        ``conditional_loop`` (default: on, except for ``JAX`` on CUDA) is MuJoCo Warp's
        early-exit solver loop for this object's calls only (``TeamSim.solver_loop``)."""
        self._sim = weakref.ref(sim)
        on_cuda = sim.device.is_cuda
        self.graph_mode = graph_mode = _callable_graph_mode(
            sim.cfg.sim.capture.graph_mode if graph_mode is None else graph_mode, on_cuda)
        self.python_calls = 0
        """How often the callables' Python bodies ran: once per capture, or per call where
        nothing is replayed (a diagnostic for XLA re-recording the step)."""
        xla_captures = on_cuda and graph_mode == wp.JaxCallableGraphMode.JAX
        if scratch_arena is None:
            scratch_arena = xla_captures
        if scratch_arena and not on_cuda:
            raise ValueError("scratch_arena needs a CUDA device (Warp takes custom allocators only there)")
        self.conditional_loop = not xla_captures if conditional_loop is None else conditional_loop
        self.readout_names = [name for name, _ in sim.readout.items()]
        self._output_dims = {name: arr.shape for name, arr in sim.readout.items()}
        self.arena = ScratchArena.for_device(sim.device) if scratch_arena else None
        bodies = _Bodies(weakref.ref(self), sim.device, self.conditional_loop)
        # Compile every kernel eagerly (nothing may compile inside a graph capture) and, with
        # the arena, keep one step's and one reset's scratch for the captures to reuse.
        with bodies.scope():
            sim.warmup()
        warp_captures = on_cuda and graph_mode != wp.JaxCallableGraphMode.NONE
        self._step, self._reset = _register(bodies, sim, graph_mode, warp_captures, self._output_dims)

    def step(self, targets: jax.Array, push: jax.Array) -> dict[str, jax.Array]:
        """targets ``[W, N, 16]`` f32, push ``[W, 3]`` f32 -> read-out dict."""
        return dict(zip(self.readout_names, self._step(targets, push)))

    def reset(self, mask: jax.Array, spawn: jax.Array, friction: jax.Array, payload_mass: jax.Array) -> dict[str, jax.Array]:
        """mask ``[W]`` int32, spawn ``[W, 4]``, friction ``[W]``, payload_mass ``[W]`` -> read-out dict."""
        return dict(zip(self.readout_names, self._reset(mask, spawn, friction, payload_mass)))


def _callable_graph_mode(graph_mode: str | wp.JaxCallableGraphMode, on_cuda: bool) -> wp.JaxCallableGraphMode:
    """``jax_callable``'s graph mode for a config name (``"warp"``, ``"xla"``; ``NONE`` on CPU) or as given."""
    if not isinstance(graph_mode, str):
        return graph_mode
    by_name = {"warp": wp.JaxCallableGraphMode.WARP_STAGED, "xla": wp.JaxCallableGraphMode.JAX}
    if graph_mode not in by_name:
        raise ValueError(f"graph_mode must be one of {tuple(by_name)}, got {graph_mode!r}")
    return by_name[graph_mode] if on_cuda else wp.JaxCallableGraphMode.NONE


class _Bodies:
    """What the registered callables run. Warp keeps every registered callable for the life of
    the process, so this holds the :class:`SimFunctions` (and through it the simulation) weakly:
    whoever owns them (the env) frees both, the arena's scratch with them."""

    def __init__(self, owner: weakref.ref, device, conditional_loop: bool):
        self.owner, self.device, self.conditional_loop = owner, device, conditional_loop

    def sim(self) -> TeamSim:
        fns = self.owner()
        live = fns._sim() if fns is not None else None
        if live is None:
            raise RuntimeError("the simulation of these JAX entry points was freed: keep its TeamSim "
                               "(or the env that owns it) alive while they run")
        return live

    @contextlib.contextmanager
    def scope(self):
        """The owner's settings, for exactly the simulation work it runs."""
        live = self.sim()  # first: a freed simulation is its one clear error
        kept = self.owner().arena
        arena = kept.installed(self.device) if kept else contextlib.nullcontext()
        with arena, live.solver_loop(conditional=self.conditional_loop):
            yield

    def run(self, body: str) -> None:
        live = self.sim()
        self.owner().python_calls += 1
        with self.scope():
            getattr(live, body)()

    def copy_out(self, outs) -> None:
        for dst, (_, src) in zip(outs, self.sim().readout.items()):
            wp.copy(dst, src)


def _register(bodies: _Bodies, sim: TeamSim, graph_mode, warp_captures: bool, output_dims: dict):
    """The step and reset ``jax_callable``s: inputs copied into the simulation's buffers, one run,
    the read-out copied out. Inside a capture (Warp's or XLA's) they run the plain bodies;
    otherwise they replay the simulation's own pre-captured Warp graph."""
    step_body = "step_body" if warp_captures else "step"
    reset_body = "reset_body" if warp_captures else "reset"

    def step(targets, push, *outs):
        sim = bodies.sim()
        wp.copy(sim.targets, targets)
        wp.copy(sim.push, push)
        bodies.run(step_body)
        bodies.copy_out(outs)

    def reset(mask, spawn, friction, payload_mass, *outs):
        sim = bodies.sim()
        wp.copy(sim.reset_mask, mask)
        wp.copy(sim.spawn, spawn)
        wp.copy(sim.friction, friction)
        wp.copy(sim.payload_mass, payload_mass)
        bodies.run(reset_body)
        bodies.copy_out(outs)

    outputs = [(name, _annotation(arr)) for name, arr in sim.readout.items()]
    step_in = [(f"in_{n}", _annotation(getattr(sim, n))) for n in ("targets", "push")]
    reset_in = [(f"in_{n}", _annotation(getattr(sim, n))) for n in ("reset_mask", "spawn", "friction", "payload_mass")]

    def make(f, ins):
        return wp.jax_callable(_with_signature(f, ins + outputs), num_outputs=len(outputs), graph_mode=graph_mode,
                               output_dims=output_dims, has_side_effect=True, vmap_method=None)

    return make(step, step_in), make(reset, reset_in)


def readout_views(readout: Readout) -> dict[str, jax.Array]:
    """Zero-copy JAX views of the current read-out (for host-loop tools and tests)."""
    return {name: to_jax(arr) for name, arr in readout.items()}


def numpy_tree(tree) -> dict:
    return jax.tree_util.tree_map(np.asarray, tree)
