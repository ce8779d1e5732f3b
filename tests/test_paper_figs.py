"""``paper_figs.all`` and a policy's learning-curve history on small synthetic policy folders and
the committed results (no simulation): each figure shows one policy, its inputs are named, and a
learning curve marks each run where the calls' iterations put it."""

from __future__ import annotations

import csv
import gzip
import json
import os

import numpy as np
import pytest

from paper_figs import all as all_figs
from paper_figs import learning_curve
from paper_figs.history import POLICY_FILE, policy_history

# Five calls, as scenarios.train records them: a first run of 80 iterations in two calls, a run
# from another policy (iterations restart at 1), and a third run in two calls.
CALLS = [{"command": "train --out runs/a", "iterations": [1, 50]},
         {"command": "train --out runs/a --resume", "iterations": [51, 80], "resumed": True},
         {"command": "train --out runs/b --init-from p/x", "iterations": [1, 40], "init_from": "p/x"},
         {"command": "train --out runs/c --init-from p/y", "iterations": [1, 30], "init_from": "p/y"},
         {"command": "train --out runs/c --resume", "iterations": [31, 45], "resumed": True}]
RUN_LENGTHS = (80, 40, 45)  # the runs' last iterations


def write_policy(folder, calls, steps, rmse, samples_total=None, recipe=None) -> str:
    """A policy folder as paper_figs reads it: ``policy.json`` (its progress only) and a gzipped
    log of ``steps`` with a few columns (``rmse`` the xy RMSE per row, to tell whose rows a
    curve drew)."""
    os.makedirs(folder, exist_ok=True)
    progress = {"calls": calls, "samples_total": samples_total} | ({"recipe": recipe} if recipe else {})
    with open(os.path.join(folder, POLICY_FILE), "w") as f:
        json.dump({"progress": progress}, f)
    rows = [{"step": s, "walk/xy_vel_rmse": r, "walk/xy_vel_rmse_motionless": 0.5, "tracking": 0.6,
             "rollout/reward_mean": 0.01, "curriculum/command_level": 1.0, "perf/samples_per_s": 1000.0,
             "perf/rollout_time_s": 1.0, "perf/update_time_s": 0.5} for s, r in zip(steps, rmse)]
    with gzip.open(os.path.join(folder, "metrics.csv.gz"), "wt", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return str(folder)


def test_the_learning_curve_marks_each_run_at_the_calls_cumulative_offsets(tmp_path):
    total = sum(RUN_LENGTHS)
    policy = write_policy(tmp_path / "p", CALLS, range(1, total + 1), np.linspace(0.5, 0.2, total))
    drawn = learning_curve.main([policy, "--out", str(tmp_path / "curve.png")])
    assert (tmp_path / "curve.png").stat().st_size > 10_000
    run_starts = (1 + np.cumsum((0,) + RUN_LENGTHS[:-1])).tolist()  # 1, 81, 121: each run after the last ones
    resumes = [run_starts[0] + 50, run_starts[2] + 30]  # iteration 51 of run 1, 31 of run 3
    assert [m.step for m in drawn["boundaries"] if m.kind == "run"] == run_starts
    assert [m.step for m in drawn["boundaries"] if m.kind == "resume"] == resumes
    assert [m.label for m in drawn["boundaries"] if m.kind == "run"] == ["a fresh start", "from p/x", "from p/y"]


def test_recipe_stages_are_labelled_by_name_where_their_runs_start(tmp_path):
    total = sum(RUN_LENGTHS)
    stages = {"name": "r", "stage": "stairs", "stage_index": 2,  # the third stage is still training
              "stages": [{"index": 0, "name": "flat", "iterations": 80}, {"index": 1, "name": "rough", "iterations": 40}]}
    policy = write_policy(tmp_path / "p", CALLS, range(1, total + 1), np.full(total, 0.3), recipe=stages)
    marks = [(m.step, m.kind, m.label) for m in policy_history(policy).boundaries if m.kind != "resume"]
    assert marks == [(1, "stage", "stage flat, a fresh start"), (81, "stage", "stage rough, from p/x"),
                     (121, "stage", "stage stairs, from p/y")]


def test_steps_missing_from_a_policys_log_come_from_its_source_only_if_it_lists_the_same_calls(tmp_path):
    """A policy whose log starts at its third run (as ``policies/n4_rough``'s does) draws the first
    two runs from the policy it was started from, which has since trained a run of its own."""
    source = str(tmp_path / "source")
    shared = CALLS[:3]  # runs 1 and 2: steps 1..120
    write_policy(source, shared + [{"command": "train --init-from source", "iterations": [1, 20],
                                    "init_from": source}], range(1, 141), [1.0] * 140)
    own = shared + [{"command": "train --init-from source", "iterations": [1, 45], "init_from": source}]
    policy = write_policy(tmp_path / "p", own, range(121, 166), [2.0] * 45)
    history = policy_history(policy)
    cols = history.columns(["walk/xy_vel_rmse"])
    assert cols["step"].tolist() == list(range(1, 166))
    assert cols["walk/xy_vel_rmse"].tolist() == [1.0] * 120 + [2.0] * 45  # not the source's own later run
    assert history.inputs == [os.path.join(policy, POLICY_FILE), os.path.join(source, "metrics.csv.gz"),
                              os.path.join(policy, "metrics.csv.gz")]
    # a source whose calls for those steps differ ran other runs: its rows are not this policy's
    other = [dict(shared[0], command="train --out runs/z"), *shared[1:]]
    write_policy(source, other + [own[-1]], range(1, 166), [1.0] * 165)
    assert policy_history(policy).columns([])["step"].tolist() == list(range(121, 166))


def scaling_entry(policy: str, samples) -> dict:
    return {"policy": policy, "samples_trained": samples, "grids": {"flat": {}}}


def test_each_figure_reads_the_files_of_the_one_policy_it_shows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_policy("policies/a", CALLS[:2], range(1, 81), [0.3] * 80, samples_total=1000)
    write_policy("policies/b", CALLS[:2], range(1, 81), [0.3] * 80, samples_total=2000)
    os.makedirs("results/suite_a")
    with open("results/suite_a/tracking.json", "w") as f:
        json.dump({"policy": "policies/a"}, f)
    os.makedirs("results/scaling")
    with open("results/scaling/scaling.json", "w") as f:  # b's entry ran an older b; c is gone
        json.dump({"policies": [scaling_entry("policies/a", 1000), scaling_entry("policies/b", 1500),
                                scaling_entry("policies/c", 1000)]}, f)
    figures, skipped = all_figs.figure_inputs(["results"], ["policies"])
    assert [(f.policy, f.name.split(" (")[0], f.inputs) for f in figures] == [
        ("policies/a", "Figs. 4, 6", ("policies/a/policy.json", "policies/a/metrics.csv.gz")),
        ("policies/a", "Figs. 5, 7, 8c", ("results/suite_a/tracking.json",)),
        ("policies/a", "heat maps", ("results/scaling/scaling.json",)),
        ("policies/b", "Figs. 4, 6", ("policies/b/policy.json", "policies/b/metrics.csv.gz"))]
    assert [f.folder for f in figures] == ["a", "a/suite_a", "a/scaling", "b"]
    assert len(skipped) == 2 and "(policies/b): it ran the policy at 1,500 samples, the folder's has 2,000" in skipped[0]
    assert "'policies/c' is not a policy folder" in skipped[1]


def test_the_committed_results_pair_each_figure_with_its_own_policy():
    figures, skipped = all_figs.figure_inputs(["docs/results"], ["policies"])
    for figure in figures:
        for path in figure.inputs:
            if path.endswith(".json") and not path.endswith(POLICY_FILE):
                with open(path) as f:
                    result = json.load(f)
                named = [e["policy"] for e in result.get("policies", [result])]
                assert figure.policy in named, (figure.name, path)
        if figure.name.startswith("Figs. 4, 6"):  # a learning curve: the policy's own file and log last
            assert figure.inputs[0] == os.path.join(figure.policy, POLICY_FILE)
            assert os.path.dirname(figure.inputs[-1]) == figure.policy
    shown = {(f.policy, f.name.split(" (")[0]) for f in figures}
    paper = {"Figs. 4, 6", "Figs. 5, 7, 8c", "Figs. 8a, 8b", "heat map", "heat maps"}
    assert {name for policy, name in shown if policy == "policies/n4_rough"} == paper  # the paper's policy: all
    assert all(("policies/" + name, "Figs. 4, 6") in shown for name in ("n2_flat", "set_mixed", "decentralized_n4"))
    # the study ran policies/training/n4_rough long before its last runs: its heat map is not that policy's now
    assert any("scaling_cpu_w16" in line and "policies/training/n4_rough" in line for line in skipped)
    assert ("policies/training/n4_rough", "heat maps") not in shown


def test_all_draws_every_figure_it_picked_and_names_what_it_read(tmp_path, capsys):
    drawn = all_figs.main(["--policies", "policies/decentralized_n4", "--results",
                           "docs/results/scaling_set_dec_cpu_w8", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    # the study's other policy, policies/set_mixed, is drawn with it: a result brings its policy
    assert sorted(os.path.relpath(p, tmp_path) for d in drawn for p in d["wrote"]) == [
        "decentralized_n4/fig4_6_learning_curve.png",
        "decentralized_n4/scaling_set_dec_cpu_w8/decentralized_n4_flat/heatmap_robots_x_payload_mass_kg.png",
        "set_mixed/fig4_6_learning_curve.png",
        "set_mixed/scaling_set_dec_cpu_w8/set_mixed_flat/heatmap_robots_x_payload_mass_kg.png"]
    assert all(os.path.getsize(p) > 10_000 for d in drawn for p in d["wrote"])
    assert "read policies/decentralized_n4/policy.json, policies/decentralized_n4/metrics.csv.gz\n" in out
    assert out.count("read docs/results/scaling_set_dec_cpu_w8/scaling.json\n") == 2


def test_a_policy_without_a_log_is_one_line(tmp_path, capsys):
    folder = tmp_path / "bare"
    folder.mkdir()
    (folder / POLICY_FILE).write_text(json.dumps({"progress": {"calls": CALLS[:1]}}))
    assert all_figs.main(["--policies", str(folder), "--results", str(tmp_path), "--out", str(tmp_path / "o")]) == []
    assert capsys.readouterr().out == f"skipped Figs. 4, 6 of {folder}: no metrics.csv.gz or metrics.csv in it\n"
    with pytest.raises(SystemExit):
        learning_curve.main([str(folder), "--out", str(tmp_path / "c.png")])
