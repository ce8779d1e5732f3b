"""Side-by-side training recipes on one device: the A/B runs behind the defaults.

    python -m eval.studies.recipe_ab --arms recipe table3 --robots 2 --envs 2048 --budget 420 \
        --out runs/ab --export DIR [--eval-worlds 256] [--json docs/results/recipe/ab.json] \
        [--parallel K] [--init-from POLICY] [--init-from ARM=POLICY] [--init-actor-only] [--resume] [--set PATH=VALUE] \
        [--ppo-set PATH=VALUE] [--eval-set PATH=VALUE]

Each arm is one ``scenarios.train`` process with its own ``--set`` / ``--ppo-set`` changes
(:data:`ARMS`) after those given for every arm, started together (at most ``--parallel`` at once)
from the same seed on the same device, each stopping after ``--budget`` seconds. Every minute
each arm's compact policy, metrics and log are packed into ``--export/<arm>.tgz`` (so a run cut
off still returns them); a failed arm's row names the error at the end of its log. The table
gives each arm's walking metrics over its last ``--tail`` training iterations (stochastic
policy, training commands) and, unless ``--eval-worlds 0``, the deterministic
evaluation of ``eval.walking`` (top-level commands, 30 s, on the policy's terrain with the
``--eval-set`` changes); it is written as JSON and markdown. ``--resume`` continues each arm from
the last checkpoint in its ``--out`` folder (an A/B longer than one process may run; an arm
without one starts from ``--init-from``). ``--init-from ARM=POLICY`` starts that
arm from its own policy (to continue each arm's own line), the others from the plain
``--init-from POLICY``. ``--from-runs DIR`` skips the
training and builds the table from the arms' folders there (the unpacked ``.tgz`` files), for
example to evaluate GPU-trained arms on the CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tarfile
import time

from eval.training_log import training_tail

#: name -> (EnvConfig overrides, PPOConfig overrides) relative to the defaults. What each arm's
#: A/B found, with its numbers and files: docs/results/README.md. ``critic_shared``, ``bf16``,
#: ``bf16_cnn`` and ``banded`` are today's defaults: from scratch they train as ``recipe`` does.
ARMS: dict[str, tuple[dict, dict]] = {
    "recipe": ({}, {}),
    # Table III as written, with the choices made before the recipe (curriculum from level 0,
    # 0.5 s air time, sums over robots, one arm/leg action scale, std 0.25, raw scan, normalized).
    "table3": ({"rewards.lin_vel_xy": 0, "rewards.lin_vel_x": 1, "rewards.lin_vel_y": 1, "rewards.ang_vel_z": 1,
                "rewards.tracking_sigma": 1, "rewards.feet_air_time_target": 0.5,
                "rewards.per_robot_reduction": "sum", "commands.curriculum": "true", "commands.min_lin_speed": 0,
                "arm_action_scale": 0.5, "height_scan_offset": 0, "height_scan_scale": 1, "height_scan_clip": 2},
               {"init_log_std": math.log(0.25), "normalize_keys": "proprio,height_scan"}),
    "std0.25": ({}, {"init_log_std": math.log(0.25)}),
    "std1": ({}, {"init_log_std": 0.0}),
    "sigma1": ({"rewards.tracking_sigma": 1}, {}),
    "curriculum": ({"commands.curriculum": "true"}, {}),
    "iters10": ({"model.sim.iterations": 10}, {}),
    # a lower solver cap: a faster step against more falls under it (docs/throughput.md, "The settings")
    "iters6": ({"model.sim.iterations": 6, "model.sim.ls_iterations": 6}, {}),
    # levers for the 10 cm cells and for N = 4
    "feet_clearance": ({"rewards.feet_clearance": -2}, {}),
    "ratio_per_robot": ({}, {"ratio_per_robot": "true"}),
    # against an entropy that rises while the walking bar stands still (eval.diagnose.reward_signal
    # shows how often sampled actions clip the tracking reward to zero)
    "ent_coef0.0025": ({}, {"ent_coef": 0.0025}),
    # the bonus sums over 16 N action dimensions: at N = 4 half the coefficient is N = 2's bonus per team
    "ent_coef0.005": ({}, {"ent_coef": 0.005}),
    # a narrower tracking kernel pays more for closing the along-command error (a team too slow);
    # a fall then costs little against it, hence the arm with a larger termination penalty
    "sigma0.1": ({"rewards.tracking_sigma": 0.1}, {}),
    "sigma0.15": ({"rewards.tracking_sigma": 0.15}, {}),
    "sigma0.1_termination100": ({"rewards.tracking_sigma": 0.1, "rewards.termination": -100}, {}),
    # the critic on the actor's scan latents: half the update's CNN work (docs/design.md,
    # "Networks"); from a policy with its own critic CNNs the critic starts fresh
    "critic_on_actor": ({}, {"critic_scan": "actor"}),
    # the same, but the value loss trains the shared CNN too, so the critic can shape the features
    "critic_shared": ({}, {"critic_scan": "shared"}),
    # a trained actor's fresh critic trained alone first, so that its early values do not unlearn the actor
    "critic_warmup": ({}, {"critic_warmup_iterations": 50}),
    # bf16 matmul inputs, float32 accumulation and parameters: a faster update; does it learn as well?
    "bf16": ({}, {"matmul_dtype": "bfloat16"}),
    # and bf16 activations in the height-scan CNNs (fewer bytes moved)
    "bf16_cnn": ({}, {"matmul_dtype": "bfloat16", "cnn_dtype": "bfloat16"}),
    # those bf16 CNNs with banded row matmuls in place of im2col: no 9-fold patches in memory
    "banded": ({}, {"matmul_dtype": "bfloat16", "cnn_dtype": "bfloat16", "conv_impl": "banded"}),
    # the hinges' CONNECT rows at MuJoCo's default time constant, 0.02 s, against the default 0.01
    # (2 dt), which keeps the hinge error lower
    "hinge_mujoco": ({"model.sim.hinge_solref": "0.02,1"}, {}),
}


def train_command(arm: str, args, out: str) -> list[str]:
    env_set, ppo_set = ARMS[arm]
    cmd = [sys.executable, "-m", "scenarios.train", "--robots", str(args.robots), "--terrain", args.terrain,
           "--envs", str(args.envs), "--iterations", "1000000", "--time-budget", str(args.budget),
           "--out", out, "--seed", str(args.seed), "--checkpoint-every", str(args.checkpoint_every),
           "--report-every", "10"]
    if args.device:
        cmd += ["--device", args.device]
    if args.init_from_of.get(arm):
        cmd += ["--init-from", args.init_from_of[arm]] + (["--init-actor-only"] if args.init_actor_only else [])
    if args.resume:
        cmd += ["--resume"]
    # the changes common to every arm first: train applies them in order, so the arm's own win
    for item in args.overrides:
        cmd += ["--set", item]
    for item in args.ppo_overrides:
        cmd += ["--ppo-set", item]
    for k, v in env_set.items():
        cmd += ["--set", f"{k}={v}"]
    for k, v in ppo_set.items():
        cmd += ["--ppo-set", f"{k}={v}"]
    return cmd


def check_arms(args) -> None:
    """Every arm's changes, and the evaluation's, name real config fields with values they take
    (the PPO side validated as ``scenarios.train`` validates it), and every ``--init-from``
    policy is one this team size can start from: one ``SystemExit`` line before any training
    starts, instead of each arm's process failing on its own."""
    from algos.policy_file import PolicyFileError, load_policy
    from algos.ppo_config import validate_ppo_config
    from newtoncarry.overrides import parse_overrides
    from newtoncarry.scenario import scenario
    from algos.ppo_config import resolve_ppo_config as ppo_config
    from algos.run import check_init_policy

    for path in sorted({p for p in args.init_from_of.values() if p}):
        try:  # a policy for another N fails in its arm's process only after the arms before it trained
            check_init_policy(load_policy(path), [args.robots])
        except PolicyFileError as e:
            raise SystemExit(f"eval.studies.recipe_ab: --init-from: {e}") from None
        except ValueError as e:  # the message names --init-from
            raise SystemExit(f"eval.studies.recipe_ab: {e}") from None
    common_env = parse_overrides(args.overrides)
    common_ppo = parse_overrides(args.ppo_overrides, "--ppo-set")
    try:
        scenario(robots=args.robots, terrain=args.terrain, overrides=args.eval_conditions)
        for arm in args.arms:
            env_set, ppo_set = ARMS[arm]
            scenario(robots=args.robots, terrain=args.terrain,
                     overrides=common_env | {k: str(v) for k, v in env_set.items()})
            validate_ppo_config(ppo_config(args.envs, "per_robot", common_ppo | {k: str(v) for k, v in ppo_set.items()}))
    except ValueError as e:
        raise SystemExit(f"eval.studies.recipe_ab: {e}") from None


def pack(arm: str, run_dir: str, export: str) -> None:
    """``export/<arm>.tgz`` with the arm's policy, metrics and log (written atomically)."""
    tmp = os.path.join(export, f".{arm}.tgz.tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        for name in ("policy", "metrics.csv", "train.log", "scenario.json", "config.json"):
            path = os.path.join(run_dir, name)
            if os.path.exists(path):
                tar.add(path, arcname=os.path.join(arm, name))
    os.replace(tmp, os.path.join(export, f"{arm}.tgz"))


def init_from_of(items: list[str], arms: list[str]) -> dict:
    """``--init-from`` items -> the policy each arm starts from: ``ARM=POLICY`` for that arm, a
    plain ``POLICY`` for every other (at most one); an arm with neither starts fresh."""
    default, own = None, {}
    for item in items:
        arm, sep, path = item.partition("=")
        if sep and arm in ARMS:
            if arm not in arms:
                raise SystemExit(f"eval.studies.recipe_ab: --init-from {item}: {arm} is not one of --arms ({' '.join(arms)})")
            own[arm] = path
        elif default is None:
            default = item
        else:
            raise SystemExit(f"eval.studies.recipe_ab: --init-from {item}: a second policy for every arm "
                             f"(after {default}); name its arm: --init-from ARM={item}")
    return {arm: own.get(arm, default) for arm in arms}


def train_arms(args, run_dirs: dict, export: str, command=train_command) -> dict:
    """Train every arm as its own process on one device, at most ``args.parallel`` at once (the
    next starts when one ends); pack each into ``export`` every minute and at the end. Returns
    each arm's exit code."""
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
    waiting, running, returncodes = list(run_dirs), {}, {}
    packed = time.time()
    while waiting or running:
        while waiting and len(running) < (args.parallel or len(run_dirs)):
            arm = waiting.pop(0)
            os.makedirs(run_dirs[arm], exist_ok=True)
            log = open(os.path.join(run_dirs[arm], "train.log"), "a" if args.resume else "w")
            running[arm] = (subprocess.Popen(command(arm, args, run_dirs[arm]), stdout=log,
                                             stderr=subprocess.STDOUT, env=env), log)
        time.sleep(0.5)
        for arm, (proc, log) in list(running.items()):
            if proc.poll() is not None:
                log.close()
                pack(arm, run_dirs[arm], export)
                returncodes[arm] = proc.returncode
                del running[arm]
        if time.time() - packed > 60:
            packed = time.time()
            for arm in running:
                pack(arm, run_dirs[arm], export)
    return returncodes


def failure_line(log_path: str) -> str:
    """The last line of a failed arm's log that names an error (a traceback's last line), with a
    hint when the arms did not fit on the device together."""
    try:
        with open(log_path, errors="replace") as f:
            lines = [ln.strip() for ln in f.read().replace("\r", "\n").splitlines() if ln.strip()]
    except OSError:
        return "no train.log"
    errors = [ln for ln in lines if "Error" in ln or "Exception" in ln or ln.startswith("eval.") or
              ln.startswith("scenarios.")]
    line = (errors or lines or ["empty train.log"])[-1][:300]
    if "RESOURCE_EXHAUSTED" in line or "Out of memory" in line:
        line += " (the arms did not fit on the device at once: --parallel K trains at most K together)"
    return line


def arm_row(arm: str, run_dir: str, returncode, args) -> dict:
    """One arm's table row: its training tail and, unless ``--eval-worlds 0``, the deterministic
    evaluation of its policy (``eval.walking``, top-level commands, 30 s)."""
    from algos.policy_file import PolicyFileError, load_policy
    from eval.walking import eval_overrides, evaluate
    from eval.rollout import policy_env

    row = {"arm": arm, "set": ARMS[arm][0], "ppo_set": ARMS[arm][1], "returncode": returncode}
    if args.init_from_of.get(arm):
        row["init_from"] = args.init_from_of[arm]
        row["init_actor_only"] = args.init_actor_only
    if returncode:
        row["failed"] = failure_line(os.path.join(run_dir, "train.log"))
    metrics_csv = os.path.join(run_dir, "metrics.csv")
    row["train"] = training_tail(metrics_csv, args.tail) if os.path.exists(metrics_csv) else {}
    try:
        if args.eval_worlds > 0:
            policy = load_policy(os.path.join(run_dir, "policy"))
            eval_env = policy_env(policy, args.eval_worlds, args.device, eval_overrides(args.eval_conditions))
            row["eval"] = evaluate(policy, eval_env, 30.0, seed=args.seed)
    except (PolicyFileError, ValueError) as e:
        row["error"] = str(e)
    print(json.dumps(row), flush=True)
    return row


def markdown_table(rows: list[dict]) -> str:
    nan = float("nan")
    head = ("| arm | iterations | samples | train xy RMSE [m/s] | motionless | train yaw RMSE [rad/s] | motionless "
            "| distance ratio | episode [s] | eval xy RMSE | of it along the command | eval motionless | eval yaw RMSE "
            "| eval survival |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        t, e = r.get("train", {}), r.get("eval", {})
        lines.append(
            f"| {r['arm']} | {t.get('iterations', 0)} | {t.get('samples', 0) / 1e6:.1f} M "
            f"| {t.get('walk/xy_vel_rmse', nan):.3f} | {t.get('walk/xy_vel_rmse_motionless', nan):.3f} "
            f"| {t.get('walk/yaw_rate_rmse', nan):.3f} | {t.get('walk/yaw_rate_rmse_motionless', nan):.3f} "
            f"| {t.get('walk/distance_ratio', nan):.2f} | {t.get('episode/length_s@done', nan):.1f} "
            f"| {e.get('xy_vel_rmse', nan):.3f} | {e.get('xy_vel_rmse_along', nan):.3f} "
            f"| {e.get('xy_vel_rmse_motionless', nan):.3f} | {e.get('yaw_rate_rmse', nan):.3f} "
            f"| {e.get('survival', nan):.3f} |\n")
    failed = [f"\n{r['arm']} failed: {r['failed']}\n" for r in rows if r.get("failed")]
    return head + "".join(lines) + "".join(failed)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arms", nargs="+", default=["recipe", "table3"], choices=sorted(ARMS))
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--terrain", default="flat")
    p.add_argument("--envs", type=int, default=2048)
    p.add_argument("--budget", type=float, default=420.0, help="[s] training time of each arm")
    p.add_argument("--parallel", type=int, default=None, metavar="K",
                   help="train at most K arms at once (default: all, which may not fit in the device's memory; "
                        "the call then takes ceil(arms / K) budgets)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--init-from", action="append", default=[], metavar="[ARM=]POLICY",
                   help="the policy every arm starts from; ARM=POLICY: that arm's own (repeatable)")
    p.add_argument("--init-actor-only", action="store_true",
                   help="every arm takes only the --init-from policy's actor and normalizer (a fresh critic)")
    p.add_argument("--resume", action="store_true", help="continue each arm from its last checkpoint in --out")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="an EnvConfig change for every arm (before the arm's own)")
    p.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                   help="a PPOConfig change for every arm (before the arm's own)")
    p.add_argument("--eval-set", action="append", default=[], metavar="PATH=VALUE", dest="eval_overrides",
                   help="an EnvConfig change for the deterministic evaluation (e.g. the bar's terrain)")
    p.add_argument("--out", default="runs/ab")
    p.add_argument("--export", default=None, help="folder for the packed arms and the table (e.g. $OUT)")
    p.add_argument("--eval-worlds", type=int, default=256, help="0: no deterministic evaluation")
    p.add_argument("--tail", type=int, default=20, help="training iterations averaged for the table")
    p.add_argument("--device", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--from-runs", default=None, metavar="DIR",
                   help="no training: the table from DIR/<arm>/ (an earlier --out, or the unpacked --export files)")
    p.add_argument("--training-device", default=None, help="recorded with --from-runs: where the arms trained")
    args = p.parse_args(argv)
    if args.parallel is not None and args.parallel < 1:
        raise SystemExit(f"eval.studies.recipe_ab: --parallel {args.parallel}: at least 1 arm at once")
    from newtoncarry.overrides import parse_overrides

    args.eval_conditions = parse_overrides(args.eval_overrides, "--eval-set")
    args.init_from_of = init_from_of(args.init_from, args.arms)
    if args.init_actor_only and not any(args.init_from_of.values()):
        raise SystemExit("eval.studies.recipe_ab: --init-actor-only: needs --init-from (the policy whose actor to take)")
    if not args.from_runs:
        check_arms(args)
    export = args.export or args.out
    os.makedirs(export, exist_ok=True)

    run_dirs = {arm: os.path.join(args.from_runs or args.out, arm) for arm in args.arms}
    returncodes = {arm: None for arm in args.arms} if args.from_runs else train_arms(args, run_dirs, export)
    rows = [arm_row(arm, run_dirs[arm], returncodes[arm], args) for arm in args.arms]
    from eval.provenance import command_line, device_name, versions, write_json

    result = {"command": command_line("eval.studies.recipe_ab", argv), "arms": rows}
    result.update(device=device_name(args.device), versions=versions())
    if args.training_device:
        result["training_device"] = args.training_device
    write_json(os.path.join(export, "ab.json"), result)
    if args.json:
        write_json(args.json, result)
    with open(os.path.join(export, "ab.md"), "w") as f:
        f.write(markdown_table(rows))
    print(markdown_table(rows))
    return result


if __name__ == "__main__":
    main()
