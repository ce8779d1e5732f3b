"""Train a team with PPO, from a named recipe or from flags.

    python -m scenarios.train --recipe n4_rough --out runs/n4_rough [--time-budget S] [--resume]
    python -m scenarios.train --recipe n4_rough --out runs/n4_rough --init-from STAGE_POLICY  # on from a policy it wrote
    python -m scenarios.train --robots N --terrain {flat,rough,stairs,mixed} --envs W --iterations K --out DIR
    python -m scenarios.train ... --init-from policies/NAME     # go on from a policy, on what it trained on

A recipe (``algos.recipes``; ``--list-recipes``) runs every stage of a shipped policy's training
from scratch; ``--set`` / ``--ppo-set`` change every stage. With no flags the command runs the
``quickstart`` recipe: two robots on flat ground, a few minutes on a CPU. A run from a policy
(``--init-from``) takes its team sizes, terrain and overrides, and prints each one the flags
change. Several sizes (``--policy-arch set --robots 2 3 4 6``) train one set or decentralized
policy with the worlds split evenly over the sizes. The run folder's layout: ``algos.run``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

from newtoncarry.config import TERRAIN_CHOICES

RUN_FLAGS = ("robots", "terrain", "iterations", "init_from", "policy_arch", "terrain_levels", "encoder")
"""Flags that shape a plain run; a recipe sets them itself."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="Train a carrying team with PPO (Table IV).",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--recipe", default=None, metavar="NAME",
                   help="run a named recipe's stages (--list-recipes); default with no run flags: quickstart")
    p.add_argument("--list-recipes", action="store_true", help="list the recipes and exit")
    p.add_argument("--robots", type=int, nargs="+", default=None, metavar="N",
                   help="team size N (2..6); several sizes train one set or decentralized policy on all of "
                        "them (default: 2, or the --init-from policy's)")
    p.add_argument("--terrain", choices=TERRAIN_CHOICES, default=None,
                   help="terrain (default: flat, or the --init-from policy's)")
    p.add_argument("--envs", type=int, default=None,
                   help="parallel teams W in all (default: the recipe's, else 8; the paper: 2048)")
    p.add_argument("--iterations", type=int, default=None, help="PPO iterations in this call (plain runs; 40)")
    p.add_argument("--out", default="runs/default", help="run folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--encoder", choices=("per_robot", "shared"), default=None)
    p.add_argument("--policy-arch", choices=("per_robot", "set", "decentralized"), default=None,
                   help="the networks (default: per_robot, or the --init-from policy's)")
    p.add_argument("--checkpoint-every", type=int, default=20)
    p.add_argument("--device", default=None, help="Warp device for the simulation (cpu, cuda:0)")
    p.add_argument("--terrain-levels", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="change an EnvConfig field, e.g. rewards.tracking_sigma=0.25 (repeatable)")
    p.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                   help="change a PPOConfig field, e.g. learning_rate=3e-4 (repeatable)")
    p.add_argument("--time-budget", type=float, default=None,
                   help="stop cleanly (checkpointed) this many seconds after the command started; --resume goes on")
    p.add_argument("--init-from", default=None, metavar="POLICY_DIR",
                   help="start from a policy folder (policies/<name>): its parameters, normalizer, scenario")
    p.add_argument("--init-actor-only", action="store_true",
                   help="with --init-from: take its actor and normalizer only, the critic starts fresh")
    p.add_argument("--policy-out", default=None, metavar="DIR",
                   help="also write the compact policy here at every checkpoint (OUT/policy always holds it)")
    p.add_argument("--report-every", type=int, default=None, metavar="K",
                   help="print a plain line of walking metrics every K iterations (default: 10 for a recipe)")
    p.add_argument("--gpus", type=int, default=None,
                   help="data-parallel training over this many devices (default: all visible)")
    g = p.add_argument_group("several processes or hosts (jax.distributed; docs/gpu.md)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address, the same for all")
    g.add_argument("--num-processes", type=int, default=None, metavar="P", help="processes of the run")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0..P-1 (0 writes the files)")
    g.add_argument("--distributed", choices=("auto",), default=None,
                   help="auto: take the three above from SLURM or Open MPI (as jax.distributed.initialize does)")
    g.add_argument("--join-timeout", type=float, default=120.0, metavar="S",
                   help="give up when the processes have not all joined within S seconds")
    g.add_argument("--peer-timeout", type=float, default=60.0, metavar="S",
                   help="end the run when a process has not answered for S seconds (killed, crashed)")
    args = p.parse_args(argv)
    given = [f for f in ("coordinator", "num_processes", "process_id") if getattr(args, f) is not None]
    if given and len(given) < 3 and args.distributed is None:
        p.error("--coordinator, --num-processes and --process-id go together (or --distributed auto)")
    if args.num_processes is not None and not 0 <= (args.process_id or 0) < args.num_processes:
        p.error(f"--process-id must be in 0..{args.num_processes - 1}, got {args.process_id}")
    for flag, value in (("--join-timeout", args.join_timeout), ("--peer-timeout", args.peer_timeout)):
        if value <= 0:
            p.error(f"{flag} must be > 0 s, got {value}")
    for flag, value, least in (("--iterations", args.iterations, 0), ("--checkpoint-every", args.checkpoint_every, 1),
                               ("--report-every", args.report_every, 1), ("--gpus", args.gpus, 1),
                               ("--envs", args.envs, 1)):
        if value is not None and value < least:
            p.error(f"{flag} must be >= {least}, got {value}")
    if args.time_budget is not None and args.time_budget <= 0:
        p.error(f"--time-budget must be > 0 s, got {args.time_budget}")
    return args


def join_processes(args) -> None:
    """Join the run's other processes (before JAX starts a backend) when the flags ask for it."""
    if args.distributed is None and args.coordinator is None:
        return
    from algos import distributed

    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed == "auto",
                               timeout_s=args.join_timeout, peer_timeout_s=args.peer_timeout)
    except distributed.DistributedError as e:
        raise SystemExit(f"scenarios.train: {e}") from None


def one_line_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as the CLI's user reads it: ``warning: <message>`` (no source path and line)."""
    return f"warning: {message}\n"


def recipe_of(args):
    """The recipe this command runs (``None`` for a plain run): ``--recipe``, the one a resumed
    folder holds, or ``quickstart`` when no flag shapes a plain run."""
    from algos import recipes

    if args.recipe is not None:
        given = [f"--{f.replace('_', '-')}" for f in RUN_FLAGS if f != "init_from" and getattr(args, f) is not None]
        if given:
            raise ValueError(f"--recipe {args.recipe}: sets the run itself, drop {' '.join(given)} "
                             "(--set / --ppo-set / --envs change it)")
        return recipes.get_recipe(args.recipe)
    state = recipes.load_state(args.out)
    if args.resume and state:
        return recipes.get_recipe(state["recipe"])
    if all(getattr(args, f) is None for f in RUN_FLAGS) and args.envs is None and not args.resume:
        return recipes.get_recipe("quickstart")
    return None


def summary(policy_dir: str) -> str:
    """The lines a run ends with: what it wrote, how it walks in the log, and what to run next."""
    import json
    import math

    from algos.run import calls_loop_seconds
    from newtoncarry.logging import policy_metrics, read_columns
    from newtoncarry.mdp.metrics import DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS

    with open(os.path.join(policy_dir, "policy.json")) as f:
        progress = json.load(f)["progress"]
    walked = ""
    log = policy_metrics(policy_dir)
    if log is not None:
        cols = read_columns(log, [XY_RMSE, XY_RMSE_MOTIONLESS, DISTANCE_RATIO])
        last = {k: next((v for v in reversed(vs) if math.isfinite(v)), math.nan) for k, vs in cols.items()}
        if math.isfinite(last[XY_RMSE]):
            walked = (f"; last logged episodes: xy RMSE {last[XY_RMSE]:.3f} m/s (motionless "
                      f"{last[XY_RMSE_MOTIONLESS]:.3f}), distance ratio {last[DISTANCE_RATIO]:.2f}")
        else:
            walked = "; no episode has ended yet, so the log has no walking metrics"
    loop_s = calls_loop_seconds(progress)
    return (f"wrote {policy_dir} ({progress['samples_total'] / 1e6:.2f} M samples; {loop_s / 60:.1f} min of "
            f"training iterations, {progress['wall_s_total'] / 60:.1f} in all){walked}\n"
            f"next: python -m scenarios.play --policy {policy_dir} --command 0.5 0 0 --seconds 10\n"
            f"      python -m eval.walking --policy {policy_dir} --worlds 16")


def main(argv=None):
    started = time.perf_counter()
    args = parse_args(argv)
    warnings.formatwarning = one_line_warning
    join_processes(args)
    from algos import guards, recipes
    from algos.policy_file import PolicyFileError
    from algos.run import RunSpec, prepare_run, train_run
    from newtoncarry.overrides import parse_overrides

    if args.list_recipes:
        for r in recipes.RECIPES.values():
            print(f"{r.name:18s} {len(r.stages)} stage(s), W = {r.envs}: {r.summary}")
        return None
    command = "python -m scenarios.train " + " ".join(sys.argv[1:] if argv is None else argv)
    options = dict(seed=args.seed, checkpoint_every=args.checkpoint_every, device=args.device, gpus=args.gpus,
                   policy_out=(args.policy_out,) if args.policy_out else ())
    try:
        overrides = parse_overrides(args.overrides)
        ppo_overrides = parse_overrides(args.ppo_overrides, "--ppo-set")
        recipe = recipe_of(args)
        if recipe is not None:
            state = recipes.train_recipe(recipe, args.out, envs=args.envs, resume=args.resume, overrides=overrides,
                                         ppo_overrides=ppo_overrides, time_budget_s=args.time_budget,
                                         started=started, command=command, continue_from=args.init_from,
                                         report_every=args.report_every or 10, **options)
            stages = ", ".join(f"{s['name']} {s['samples'] / 1e6:.1f} M ({s['ended_by'] or 'cut'})"
                               for s in state["stages"])
            print(f"recipe {recipe.name}: {'complete' if state['complete'] else 'stopped'} after {stages}")
            if not state["complete"]:
                print(f"go on with: python -m scenarios.train --out {args.out} --resume")
            print(summary(os.path.join(args.out, "policy")))
            return state
        spec = RunSpec(out=args.out, envs=args.envs or 8, iterations=40 if args.iterations is None else args.iterations,
                       robots=None if args.robots is None else tuple(args.robots), terrain=args.terrain,
                       terrain_levels=args.terrain_levels, policy_arch=args.policy_arch,
                       encoder=args.encoder or "per_robot", overrides=overrides, ppo_overrides=ppo_overrides,
                       resume=args.resume, init_from=args.init_from, init_actor_only=args.init_actor_only,
                       time_budget_s=args.time_budget, report_every=args.report_every, command=command, **options)
        run = prepare_run(spec)
        for field, (theirs, ours) in run.changes.items():
            print(f"--init-from: {field} is {ours} in this run (the policy's: {theirs})")
        state, history = train_run(run, started=started)
    except (ValueError, PolicyFileError) as e:
        raise SystemExit(f"scenarios.train: {e}") from None
    except (guards.TrainingDiverged, guards.OutOfDeviceMemory) as e:
        raise SystemExit(f"scenarios.train: {e}") from None
    from algos.distributed import is_lead

    if is_lead():  # process 0 wrote the policy
        print(summary(os.path.join(args.out, "policy")))
    return state, history


if __name__ == "__main__":
    main()
