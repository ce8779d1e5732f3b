"""Keep a trained policy in the tree: the policy folder a GPU call returns (``scenarios.train
--policy-out``), copied with a compact, gzipped ``metrics.csv.gz``, its ``scenario.json`` and its
learning curve, and the training's last iterations printed per team size.

    python -m scenarios.keep_policy /work/.device/7/set_mixed policies/set_mixed \
        [--title "..."] [--tail 20]

A mixed-size run logs every term under each size's prefix (408 columns for N = 2, 4, 6); the
kept file has every pooled column and, per size, only the columns the learning curve and the
evaluations read (:data:`PER_SIZE_KEPT`), so a policy costs the tree less.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import os
import re
import shutil

PER_SIZE_KEPT = ("walk/", "episode/length_s", "episode/mean_tracking", "episode/termination", "train/entropy",
                 "done", "counters/nan_resets", "swing")
"""Prefixes (after ``n<N>/``) of a team size's own columns that are kept; its reward terms go."""

TAIL_PRINTED = ("walk/xy_vel_rmse", "walk/xy_vel_rmse_motionless", "walk/yaw_rate_rmse", "walk/yaw_rate_rmse_motionless",
                "walk/distance_ratio", "episode/length_s@done")

_SIZE_COLUMN = re.compile(r"n\d+/(.*)")


def kept_columns(header: list[str]) -> list[str]:
    """The pooled columns and each size's :data:`PER_SIZE_KEPT` ones, in the log's order."""
    def keep(name: str) -> bool:
        own = _SIZE_COLUMN.fullmatch(name)
        return own is None or own.group(1).startswith(PER_SIZE_KEPT)

    return [n for n in header if keep(n)]


def write_compact_metrics(source: str, dest: str) -> int:
    """Copy the log ``source`` (plain or gzipped) to the gzipped ``dest`` with :func:`kept_columns`
    only; the number of columns kept. The gzip header carries no time, so the same log gives the
    same bytes."""
    from newtoncarry.logging import open_metrics

    with open_metrics(source) as f:
        reader = csv.DictReader(f)
        names = kept_columns(reader.fieldnames or [])
        rows = list(reader)
    with open(dest, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as packed, \
            io.TextIOWrapper(packed, newline="") as f:
        writer = csv.DictWriter(f, names, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return len(names)


def scenario_arguments(policy) -> dict:
    """``scenario.json`` of the policy's training run: its scenario, with every team size of a
    mixed-size run (``newtoncarry.scenario.load_scenario`` builds the smallest's config)."""
    sizes = policy.team_sizes
    return policy.scenario | {"robots": sizes if len(sizes) > 1 else sizes[0]}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a policy folder (policy.json, policy.msgpack, metrics.csv)")
    p.add_argument("dest", help="where to keep it, e.g. policies/training/<name>")
    p.add_argument("--title", default=None, help="the learning curve's title (default: the policy, its samples and runs)")
    p.add_argument("--tail", type=int, default=20, help="last iterations whose medians are printed")
    args = p.parse_args(argv)

    from algos.policy_file import PolicyFileError, load_policy
    from eval.training_log import training_tail
    from newtoncarry.logging import METRICS_FILES, policy_metrics
    from newtoncarry.mdp.metrics import team_size_prefix
    from paper_figs import learning_curve

    from newtoncarry.scenario import SCENARIO_FILE, save_scenario

    try:
        policy = load_policy(args.source)
    except PolicyFileError as e:
        p.error(str(e))
    metrics = policy_metrics(args.source)
    if metrics is None:
        p.error(f"{args.source} has no metrics.csv")
    os.makedirs(args.dest, exist_ok=True)
    for name in ("policy.json", "policy.msgpack"):
        shutil.copyfile(os.path.join(args.source, name), os.path.join(args.dest, name))  # not the mode: read-only
    kept = os.path.join(args.dest, METRICS_FILES[0])
    columns = write_compact_metrics(metrics, kept)
    if os.path.exists(os.path.join(args.source, SCENARIO_FILE)):
        shutil.copyfile(os.path.join(args.source, SCENARIO_FILE), os.path.join(args.dest, SCENARIO_FILE))
    else:
        save_scenario(args.dest, **scenario_arguments(policy))
    learning_curve.main([args.dest, "--out", os.path.join(args.dest, "learning_curve.png"),
                         *(["--title", args.title] if args.title else [])])  # the whole history, its runs marked
    sizes = policy.team_sizes
    prefixes = {"all sizes": ""} | ({f"N = {n}": team_size_prefix(n) for n in sizes} if len(sizes) > 1 else {})
    tails = {label: training_tail(kept, args.tail, prefix) for label, prefix in prefixes.items()}
    print(f"kept {args.dest}: {columns} metrics columns; medians of the last {args.tail} iterations:")
    for label, prefix in prefixes.items():
        print(f"  {label}: " + ", ".join(f"{k} {tails[label][prefix + k]:.3f}" for k in TAIL_PRINTED))
    pooled = tails["all sizes"]
    print(f"  {pooled['perf/samples_per_s']:.0f} samples/s, rollout {pooled['perf/rollout_time_s']:.2f} s, "
          f"update {pooled['perf/update_time_s']:.2f} s, peak {pooled['perf/peak_memory_gb']:.1f} GB")
    return {"columns": columns, "tails": tails}


if __name__ == "__main__":
    main()
