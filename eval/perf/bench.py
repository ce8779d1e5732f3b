"""Throughput of the team simulation against raw MuJoCo Warp and MJX on the same model.

    python -m eval.perf.bench --robots 4 --worlds 2048 --json docs/results/bench_n4_w2048.json

Sections (all in one process, on one device):

(a) ``physics``: the project's simulator (Newton ``SolverMuJoCo``), one captured Warp
    graph of ``substeps`` physics steps; world-steps/s counts physics steps x worlds.
(b) ``mujoco_warp``: raw ``mujoco_warp`` on the team MJCF written by
    ``newtoncarry.sim.export_mjcf`` (same timestep, solver, iterations, njmax/nconmax),
    graph-captured the same way.
(c) ``mjx``: ``mujoco.mjx`` on the same MJCF, ``jit(vmap(step))`` under ``lax.scan``, with
    the same per-world contact budget as (a) and (b) (MJX's ``max_contact_points``; MJX
    sizes its dense arrays for it) and capsule shins (MJX has no cylinder-box collision).
(d) ``env``: the full environment step (observations, rewards, resets, curricula) with
    a forward pass of the paper's policy, inside one jitted ``lax.scan``; env-steps/s.
    ``env_bare`` is the same scan with the observation, reward, termination and reset
    work taken out (policy forward + the physics callable and its read-out only), so
    ``env / env_bare`` is what that work costs. ``physics_after_env`` re-times (a) on the
    states the policy left (with ``physics`` and ``env`` both selected): an untrained policy
    drives the teams into states that take the solver more iterations than a standing team,
    so (d)/(a) mixes the environment's overhead with harder physics; (d) over this one does not.
(e) ``ppo``: one PPO iteration (Table IV sizes scaled to W) split into rollout and update.
``profile`` (CUDA only): one control step launched eagerly under Warp's kernel timer:
    the top kernels by GPU time, solver iterations, contacts and constraint rows.
(f) ``mixed`` (optional): a batch of half N=2 and half N=6 teams as one model per N,
    against padding every world to N=6 (parked robots cost as much as live ones).

Prints the ratios (a)/(b), (a)/(c), (d)/(a) x substeps and env/env_bare, and writes a JSON file with
the device name, package versions, the exact command and every number.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time

import numpy as np

from eval.provenance import device_name, versions, write_json


def _timed(fn, repeats: int, sync) -> float:
    """Seconds per call of ``fn`` after one warm-up call."""
    fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return (time.perf_counter() - t0) / repeats


def bench_physics(sim, repeats, warm=True):
    import warp as wp

    if warm:
        sim.warmup()
    with wp.ScopedCapture(device=sim.device) as cap:
        sim.physics()
    graph = cap.graph
    sec = _timed(lambda: wp.capture_launch(graph), repeats, wp.synchronize)
    steps = sim.cfg.sim.substeps
    r = sim.numpy_readout()
    import mujoco_warp as mjw

    limits = int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
    return {"sec_per_control_step": sec, "world_steps_per_s": sim.num_worlds * steps / sec,
            "max_hinge_error_m": float(r["hinge_error"].max()),
            "overflow_worlds": int(((r["overflow"] & ~limits) != 0).sum()),  # rows or buffers too small
            "iteration_limit_worlds": int(((r["overflow"] & limits) != 0).sum()),
            "contacts": int(sim.solver.mjw_data.nacon.numpy()[0]),
            "nefc_max": int(sim.solver.mjw_data.nefc.numpy().max()),
            # of the last substep; the graph's solver loop runs until the slowest world is done
            "solver_iterations_mean": float(sim.solver.mjw_data.solver_niter.numpy().mean()),
            "solver_iterations_max": int(sim.solver.mjw_data.solver_niter.numpy().max()),
            "njmax": int(sim.solver.mjw_data.njmax), "naconmax": int(sim.solver.mjw_data.naconmax)}


def bench_mujoco_warp(xml_path, sim, repeats):
    import mujoco
    import mujoco_warp as mjw
    import warp as wp

    mjm = mujoco.MjModel.from_xml_path(xml_path)
    mjd = mujoco.MjData(mjm)
    mujoco.mj_resetDataKeyframe(mjm, mjd, mjm.key("stand").id)
    mujoco.mj_forward(mjm, mjd)
    with wp.ScopedDevice(sim.device):
        m = mjw.put_model(mjm)
        m.opt.warn_overflow = 0  # as the project's solver: overflows are read, not printed from kernels
        d = mjw.put_data(mjm, mjd, nworld=sim.num_worlds, njmax=int(sim.solver.mjw_data.njmax),
                         naconmax=int(sim.solver.mjw_data.naconmax))
        substeps = sim.cfg.sim.substeps

        def run():
            for _ in range(substeps):
                mjw.step(m, d)

        run()
        wp.synchronize()
        with wp.ScopedCapture() as cap:
            run()
        sec = _timed(lambda: wp.capture_launch(cap.graph), repeats, wp.synchronize)
    return {"sec_per_control_step": sec, "world_steps_per_s": sim.num_worlds * substeps / sec,
            "contacts": int(d.nacon.numpy()[0]), "nefc_max": int(d.nefc.numpy().max())}


def _import_mjx():
    """``mujoco.mjx`` imports trimesh at module level but uses it only for mesh geoms; the
    team model has none and the GPU kit ships no trimesh, so a stand-in that fails on use
    is put in its place when it is missing."""
    try:
        import trimesh  # noqa: F401
    except ImportError:
        import types

        class Trimesh:
            def __init__(self, *args, **kwargs):
                raise ImportError("trimesh is needed for mesh geoms in MJX")

        sys.modules["trimesh"] = types.SimpleNamespace(Trimesh=Trimesh, __name__="trimesh")
    from mujoco import mjx

    return mjx


def bench_mjx(xml_path, worlds, substeps, repeats, max_contacts=None):
    """``max_contacts``: MJX's ``max_contact_points`` (kept per condim group, deepest first),
    the counterpart of MuJoCo Warp's per-world contact budget. Without it MJX sizes its
    dense constraint arrays for every contact the heightfield pairs could emit (98,760 rows
    a world at N = 4: the Jacobian alone is 71 GiB at W = 2048)."""
    import jax
    import mujoco

    mjx = _import_mjx()

    spec = mujoco.MjSpec.from_file(xml_path)
    if max_contacts is not None:
        numeric = spec.add_numeric()
        numeric.name, numeric.data = "max_contact_points", [float(max_contacts)]
    mjm = spec.compile()
    # MJX has no cylinder-box collision: the shin cylinders become capsules of the same
    # radius and half-length (one radius longer at each end), a slightly different model.
    cylinders = mjm.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER
    mjm.geom_type[cylinders] = mujoco.mjtGeom.mjGEOM_CAPSULE
    mjd = mujoco.MjData(mjm)
    mujoco.mj_resetDataKeyframe(mjm, mjd, mjm.key("stand").id)
    m = mjx.put_model(mjm)
    d0 = mjx.put_data(mjm, mjd)
    batch = jax.vmap(lambda _: d0)(np.arange(worlds))

    @jax.jit
    def run(d):
        return jax.lax.scan(lambda d, _: (jax.vmap(mjx.step, in_axes=(None, 0))(m, d), None), d, None, length=substeps)[0]

    t0 = time.perf_counter()
    state = {"d": run(batch)}
    jax.block_until_ready(state["d"])
    compile_s = time.perf_counter() - t0

    def call():
        state["d"] = run(state["d"])

    sec = _timed(call, repeats, lambda: jax.block_until_ready(state["d"]))
    return {"sec_per_control_step": sec, "world_steps_per_s": worlds * substeps / sec, "compile_s": compile_s,
            "cylinders_as_capsules": int(cylinders.sum()), "max_contact_points": max_contacts,
            "nefc": int(d0._impl.efc_J.shape[0])}


def _timed_env(env, call, repeats: int, steps: int, sync) -> dict:
    """Env-steps/s of ``call`` (one jitted rollout of ``steps`` env steps), and how often the
    physics callables ran their Python body meanwhile: 0 where a captured graph is replayed,
    one per callable per step where XLA records the step anew each time."""
    calls = env.fns.python_calls
    sec = _timed(call, repeats, sync)
    return {"sec_per_env_step": sec / steps, "env_steps_per_s": env.num_envs * steps / sec,
            "graph_mode": env.fns.graph_mode.name,
            "python_body_calls_per_env_step": (env.fns.python_calls - calls) / ((repeats + 1) * steps)}


def bench_env(env, repeats, steps=24):
    import jax

    from algos.networks import make_networks

    nets = make_networks(action_dim=env.action_dim)
    key = jax.random.PRNGKey(0)
    env_state, obs = jax.jit(env.reset)(key)
    params = nets.init(key, obs)

    @jax.jit
    def rollout(env_state, obs):
        def body(carry, _):
            s, o = carry
            mean, _ = nets.actor(params, o)
            s, o, r, te, tr, info = env.step(s, mean)
            return (s, o), r
        (s, o), r = jax.lax.scan(body, (env_state, obs), None, length=steps)
        return s, o, r

    state = {"s": env_state, "o": obs}

    def call():
        state["s"], state["o"], _ = rollout(state["s"], state["o"])

    return _timed_env(env, call, repeats, steps, lambda: jax.block_until_ready(state["o"]))


def bench_env_bare(env, repeats, steps=24):
    """The physics callable as the environment calls it, with a policy forward pass, but no
    observations, rewards, terminations or resets."""
    import jax
    import jax.numpy as jnp

    from algos.networks import make_networks
    from newtoncarry.joints import NUM_JOINTS

    nets = make_networks(action_dim=env.action_dim)
    key = jax.random.PRNGKey(0)
    _, obs = jax.jit(env.reset)(key)
    params = nets.init(key, obs)
    W, N = env.num_envs, env.num_robots
    push = jnp.zeros((W, 3), jnp.float32)

    @jax.jit
    def rollout(obs):
        def body(obs, _):
            mean, _ = nets.actor(params, obs)
            targets = env.joint_targets(mean.reshape(W, N, NUM_JOINTS))
            ro = env.fns.step(targets.astype(jnp.float32), push)
            # feed the read-out back so that the policy cannot be hoisted out of the loop
            proprio = obs["proprio"].at[:, 6:6 + NUM_JOINTS].set(ro["joint_q"][:, 0])
            return {**obs, "proprio": proprio}, None
        return jax.lax.scan(body, obs, None, length=steps)[0]

    state = {"o": obs}

    def call():
        state["o"] = rollout(state["o"])

    return _timed_env(env, call, repeats, steps, lambda: jax.block_until_ready(state["o"]))


def bench_profile(sim, steps=3, top=15):
    """Where one control step's GPU time goes, from Warp's per-kernel CUDA timing of
    eager launches (MuJoCo Warp's solver loop then runs its iterations on the host side,
    so the per-kernel times are exact but their sum exceeds the captured graph's time)."""
    import warp as wp

    if not sim.device.is_cuda:
        return {"skipped": "kernel timing needs a CUDA device"}
    sim.step_body()
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(steps):
        sim.step_body()
    results = wp.timing_end()
    per_kernel: dict[str, list[float]] = {}
    for r in results:
        per_kernel.setdefault(r.name, []).append(r.elapsed)
    total_ms = sum(sum(v) for v in per_kernel.values()) / steps
    ranked = sorted(per_kernel.items(), key=lambda kv: -sum(kv[1]))
    d, m = sim.solver.mjw_data, sim.solver.mjw_model
    niter, nefc = d.solver_niter.numpy(), d.nefc.numpy()
    return {
        "kernel_ms_per_control_step": total_ms,
        "launches_per_control_step": len(results) / steps,
        "top_kernels": [{"name": name, "ms_per_control_step": sum(t) / steps, "share": sum(t) / steps / total_ms,
                         "launches_per_control_step": len(t) / steps} for name, t in ranked[:top]],
        "solver_iterations_mean": float(niter.mean()), "solver_iterations_max": int(niter.max()),
        "solver_iterations_limit": int(m.opt.iterations), "ls_iterations_limit": int(m.opt.ls_iterations),
        "contacts_per_world": float(d.nacon.numpy()[0]) / sim.num_worlds,
        "nefc_mean": float(nefc.mean()), "nefc_max": int(nefc.max()), "njmax": int(d.njmax),
        "naconmax": int(d.naconmax), "nv": int(m.nv),
    }


def bench_ppo(env, ppo_overrides=(), iterations=3):
    """One PPO iteration (the training CLI's config: 24 steps x W teams, 5 epochs x 4 minibatches,
    ``--ppo-set`` overrides), split in two: the medians of ``eval.perf.profile_iteration``'s timed
    runner iterations (the first, compiling, left out)."""
    import jax

    from algos.ppo_config import make_networks_from_config
    from eval.perf.profile_iteration import profile_iterations
    from algos.ppo_config import resolve_ppo_config as ppo_config
    from newtoncarry.overrides import parse_overrides

    cfg = ppo_config(env.num_envs, "per_robot", parse_overrides(list(ppo_overrides)))
    timed, _ = profile_iterations(env, cfg, make_networks_from_config(cfg, env.action_dim), iterations, jax.jit)
    roll, upd = timed["iteration"]["rollout_s"], timed["iteration"]["update_s"]
    samples = cfg.num_steps * env.num_envs
    return {"rollout_s": roll, "update_s": upd, "update_share": upd / (roll + upd),
            "samples_per_s": samples / (roll + upd)}


def section_error(section: str, exc: Exception, args) -> str:
    """What a failed section records: the exception, or for the ppo section out of device memory
    the training CLI's one line with what to try (``algos.guards.out_of_memory_line``)."""
    if section == "ppo":
        from algos.guards import out_of_memory_line
        from newtoncarry.overrides import parse_overrides

        chunks = int(parse_overrides(list(args.ppo_overrides)).get("gradient_chunks", 1))
        line = out_of_memory_line(exc, "PPO iteration", args.worlds, args.robots, chunks, worlds_flag="--worlds")
        if line is not None:
            return line
    return f"{type(exc).__name__}: {exc}"


def bench_mixed(worlds, repeats, device):
    from newtoncarry.config import ModelConfig, SimConfig, TeamConfig
    from newtoncarry.sim.simulator import TeamSim

    def sim(n, w):
        return TeamSim(ModelConfig(team=TeamConfig(num_robots=n), num_worlds=w, sim=SimConfig(device=device)))

    per_n = sum(bench_physics(sim(n, worlds // 2), repeats)["sec_per_control_step"] for n in (2, 6))
    padded = bench_physics(sim(6, worlds), repeats)["sec_per_control_step"]
    return {"per_team_size_models_sec": per_n, "padded_to_6_sec": padded, "padding_cost_ratio": padded / per_n}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description="Team physics and environment throughput.")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--worlds", type=int, default=2048)
    parser.add_argument("--device", default=None, help="cuda or cpu (default: Warp's default device)")
    parser.add_argument("--json", default=None, help="write results here")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--solver-iterations", type=int, default=None,
                        help="override SimConfig.iterations (the solver loop runs until the slowest world converges "
                             "or this cap), for comparing solver settings in one command")
    parser.add_argument("--mjx-all-contacts", action="store_true",
                        help="give MJX no contact budget (max_contact_points); it then sizes for every "
                             "possible heightfield contact and does not fit at W = 2048, N = 4 on 80 GB")
    parser.add_argument("--ls-iterations", type=int, default=None, help="override SimConfig.ls_iterations")
    parser.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                        help="override a PPOConfig field of the ppo section as scenarios.train does (repeatable)")
    parser.add_argument("--sections", default="physics,mujoco_warp,env,env_bare,ppo,profile,mjx",
                        help="comma list of physics,mujoco_warp,env,env_bare,ppo,profile,mixed,env_xla,env_bare_xla,mjx "
                             "(run in this order; MJX last because it compiles longest)")
    args = parser.parse_args(argv)
    sections = set(args.sections.split(","))
    if "env" in sections and "physics" in sections:
        sections.add("physics_after_env")

    from newtoncarry.config import EnvConfig, ModelConfig, MujocoConfig, SimConfig, TeamConfig, validate_model_config
    from newtoncarry.overrides import override

    device = {"cuda": "cuda:0", "cpu": "cpu", None: None}.get(args.device, args.device)
    solver = {k: v for k, v in (("iterations", args.solver_iterations), ("ls_iterations", args.ls_iterations))
              if v is not None}
    model_cfg = ModelConfig(team=TeamConfig(num_robots=args.robots), num_worlds=args.worlds,
                            sim=SimConfig(device=device, mujoco=MujocoConfig(**solver)))
    try:
        validate_model_config(model_cfg)
    except ValueError as e:
        parser.error(str(e))

    import warp as wp

    from newtoncarry.env import TeamCarryEnv
    from newtoncarry.sim.export_mjcf import export_team_mjcf
    results = {"command": " ".join([os.path.basename(sys.executable), "-m", "eval.perf.bench", *sys.argv[1:]]) if argv is None
               else "python -m eval.perf.bench " + " ".join(argv),
               "robots": args.robots, "worlds": args.worlds, "device": device_name(device), "versions": versions(),
               "substeps": model_cfg.sim.substeps, "dt": model_cfg.sim.dt,
               "solver_iterations": model_cfg.sim.mujoco.iterations, "ls_iterations": model_cfg.sim.mujoco.ls_iterations,
               "ppo_overrides": list(args.ppo_overrides)}
    t0 = time.perf_counter()
    env = TeamCarryEnv(EnvConfig(model=model_cfg))
    results["build_s"] = time.perf_counter() - t0
    sim = env.sim

    def log(name, value):
        results[name] = value
        print(f"[bench] {name}: {json.dumps(value)}", flush=True)
        if args.json:  # after every section, so that a run cut off at its time limit keeps its numbers
            write_json(args.json, results)

    def run(name, fn, *args_):
        """One section; a failing section is reported in the JSON and the others still run."""
        if name not in sections:
            return
        try:
            log(name, fn(*args_))
        except ImportError as exc:
            log(name, {"skipped": f"{exc}"})
        except Exception as exc:  # noqa: BLE001
            log(name, {"error": section_error(name, exc, args)})

    few = max(2, args.repeats // 4)
    run("physics", bench_physics, sim, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        xml = None
        if sections & {"mujoco_warp", "mjx"}:
            xml = export_team_mjcf(os.path.join(tmp, "team.xml"), team=model_cfg.team, sim=model_cfg.sim,
                                   device=sim.device)
        run("mujoco_warp", bench_mujoco_warp, xml, sim, args.repeats)
        run("env", bench_env, env, few)
        # the same physics on the states the policy drove the teams into
        run("physics_after_env", bench_physics, sim, args.repeats, False)
        run("env_bare", bench_env_bare, env, few)
        run("ppo", bench_ppo, env, args.ppo_overrides)
        run("profile", bench_profile, sim)
        run("mixed", bench_mixed, args.worlds, args.repeats, device)
        # The same simulation stepped from inside XLA's graph (config sim.graph_mode="xla"). Its
        # fixed solver loop holds for its own calls only, so no other section sees it.
        xla_env = functools.cache(lambda: TeamCarryEnv(override(env.cfg, "model.sim.capture.graph_mode", "xla"), sim=sim))
        run("env_xla", lambda: bench_env(xla_env(), few))
        run("env_bare_xla", lambda: bench_env_bare(xla_env(), few))
        run("mjx", bench_mjx, xml, args.worlds, model_cfg.sim.substeps, few,
            None if args.mjx_all_contacts else model_cfg.sim.contacts.nconmax(args.robots))
    from newtoncarry.sim.device_memory import peak_memory

    results["memory"] = peak_memory()

    phys = results.get("physics", {}).get("world_steps_per_s")
    ratios = {}
    if phys and "world_steps_per_s" in results.get("mujoco_warp", {}):
        ratios["physics_over_mujoco_warp"] = phys / results["mujoco_warp"]["world_steps_per_s"]
    if phys and "world_steps_per_s" in results.get("mjx", {}):
        ratios["physics_over_mjx"] = phys / results["mjx"]["world_steps_per_s"]
    if phys and "env_steps_per_s" in results.get("env", {}):
        ratios["env_over_physics_x_substeps"] = results["env"]["env_steps_per_s"] * model_cfg.sim.substeps / phys
    moved = results.get("physics_after_env", {}).get("world_steps_per_s")
    if moved and "env_steps_per_s" in results.get("env", {}):
        ratios["env_over_physics_after_env_x_substeps"] = results["env"]["env_steps_per_s"] * model_cfg.sim.substeps / moved
    if phys and "env_steps_per_s" in results.get("env_bare", {}):
        ratios["env_bare_over_physics_x_substeps"] = results["env_bare"]["env_steps_per_s"] * model_cfg.sim.substeps / phys
        if "env_steps_per_s" in results.get("env", {}):
            ratios["env_over_env_bare"] = results["env"]["env_steps_per_s"] / results["env_bare"]["env_steps_per_s"]
    for name in ("env", "env_bare"):
        if "env_steps_per_s" in results.get(name, {}) and "env_steps_per_s" in results.get(name + "_xla", {}):
            ratios[name + "_xla_over_" + name] = results[name + "_xla"]["env_steps_per_s"] / results[name]["env_steps_per_s"]
    log("ratios", ratios)
    if args.json:
        write_json(args.json, results)
        print(f"[bench] wrote {args.json}")
    wp.synchronize()
    return results


if __name__ == "__main__":
    main()
