"""What the figure scripts of ``eval.suite``'s files share: reading the one results file
named on the command line, and writing a figure."""

from __future__ import annotations

import argparse
import json

from eval.figures import save_figure  # noqa: F401 (re-exported: the figure scripts' writer)


def read_results(argv, doc: str, name: str) -> tuple[dict, str]:
    """(the parsed JSON ``name`` given as the first argument, the ``--out`` folder)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("results", help=f"{name} of eval.suite")
    p.add_argument("--out", default="paper_figs/out")
    args = p.parse_args(argv)
    with open(args.results) as f:
        return json.load(f), args.out


def draw_from_results(argv, doc: str, name: str, draw) -> list[str]:
    """A figure script's main: ``draw(results, out folder)`` on the results file named on the
    command line; prints and returns the figures' paths."""
    results, out = read_results(argv, doc, name)
    paths = draw(results, out)
    print("wrote " + ", ".join(paths))
    return paths


def live_series(series: dict) -> dict:
    """The series with every value after the world's first episode (``live`` false: a later
    episode, or a solver failure's read-out) as NaN, so that a figure shows only that team."""
    live = series["live"]
    return {k: [x if ok else float("nan") for x, ok in zip(v, live)] if isinstance(v, list) and len(v) == len(live)
            and k not in ("t_s", "live") else v for k, v in series.items()}
