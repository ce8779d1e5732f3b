"""Sweep the benchmark over team sizes and world counts, then plot it.

    python -m eval.perf.sweep --robots 2 4 6 --worlds 512 2048 8192 --out docs/results [--sections physics,mujoco_warp]
    python -m eval.perf.sweep --robots 2 4 6 --worlds 2048 4096 8192 --sections ppo --out docs/results/sweep_training_h100
        [--skip-existing] [--timeout S] [--memory-budget-gb 20] [--ppo-set network.matmul_dtype=bfloat16 ...]
    python -m eval.perf.sweep --plot-only --out DIR

Each point runs ``eval.perf.bench`` in its own process (so that GPU memory and compiled
graphs of one point cannot affect the next) and writes ``bench_n{N}_w{W}.json``; the
plot ``sweep.png`` shows world-steps/s of each section against W, one line per N, and,
where the runs have them, training samples/s (the ``ppo`` section) and peak device memory.
With training results, ``sweep.md`` and ``sweep.json`` tabulate each point and name, per N,
the W with the most samples/s within the memory budget (``recommendations``: throughput only;
which W learns fastest is a learning A/B's question).

``--ppo-set`` items go to every point's ppo section, and the table shows each point's; settings
that differ by W (``gradient_chunks=2`` where the update would not fit) are a second sweep into
the same folder. ``--skip-existing`` and ``--timeout`` let a sweep be split over calls of a time-limited
machine: a point whose process times out or exits non-zero leaves ``bench_n{N}_w{W}.err``
(its one-line reason, shown in the table) and the sweep goes on.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess
import sys

from eval.figures import save_figure

_POINT = re.compile(r"bench_n(\d+)_w(\d+)\.(?:json|err)$")


def _load(out_dir: str):
    """The readable bench JSONs of ``out_dir`` and ``{(N, W): reason}`` for points without one."""
    runs, notes = [], {}
    for path in sorted(glob.glob(os.path.join(out_dir, "bench_n*_w*.err"))):
        if m := _POINT.search(path):
            notes[tuple(map(int, m.groups()))] = open(path).read().strip()
    for path in sorted(glob.glob(os.path.join(out_dir, "bench_n*_w*.json"))):
        try:
            runs.append(json.load(open(path)))
        except ValueError as exc:  # a truncated file must not take the plot and the table with it
            if m := _POINT.search(path):
                notes[tuple(map(int, m.groups()))] = f"unreadable {os.path.basename(path)}: {exc}"
    return runs, notes


def _memory_gb(run: dict) -> float | None:
    """JAX's and Warp's peaks added (they allocate separately on one GPU); None where unreported."""
    peaks = run.get("memory") or {}
    return sum(peaks.values()) / 1e9 if peaks else None


def plot(out_dir: str, memory_budget_gb: float = 20.0) -> str | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    runs, _ = _load(out_dir)
    sections = [s for s in ("physics", "mujoco_warp", "mjx") if any("world_steps_per_s" in r.get(s, {}) for r in runs)]
    has_ratio = any("physics_over_mujoco_warp" in r.get("ratios", {}) for r in runs)
    has_training = any("samples_per_s" in r.get("ppo", {}) for r in runs)
    has_memory = any(_memory_gb(r) is not None for r in runs)
    panels = len(sections) + has_ratio + has_training + has_memory
    if not panels:
        return None
    fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 3.5), squeeze=False)
    axes = list(axes[0])
    worlds = sorted({r["worlds"] for r in runs})

    def series(n, value):
        return sorted((r["worlds"], value(r)) for r in runs if r["robots"] == n and value(r) is not None)

    def draw(ax, value, title, ylabel, log_y=True):
        for n in sorted({r["robots"] for r in runs}):
            pts = series(n, value)
            if pts:
                ax.plot(*zip(*pts), marker="o", label=f"N = {n}")
        ax.set(xscale="log", xlabel="worlds W", ylabel=ylabel, title=title)
        if log_y:
            ax.set_yscale("log")
        ax.set_xticks(worlds, [str(w) for w in worlds])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.grid(alpha=0.3, which="both")
        ax.legend()

    for section in sections:
        draw(axes.pop(0), lambda r, s=section: r.get(s, {}).get("world_steps_per_s"), section, "world-steps/s")
    if has_ratio:
        ax = axes.pop(0)
        draw(ax, lambda r: r.get("ratios", {}).get("physics_over_mujoco_warp"), "newtoncarry / raw MuJoCo Warp",
             "speed ratio", log_y=False)
        ax.axhline(0.95, color="gray", ls="--", lw=1)
        ax.text(worlds[0], 0.955, "target 0.95", fontsize=8, color="gray")
    failed = [r for r in runs if "error" in r.get("ppo", {})]
    if has_training:
        ax = axes.pop(0)
        draw(ax, lambda r: r.get("ppo", {}).get("samples_per_s"), "training", "samples/s", log_y=False)
        ax.set_ylim(0, 1.1 * ax.get_ylim()[1])  # from zero, so that the lines' ratios read off the plot
    if has_memory:
        ax = axes.pop(0)
        # a failed point's peak is what it held when it failed, not what it needed: a cross, off the line
        draw(ax, lambda r: None if "error" in r.get("ppo", {}) else _memory_gb(r), "peak memory [GB]",
             "GB (JAX + Warp)", log_y=False)
        for r in failed:
            if (gb := _memory_gb(r)) is not None:
                ax.plot(r["worlds"], gb, "x", color="red", ms=9, mew=2)
                ax.annotate(f"N = {r['robots']} failed", (r["worlds"], gb), textcoords="offset points",
                            xytext=(-6, 6), ha="right", fontsize=8, color="red")
        ax.axhline(memory_budget_gb, color="gray", ls="--", lw=1)
        ax.set_ylim(0, max(1.1 * ax.get_ylim()[1], 1.12 * memory_budget_gb))  # room for the labels
        ax.text(worlds[0], memory_budget_gb, f" budget {memory_budget_gb:g} GB", fontsize=8, color="gray",
                va="bottom")
    if runs:
        fig.suptitle(runs[0].get("device", ""), fontsize=9)
    return save_figure(fig, os.path.join(out_dir, "sweep.png"))


def _rows(runs, notes, points):
    """One row per (N, W) of ``points`` and of the files: the ppo section's numbers, or why none."""
    by_point = {(r["robots"], r["worlds"]): r for r in runs}
    rows = []
    for n, w in sorted(set(points) | set(by_point) | set(notes)):
        run = by_point.get((n, w), {})
        ppo = run.get("ppo", {})
        row = {"robots": n, "worlds": w, "status": "ok", "error": None,
               **{k: ppo.get(k) for k in ("samples_per_s", "rollout_s", "update_s", "update_share")},
               "peak_memory_gb": _memory_gb(run), "ppo_overrides": run.get("ppo_overrides", [])}
        if row["samples_per_s"] is None:
            # the bench's own error first, else the sweep's note (timeout, exit code), else what is missing
            row["status"] = "failed"
            row["error"] = (ppo.get("error") or ppo.get("skipped") or notes.get((n, w))
                            or ("no ppo section" if run else "no result file (process died?)"))
        rows.append(row)
    return rows


def _recommend(rows, budget_gb):
    """Per N, the W with the most samples/s among points within the budget (or whose memory is unknown)."""
    out = []
    for n in sorted({r["robots"] for r in rows}):
        ok = [r for r in rows if r["robots"] == n and r["status"] == "ok"]
        fits = [r for r in ok if r["peak_memory_gb"] is None or r["peak_memory_gb"] <= budget_gb]
        rec = {"robots": n, "worlds": None, "samples_per_s": None, "peak_memory_gb": None}
        if not ok:
            rec["note"] = "no successful training point"
        elif not fits:
            least = min(ok, key=lambda r: r["peak_memory_gb"])
            rec["note"] = (f"no point fits within {budget_gb:g} GB "
                           f"(smallest: {least['peak_memory_gb']:.1f} GB at W = {least['worlds']})")
        else:
            best = max(fits, key=lambda r: r["samples_per_s"])
            rec.update(worlds=best["worlds"], samples_per_s=best["samples_per_s"],
                       peak_memory_gb=best["peak_memory_gb"])
            rec["note"] = ("memory not reported: chosen on samples/s alone" if best["peak_memory_gb"] is None
                           else f"most samples/s within {budget_gb:g} GB")
        out.append(rec)
    return out


def write_table(out_dir: str, memory_budget_gb: float = 20.0, points=()) -> tuple[str, str] | None:
    """``sweep.md`` and ``sweep.json`` where any run has a ppo section (None otherwise). ``points``:
    the (N, W) the sweep asked for, so that a point whose process left no file shows as failed."""
    runs, notes = _load(out_dir)
    if not any("ppo" in r for r in runs):
        return None
    rows = _rows(runs, notes, points)
    recs = _recommend(rows, memory_budget_gb)
    device = ", ".join(sorted({r["device"] for r in runs if r.get("device")})) or "unknown device"
    json_path, md_path = os.path.join(out_dir, "sweep.json"), os.path.join(out_dir, "sweep.md")
    with open(json_path, "w") as f:
        json.dump({"device": device, "memory_budget_gb": memory_budget_gb, "rows": rows, "recommendations": recs},
                  f, indent=2)

    def fmt(value, spec):
        return "-" if value is None else format(value, spec)

    with_overrides = any(r["ppo_overrides"] for r in rows)
    lines = [f"# Training sweep: {device}", "",
             "One PPO iteration per point (`eval.perf.bench` ppo section); peak memory is JAX's plus Warp's.", "",
             "| N | W | samples/s | rollout s | update s | update share | peak memory GB |"
             + (" PPO overrides |" if with_overrides else ""),
             "|---:|---:|---:|---:|---:|---:|---:|" + ("---|" if with_overrides else "")]
    for r in rows:
        mem = fmt(r["peak_memory_gb"], ".2f")
        if r["status"] == "ok":
            cells = [fmt(r["samples_per_s"], ",.0f"), fmt(r["rollout_s"], ".3f"), fmt(r["update_s"], ".3f"),
                     fmt(r["update_share"], ".2f"), mem]
        else:  # one cell for the reason, kept to one table line
            reason = " ".join(str(r["error"]).split()).replace("|", "\\|")
            cells = ["failed: " + (reason[:200] + " ..." if len(reason) > 200 else reason), "", "", "", mem]
        if with_overrides:
            cells.append(" ".join(f"`{o}`" for o in r["ppo_overrides"]) or "none")
        lines.append(f"| {r['robots']} | {r['worlds']} | " + " | ".join(cells) + " |")
    lines += ["", f"## Fastest W per N (peak memory <= {memory_budget_gb:g} GB)", "",
              "Samples/s, not learning: a larger W is a larger PPO batch, and with Table IV's four minibatches "
              "W = 8192 learned 4x less per sample than W = 2048 (run 13, `docs/throughput.md`, \"Picking W\").", ""]
    for rec in recs:
        if rec["worlds"] is None:
            lines.append(f"- N = {rec['robots']}: none ({rec['note']})")
        else:
            lines.append(f"- N = {rec['robots']}: W = {rec['worlds']} ({rec['samples_per_s']:,.0f} samples/s, "
                         f"{fmt(rec['peak_memory_gb'], '.1f')} GB; {rec['note']})")
    with open(md_path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return md_path, json_path


def _run_point(cmd, path, timeout):
    """One point's process; a timeout or a non-zero exit prints one line and leaves its reason in ``.err``."""
    err = path[:-len(".json")] + ".err"
    name = os.path.basename(path)
    try:
        rc = subprocess.run(cmd, check=False, timeout=timeout).returncode
        reason = None if rc == 0 else f"exit code {rc}"
    except subprocess.TimeoutExpired:
        reason = f"timed out after {timeout:g} s"
    if reason is None:
        if os.path.exists(err):
            os.remove(err)
        return
    print(f"[sweep] {name}: {reason}", flush=True)
    with open(err, "w") as f:
        f.write(reason + "\n")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=None, help="default 2 4 6 (plot-only: those on file)")
    p.add_argument("--worlds", type=int, nargs="+", default=None,
                   help="default 512 2048 8192 (plot-only: those on file)")
    p.add_argument("--out", default="docs/results")
    p.add_argument("--device", default="cuda")
    p.add_argument("--sections", default="physics,mujoco_warp")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--plot-only", action="store_true")
    p.add_argument("--skip-existing", action="store_true", help="skip points whose JSON exists (resume a sweep)")
    p.add_argument("--timeout", type=float, default=None, help="kill a point's process after this many seconds")
    p.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                   help="a PPOConfig override for every point's ppo section (repeatable), e.g. "
                   "network.matmul_dtype=bfloat16; each point's file and table row record them")
    p.add_argument("--memory-budget-gb", type=float, default=20.0,
                   help="the recommendation's limit on a point's peak memory")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if args.plot_only:  # the grid is what is on file unless asked for, so that only absent asked-for points fail
        runs, notes = _load(args.out)
        robots = args.robots or sorted({r["robots"] for r in runs} | {n for n, _ in notes})
        worlds = args.worlds or sorted({r["worlds"] for r in runs} | {w for _, w in notes})
    else:
        robots, worlds = args.robots or [2, 4, 6], args.worlds or [512, 2048, 8192]
        for n in robots:
            for w in worlds:
                path = os.path.join(args.out, f"bench_n{n}_w{w}.json")
                if args.skip_existing and os.path.exists(path):
                    print(f"[sweep] skip {os.path.basename(path)}: exists", flush=True)
                    continue
                cmd = [sys.executable, "-m", "eval.perf.bench", "--robots", str(n), "--worlds", str(w), "--device",
                       args.device, "--sections", args.sections, "--repeats", str(args.repeats), "--json", path,
                       *[a for item in args.ppo_overrides for a in ("--ppo-set", item)]]
                print("[sweep]", " ".join(cmd[1:]), flush=True)
                _run_point(cmd, path, args.timeout)
    path = plot(args.out, args.memory_budget_gb)
    print("[sweep] wrote", path or f"no plot (no results in {args.out})")
    tables = write_table(args.out, args.memory_budget_gb, [(n, w) for n in robots for w in worlds])
    if tables:
        print("[sweep] wrote", *tables)


if __name__ == "__main__":
    main()
