"""eval.perf.sweep on fake bench JSONs: the training and memory panels, the table and its per-N
recommendation, failed points, and the resumable, time-bounded sweep loop (no bench runs)."""

from __future__ import annotations

import glob
import json
import os
import re
import shutil
import struct
import subprocess

import eval.perf.sweep as sweep

GB = 1e9
DEVICE = "NVIDIA H100 80GB HBM3"
# (N, W): (samples/s, peak GB). N = 2: the largest W fits but is slower than W = 4096; N = 4: the
# fastest W is over the 20 GB budget; N = 6: W = 4096's update failed and W = 8192 left no file.
POINTS = {(2, 2048): (40e3, 10.0), (2, 4096): (60e3, 16.0), (2, 8192): (55e3, 19.0),
          (4, 2048): (30e3, 12.0), (4, 4096): (45e3, 18.0), (4, 8192): (70e3, 26.0),
          (6, 2048): (20e3, 15.0)}
OOM = "XlaRuntimeError: RESOURCE_EXHAUSTED: Out of memory allocating 21474836480 bytes | while running"


def bench_json(n, w, samples=None, gb=None, error=None, memory=True):
    run = {"command": "python -m eval.perf.bench", "robots": n, "worlds": w, "device": DEVICE}
    if error:
        run["ppo"] = {"error": error}
    elif samples is not None:
        roll, upd = 24 * w / samples * 0.6, 24 * w / samples * 0.4
        run["ppo"] = {"rollout_s": roll, "update_s": upd, "update_share": 0.4, "samples_per_s": samples}
    # JAX and Warp report separately; the sweep adds them
    run["memory"] = {"jax_peak_bytes": int(gb * GB * 0.75), "warp_peak_bytes": int(gb * GB * 0.25)} if memory else {}
    return run


def write(directory, run):
    path = os.path.join(directory, f"bench_n{run['robots']}_w{run['worlds']}.json")
    with open(path, "w") as f:
        json.dump(run, f)
    return path


def training_dir(tmp_path, memory=True):
    for (n, w), (samples, gb) in POINTS.items():
        write(tmp_path, bench_json(n, w, samples, gb, memory=memory))
    write(tmp_path, bench_json(6, 4096, gb=21.0, error=OOM, memory=memory))
    return tmp_path


def png_width(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">I", head[16:20])[0]


def panels(path):
    return round(png_width(path) / (4.5 * 110))  # the figure is 4.5 in a panel at 110 dpi


def test_training_sweep_plots_tabulates_and_recommends_best_within_budget(tmp_path):
    out = training_dir(tmp_path)
    sweep.main(["--plot-only", "--out", str(out)])
    png = out / "sweep.png"
    assert png.stat().st_size > 14_000 and panels(png) == 2  # training, peak memory (empty: 8 kB)
    table = json.loads((out / "sweep.json").read_text())
    assert table["device"] == DEVICE and table["memory_budget_gb"] == 20.0
    rows = {(r["robots"], r["worlds"]): r for r in table["rows"]}
    assert len(rows) == 9  # the 3 x 3 grid, the missing point included
    for point, (samples, gb) in POINTS.items():
        assert rows[point]["status"] == "ok" and rows[point]["samples_per_s"] == samples
        assert abs(rows[point]["peak_memory_gb"] - gb) < 1e-6
        assert abs(rows[point]["rollout_s"] + rows[point]["update_s"] - 24 * point[1] / samples) < 1e-9
    assert rows[(6, 4096)]["status"] == "failed" and rows[(6, 4096)]["error"] == OOM
    assert abs(rows[(6, 4096)]["peak_memory_gb"] - 21.0) < 1e-6  # its memory at failure is still shown
    assert rows[(6, 8192)]["status"] == "failed" and "no result file" in rows[(6, 8192)]["error"]
    assert rows[(6, 8192)]["peak_memory_gb"] is None
    recs = {r["robots"]: r for r in table["recommendations"]}
    assert recs[2]["worlds"] == 4096 and recs[2]["samples_per_s"] == 60e3  # not the largest W, 8192
    assert recs[4]["worlds"] == 4096 and abs(recs[4]["peak_memory_gb"] - 18.0) < 1e-6  # 8192 is over budget
    assert recs[6]["worlds"] == 2048
    md = (out / "sweep.md").read_text()
    assert f"# Training sweep: {DEVICE}" in md
    assert "| 2 | 4096 | 60,000 | 0.983 | 0.655 | 0.40 | 16.00 |" in md
    failed = next(line for line in md.splitlines() if line.startswith("| 6 | 4096 |"))
    assert "failed: XlaRuntimeError: RESOURCE_EXHAUSTED" in failed and "\\| while running" in failed
    assert len(re.findall(r"(?<!\\)\|", failed)) == 8  # the error's "|" escaped: still 7 cells
    assert "| 6 | 8192 | failed: no result file" in md
    assert "- N = 2: W = 4096 (60,000 samples/s, 16.0 GB" in md
    assert "- N = 4: W = 4096 (45,000 samples/s, 18.0 GB" in md


def test_budget_that_nothing_fits_and_unreported_memory_say_so(tmp_path):
    out = training_dir(tmp_path)
    sweep.main(["--plot-only", "--out", str(out), "--memory-budget-gb", "5"])
    recs = {r["robots"]: r for r in json.loads((out / "sweep.json").read_text())["recommendations"]}
    assert all(r["worlds"] is None for r in recs.values())
    assert recs[2]["note"] == "no point fits within 5 GB (smallest: 10.0 GB at W = 2048)"
    assert "- N = 4: none (no point fits within 5 GB (smallest: 12.0 GB at W = 2048))" in (out / "sweep.md").read_text()

    cpu = tmp_path / "cpu"
    cpu.mkdir()
    training_dir(cpu, memory=False)  # a CPU run's memory section is empty
    sweep.main(["--plot-only", "--out", str(cpu)])
    assert panels(cpu / "sweep.png") == 1  # training only: no memory panel
    table = json.loads((cpu / "sweep.json").read_text())
    assert all(r["peak_memory_gb"] is None for r in table["rows"])
    recs = {r["robots"]: r for r in table["recommendations"]}
    # on samples/s alone: N = 4's fastest W is now 8192
    assert (recs[2]["worlds"], recs[4]["worlds"], recs[6]["worlds"]) == (4096, 8192, 2048)
    assert all(r["note"] == "memory not reported: chosen on samples/s alone" for r in recs.values())


def test_physics_only_sweep_still_plots_without_a_table(tmp_path):
    committed = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "results",
                             "sweep_h100")
    files = glob.glob(os.path.join(committed, "bench_n*_w*.json"))
    assert len(files) == 9
    for path in files:
        shutil.copy(path, tmp_path)
    sweep.main(["--plot-only", "--out", str(tmp_path)])
    png = tmp_path / "sweep.png"
    # physics, mujoco_warp, the ratio and (the files report it) peak memory
    assert png.stat().st_size > 25_000 and panels(png) == 4  # an empty 4-panel figure: 13 kB
    assert not (tmp_path / "sweep.md").exists() and not (tmp_path / "sweep.json").exists()


def test_skip_existing_timeout_and_failed_exit_go_on(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run(cmd, check=False, timeout=None):
        point = int(cmd[cmd.index("--robots") + 1]), int(cmd[cmd.index("--worlds") + 1])
        calls.append((point, timeout, cmd))
        if point == (2, 4096):
            raise subprocess.TimeoutExpired(cmd, timeout)
        if point == (4, 2048):
            return subprocess.CompletedProcess(cmd, -9)  # killed, e.g. out of host memory: no file
        write(os.path.dirname(cmd[cmd.index("--json") + 1]), bench_json(*point, 1e3 * point[1] / point[0], 1.0))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(sweep.subprocess, "run", fake_run)
    existing = write(tmp_path, bench_json(2, 2048, 123.0, 2.0))
    args = ["--robots", "2", "4", "--worlds", "2048", "4096", "--sections", "ppo", "--out", str(tmp_path),
            "--timeout", "5"]
    sweep.main(args + ["--skip-existing"])
    assert [c[0] for c in calls] == [(2, 4096), (4, 2048), (4, 4096)]  # (2, 2048) exists
    assert all(t == 5.0 for _, t, _ in calls)
    cmd = calls[0][2]
    assert cmd[1:3] == ["-m", "eval.perf.bench"] and cmd[cmd.index("--sections") + 1] == "ppo"
    printed = capsys.readouterr().out
    assert "[sweep] skip bench_n2_w2048.json: exists" in printed
    assert "[sweep] bench_n2_w4096.json: timed out after 5 s" in printed
    assert "[sweep] bench_n4_w2048.json: exit code -9" in printed
    assert json.load(open(existing))["ppo"]["samples_per_s"] == 123.0  # left as it was
    rows = {(r["robots"], r["worlds"]): r for r in json.loads((tmp_path / "sweep.json").read_text())["rows"]}
    assert rows[(2, 4096)]["error"] == "timed out after 5 s"
    assert rows[(4, 2048)]["error"] == "exit code -9"
    assert rows[(4, 4096)]["status"] == "ok" and rows[(2, 2048)]["samples_per_s"] == 123.0
    assert (tmp_path / "sweep.png").stat().st_size > 11_000  # empty: 8 kB

    # A rerun without --skip-existing runs every point; a point that now succeeds drops its failure note.
    calls.clear()

    def succeed(cmd, check=False, timeout=None):
        point = int(cmd[cmd.index("--robots") + 1]), int(cmd[cmd.index("--worlds") + 1])
        calls.append(point)
        write(os.path.dirname(cmd[cmd.index("--json") + 1]), bench_json(*point, 9e3, 1.0))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(sweep.subprocess, "run", succeed)
    sweep.main(args)
    assert len(calls) == 4 and not glob.glob(str(tmp_path / "*.err"))
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["ok"] * 4


def test_ppo_overrides_reach_every_point_and_the_table(tmp_path, monkeypatch):
    """--ppo-set goes to each bench process; each row shows the overrides its file records, so a
    second sweep into the folder with other settings (e.g. gradient chunks at the largest W) reads."""
    cmds = []

    def fake_run(cmd, check=False, timeout=None):
        cmds.append(cmd)
        n, w = int(cmd[cmd.index("--robots") + 1]), int(cmd[cmd.index("--worlds") + 1])
        run = bench_json(n, w, 1e3 * w, 5.0)
        run["ppo_overrides"] = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--ppo-set"]
        write(os.path.dirname(cmd[cmd.index("--json") + 1]), run)
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(sweep.subprocess, "run", fake_run)
    base = ["--robots", "4", "--sections", "ppo", "--out", str(tmp_path)]
    sweep.main(base + ["--worlds", "2048", "--ppo-set", "network.matmul_dtype=bfloat16"])
    sweep.main(base + ["--worlds", "8192", "--ppo-set", "network.matmul_dtype=bfloat16",
                       "--ppo-set", "gradient_chunks=2"])
    assert [c[c.index("--ppo-set"):c.index("--ppo-set") + 2] for c in cmds] == [
        ["--ppo-set", "network.matmul_dtype=bfloat16"]] * 2
    assert cmds[1][-4:] == ["--ppo-set", "network.matmul_dtype=bfloat16", "--ppo-set", "gradient_chunks=2"]
    md = (tmp_path / "sweep.md").read_text()
    assert "PPO overrides |" in md
    assert re.search(r"\| 4 \| 8192 \| 8,192,000 \|.*`network.matmul_dtype=bfloat16` `gradient_chunks=2` \|", md)
    assert re.search(r"\| 4 \| 2048 \| 2,048,000 \|.*\| `network.matmul_dtype=bfloat16` \|$", md, re.M)
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [r["ppo_overrides"] for r in rows] == [["network.matmul_dtype=bfloat16"],
                                                  ["network.matmul_dtype=bfloat16", "gradient_chunks=2"]]
