"""Can the team step live inside XLA's own CUDA graph? A probe of ``wp.jax_callable`` graph modes.

    python -m eval.perf.graph_capture --robots 2 --worlds 256 --json PATH

The question: can the whole environment step be one CUDA graph? The environment step is a
jitted JAX program around one ``wp.jax_callable`` (``newtoncarry.sim.bridge``). With
``WARP_STAGED`` (the project's default) Warp captures the physics itself, so each control
step is XLA's kernels plus one Warp graph launch, with no host sync. One graph for the
whole step needs ``JaxCallableGraphMode.JAX``: XLA records the callable into its command
buffer while it records its own kernels. MuJoCo Warp's solver loop uses conditional graph
nodes unless ``opt.graph_conditional`` is off (then it runs a fixed ``iterations`` loop).

Each variant runs in its own process (a failed capture can poison the CUDA context):

``warp_staged``             the default: Warp's capture, conditional early exit;
``warp_staged_fixed``       the same running all solver iterations, as XLA's capture must;
``jax``                     XLA's capture, fixed iteration loop, XLA's default flags, MuJoCo
                            Warp allocating its scratch inside the capture;
``jax_cmdbuf_conditional``  command buffers forced on for custom calls and loops, MuJoCo
                            Warp's conditional nodes left on, no arena;
``jax_arena``               ``jax`` with the scratch served from ``newtoncarry.sim.scratch``
                            (``SimFunctions``' own setting for ``JAX`` on CUDA);
``jax_cmdbuf_arena``        the same with command buffers forced on for custom calls and loops.

For each: Warp arrays allocated per control step, whether it ran, the error if not, how often the Python body of the callable ran
and how often XLA was capturing at the time (a replayed XLA graph runs no Python), the time
per control step of a jitted ``lax.scan``, and the largest difference of the final joint
state from ``warp_staged`` under the same random targets.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

CMDBUF_FLAGS = ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL "
                "--xla_gpu_graph_min_graph_size=1")
VARIANTS = {  # name: (graph mode, MuJoCo Warp graph_conditional, extra XLA flags, scratch arena)
    "warp_staged": ("WARP_STAGED", True, "", False),
    "warp_staged_fixed": ("WARP_STAGED", False, "", False),
    "jax": ("JAX", False, "", False),
    "jax_cmdbuf_conditional": ("JAX", True, CMDBUF_FLAGS, False),
    "jax_arena": ("JAX", False, "", True),
    "jax_cmdbuf_arena": ("JAX", False, CMDBUF_FLAGS, True),
}


def count_allocations(fn) -> dict:
    """Warp arrays allocated by one call of ``fn``. Inside a capture each one becomes a graph
    memory node, and CUDA nests a graph with memory nodes (or conditional nodes) into another
    graph only under conditions XLA's command buffers do not meet."""
    # Warp has no public hook per array (an allocator sees blocks, not arrays; the arena's
    # block count is reported separately), so this wraps Warp's own array initialiser.
    from warp._src import types as wt

    count = {"arrays": 0, "bytes": 0}
    original = wt.array._init_new

    def counted(self, *args, **kwargs):
        original(self, *args, **kwargs)
        count["arrays"] += 1
        count["bytes"] += self.capacity

    wt.array._init_new = counted
    try:
        fn()
    finally:
        wt.array._init_new = original
    return count


def run_variant(name: str, robots: int, worlds: int, steps: int, repeats: int, device: str, npz: str) -> dict:
    """In this process: build the team, step it ``steps`` times under seeded random targets."""
    import jax
    import jax.numpy as jnp
    import warp as wp

    from newtoncarry.sim.bridge import SimFunctions
    from newtoncarry.config import ModelConfig, SimConfig, TeamConfig
    from newtoncarry.sim.simulator import TeamSim

    class CountingSim(TeamSim):
        """Counts the runs of its step body, and the runs while a graph records (a replayed
        graph runs no Python)."""

        def __init__(self, cfg):
            self.calls = {"body": 0, "body_while_capturing": 0}
            super().__init__(cfg)

        def step_body(self):
            self.calls["body"] += 1
            # Device.is_capturing may return the (truthy) dict of active captures.
            self.calls["body_while_capturing"] += int(bool(self.device.is_capturing))
            super().step_body()

    mode, conditional, _, arena = VARIANTS[name]
    sim = CountingSim(ModelConfig(team=TeamConfig(num_robots=robots), num_worlds=worlds, sim=SimConfig(device=device)))
    allocations = count_allocations(sim.step_body)
    built_calls = dict(sim.calls)
    fns = SimFunctions(sim, graph_mode=getattr(wp.JaxCallableGraphMode, mode), scratch_arena=arena,
                       conditional_loop=conditional)
    warmup_calls = dict(sim.calls)
    arena_blocks = fns.arena.base_allocations if fns.arena is not None else None
    default_q = jnp.asarray(sim.default_q, jnp.float32)
    push = jnp.zeros((worlds, 3), jnp.float32)
    key = jax.random.PRNGKey(0)

    @jax.jit
    def rollout(key):
        # Targets are drawn inside the loop: slices of one precomputed [steps, ...] array
        # would hand the callable a new input address every step. XLA re-records a callable
        # whose buffers moved, and it still does so here on nearly every step (the counts:
        # docs/results/README.md, graph capture), most likely because the scan stacks the read-out itself, so each step's output lands in
        # a new slice. The environment's step is replayed instead (bench ``env_xla``).
        def body_fn(_, i):
            t = default_q + 0.3 * jax.random.normal(jax.random.fold_in(key, i), (worlds, robots, 16))
            out = fns.step(t, push)
            return None, (out["joint_q"][:, :, :4], out["payload_pose"])
        return jax.lax.scan(body_fn, None, jnp.arange(steps))[1]

    joint_q, payload = jax.block_until_ready(rollout(key))  # the reference trajectory
    np.savez(npz, joint_q=np.asarray(joint_q), payload_pose=np.asarray(payload))
    t0 = time.perf_counter()
    for _ in range(repeats):  # the state keeps evolving; only the time is kept
        jax.block_until_ready(rollout(key))
    seconds = (time.perf_counter() - t0) / (repeats * steps)
    arena_res = {}
    if fns.arena is not None:
        arena_res = {"arena_blocks_from_warmup": arena_blocks, "arena_blocks_after_rollouts": fns.arena.base_allocations,
                     "arena_requests": fns.arena.requests, "arena_kept_bytes": fns.arena.kept_bytes}
    return arena_res | {"ran": True, "ms_per_control_step": 1e3 * seconds, "warp_allocations_per_control_step": allocations,
            "python_body_calls_in_warmup": warmup_calls["body"] - built_calls["body"],
            "python_body_calls_in_rollouts": sim.calls["body"] - warmup_calls["body"],
            "python_body_calls_while_capturing": sim.calls["body_while_capturing"] - warmup_calls["body_while_capturing"],
            "rollouts": repeats + 1, "steps_per_rollout": steps}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--worlds", type=int, default=256)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cuda")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--timeout", type=float, default=180.0,
                   help="seconds per variant (the first one also compiles every Warp kernel)")
    p.add_argument("--json", default=None)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one variant, in this process
    p.add_argument("--npz", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        res = run_variant(args.child, args.robots, args.worlds, args.steps, args.repeats, args.device, args.npz)
        print("RESULT " + json.dumps(res), flush=True)
        return res

    from eval.provenance import command_line, device_name, versions, write_json

    out = {"command": command_line("eval.perf.graph_capture", argv),
           "device": device_name(args.device), "versions": versions(), "robots": args.robots,
           "worlds": args.worlds, "variants": {}}
    tmp = tempfile.mkdtemp(prefix="graph_capture_")
    for name in args.variants:
        npz = os.path.join(tmp, f"{name}.npz")
        env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + VARIANTS[name][2]).strip())
        cmd = [sys.executable, "-m", "eval.perf.graph_capture", "--child", name, "--npz", npz, "--robots", str(args.robots),
               "--worlds", str(args.worlds), "--steps", str(args.steps), "--repeats", str(args.repeats),
               "--device", args.device]
        mode, conditional, flags, arena = VARIANTS[name]
        res = {"graph_mode": mode, "mujoco_warp_graph_conditional": conditional, "xla_flags": flags,
               "scratch_arena": arena}
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode == 0 and lines:
                res |= json.loads(lines[-1][len("RESULT "):])
            else:
                log = [ln for ln in (proc.stderr + proc.stdout).splitlines() if not ln.startswith("Module ")]
                res |= {"ran": False, "returncode": proc.returncode, "error": "\n".join(log)[-3000:]}
        except subprocess.TimeoutExpired as e:
            res |= {"ran": False, "error": f"timed out after {args.timeout} s", "stderr_tail": str(e.stderr)[-2000:]}
        out["variants"][name] = res
        print(name, json.dumps({k: v for k, v in res.items() if k != "error"}), flush=True)
        if not res["ran"]:
            print("  error:", res["error"][-1500:], flush=True)
        if args.json:
            write_json(args.json, out)
    for ref in ("warp_staged", "warp_staged_fixed"):  # the difference a capture mode makes
        ref_npz = os.path.join(tmp, f"{ref}.npz")
        for name, res in out["variants"].items():
            if res["ran"] and name != ref and os.path.exists(ref_npz):
                a, b = np.load(ref_npz), np.load(os.path.join(tmp, f"{name}.npz"))
                res[f"max_abs_diff_vs_{ref}"] = {k: float(np.abs(a[k] - b[k]).max()) for k in a.files}
                print(name, f"max |diff| vs {ref}:", res[f"max_abs_diff_vs_{ref}"], flush=True)
    if args.json:
        write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
