"""Every figure of the shipped policies from their committed files (no simulation, no GPU).

    python -m paper_figs.all [--results docs/results] [--policies policies] [--out paper_figs/out]
    python -m paper_figs.all --results docs/results/suite_n4_rough   # that suite's policy only

For each policy folder under ``--policies`` (a folder with a ``policy.json``), Figs. 4 and 6, its
learning curve over its whole training history (``paper_figs.learning_curve``); for each result
file under ``--results`` (``eval.suite``'s and ``eval.studies.scaling``'s), the figures of the
policy it names: Figs. 5, 7 and 8c from ``tracking.json``, Figs. 8a/8b from ``disturbance.json``,
the generalization grid's heat maps from ``generalization.json``, and the team size x payload
heat maps of that policy's entry of ``scaling.json``. Every figure shows one policy, names it in
its title and is written under ``OUT/<policy>/``; a result whose policy folder is gone, or that
ran the policy at another sample count than the folder's, is skipped with one line saying why.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from typing import Callable

from newtoncarry.logging import METRICS_FILES
from paper_figs import disturbance, generalization, learning_curve, scaling, tracking
from paper_figs.history import POLICY_FILE, policy_history

SUITE_FIGURES = {  # eval.suite's file -> (the paper's figures, how to draw them into a folder)
    "tracking.json": ("Figs. 5, 7, 8c (payload velocity against the command, angular rates)",
                      lambda result, folder: [tracking.plot_tracking(result, os.path.join(folder, "fig5_tracking.png"))]),
    "disturbance.json": ("Figs. 8a, 8b (net arm force under the pushes)", disturbance.plot_pushes),
    "generalization.json": ("heat map (generalization grid)", generalization.plot_heatmaps),
}
SCALING_FILE = "scaling.json"
LEARNING_CURVE = "fig4_6_learning_curve.png"


@dataclasses.dataclass(frozen=True)
class Figure:
    name: str  # which of the paper's figures
    policy: str  # the one policy folder it shows
    inputs: tuple[str, ...]  # every file it reads
    folder: str  # where it goes, relative to --out
    draw: Callable[[str], list[str]]  # its folder -> the files written


def find_policies(roots: list[str]) -> list[str]:
    """The policy folders (with a ``policy.json``) at or under ``roots``, in path order."""
    found = []
    for root in roots:
        for directory, subdirs, files in os.walk(root):
            subdirs.sort()
            if POLICY_FILE in files:
                found.append(os.path.normpath(directory))
    return list(dict.fromkeys(found))


def find_results(roots: list[str]) -> list[str]:
    """The suite and scaling result files at or under ``roots``: the suites' first, each folder's
    in the paper's order."""
    names = (*SUITE_FIGURES, SCALING_FILE)
    found = {os.path.normpath(os.path.join(directory, f)) for root in roots
             for directory, _, files in os.walk(root) for f in files if f in names}
    return sorted(found, key=lambda path: (os.path.basename(path) == SCALING_FILE, os.path.dirname(path),
                                           names.index(os.path.basename(path))))


def policy_label(policy: str) -> str:
    """A policy's folder name under ``--out``: its path below the working folder (without a leading
    ``policies/``, ``/`` as ``_``), or its own name for a folder elsewhere."""
    path = os.path.relpath(policy)
    if path.startswith(".."):
        return os.path.basename(os.path.normpath(policy))
    return (path[len("policies/"):] if path.startswith("policies" + os.sep) else path).replace(os.sep, "_")


def samples_total(policy: str):
    with open(os.path.join(policy, POLICY_FILE)) as f:
        return (json.load(f).get("progress") or {}).get("samples_total")


def learning_curve_figure(policy: str) -> Figure | str:
    """Figs. 4 and 6 of a policy, or why not (one line)."""
    history = policy_history(policy)
    if not history.segments:
        return f"skipped Figs. 4, 6 of {policy}: no {' or '.join(METRICS_FILES)} in it"
    label = policy_label(policy)
    return Figure("Figs. 4, 6 (learning curve)", policy, tuple(history.inputs), label,
                  lambda folder: [learning_curve.plot_learning_curve(history, os.path.join(folder, LEARNING_CURVE))["out"]])


def result_figures(path: str, policies: dict[str, str]) -> tuple[list[Figure], list[str], list[str]]:
    """The figures of one result file, one per policy it ran, with the lines of what it skipped and
    the policy folders it named beyond ``policies`` (``{real path: folder}``, updated)."""
    with open(path) as f:
        result = json.load(f)
    name = os.path.basename(path)
    entries = result["policies"] if name == SCALING_FILE else [result]
    figures, skipped, added = [], [], []
    for entry in entries:
        named = entry.get("policy")
        real = os.path.realpath(named) if named else None
        if real not in policies:
            if not named or not os.path.isfile(os.path.join(named, POLICY_FILE)):
                skipped.append(f"skipped {path}" + (f" ({named})" if name == SCALING_FILE else "")
                               + f": its policy {named!r} is not a policy folder here")
                continue
            policies[real] = os.path.normpath(named)
            added.append(policies[real])
        policy = policies[real]
        folder = os.path.join(policy_label(policy), os.path.basename(os.path.dirname(os.path.abspath(path))))
        if name == SCALING_FILE:
            ran, now = entry.get("samples_trained"), samples_total(policy)
            if ran is not None and now is not None and int(ran) != int(now):
                skipped.append(f"skipped {path} ({named}): it ran the policy at {int(ran):,} samples, "
                               f"the folder's has {int(now):,} (trained on since)")
                continue
            figures.append(Figure("heat maps (team size x payload mass)", policy, (path,), folder,
                                  lambda out, entry=entry: scaling.plot_entry(entry, out)))
        else:
            title, draw = SUITE_FIGURES[name]
            figures.append(Figure(title, policy, (path,), folder, lambda out, draw=draw: draw(result, out)))
    return figures, skipped, added


def figure_inputs(results: list[str], policies: list[str]) -> tuple[list[Figure], list[str]]:
    """Every figure to draw (each of one policy, its learning curve first) and a line for each
    figure skipped."""
    folders = {os.path.realpath(p): p for p in find_policies(policies)}
    order = list(folders.values())
    by_policy: dict[str, list[Figure]] = {}
    skipped = []
    for path in find_results(results):
        figures, lines, added = result_figures(path, folders)
        order += added
        skipped += lines
        for figure in figures:
            by_policy.setdefault(figure.policy, []).append(figure)
    ordered = []
    for policy in order:
        curve = learning_curve_figure(policy)
        if isinstance(curve, str):
            skipped.append(curve)
        else:
            ordered.append(curve)
        ordered += by_policy.get(policy, [])
    return ordered, skipped


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m paper_figs.all", description=__doc__.split("\n\n")[0])
    p.add_argument("--results", nargs="+", help="folders searched for result files (default: docs/results)")
    p.add_argument("--policies", nargs="+", help="policy folders, or folders holding them, drawn with or without "
                   "results (default: policies, or with --results only the policies its files name)")
    p.add_argument("--out", default="paper_figs/out")
    args = p.parse_args(argv)
    policies = args.policies if args.policies is not None else [] if args.results else ["policies"]
    figures, skipped = figure_inputs(args.results or ["docs/results"], policies)
    drawn = []
    for figure in figures:
        wrote = figure.draw(os.path.join(args.out, figure.folder))
        print(f"{figure.name} of {figure.policy}\n  read {', '.join(figure.inputs)}\n  wrote {', '.join(wrote)}")
        drawn.append({"figure": figure.name, "policy": figure.policy, "inputs": list(figure.inputs), "wrote": wrote})
    for line in skipped:
        print(line)
    return drawn


if __name__ == "__main__":
    main()
