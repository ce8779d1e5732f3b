"""The scaling study: each policy over team sizes x payload masses (x terrains).

    python -m scenarios.scaling --policies policies/set_mixed policies/n2_flat --out DIR
        [--robots 2 3 4 5 6] [--masses 5 15 30 45] [--terrains flat rough] [--worlds 32]
        [--seconds 30] [--device cuda:0]

Every cell is one ``eval.suite`` grid cell with the team size as one more override; what a cell
measures, samples-to-bar and the cost of decentralization: ``eval.studies.scaling``. Writes
``scaling.json``, ``summary.md`` and per policy and terrain a heat map of survival, xy RMSE and
cost of transport over N x payload mass (``paper_figs.scaling``, which redraws them from
``scaling.json``: ``<policy>_<terrain>/heatmap_robots_x_payload_mass_kg.png``).
"""

from __future__ import annotations

import argparse
import sys

import eval.conditions as C


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policies", nargs="+", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--robots", type=int, nargs="+", default=[2, 3, 4, 5, 6])
    p.add_argument("--masses", type=float, nargs="+", default=[5.0, 15.0, 30.0, 45.0])
    p.add_argument("--terrains", nargs="+", default=["flat"], choices=list(C.GRID_FACTORS["terrain"]))
    p.add_argument("--worlds", type=int, default=32)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--device", default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    from algos.policy_file import MAX_ROBOTS, MIN_ROBOTS, PolicyFileError
    from eval.provenance import command_line, device_name, versions
    from eval.studies.scaling import study, write_results
    from paper_figs.scaling import plot_scaling

    bad = [n for n in args.robots if not MIN_ROBOTS <= n <= MAX_ROBOTS] + [m for m in args.masses if m <= 0]
    if bad or args.worlds < 1 or args.seconds <= 0:
        raise SystemExit(f"scenarios.scaling: --robots in {MIN_ROBOTS}..{MAX_ROBOTS}, --masses, --worlds and "
                         f"--seconds positive (got {bad or [args.worlds, args.seconds]})")
    try:
        result = study(args.policies, args.robots, args.masses, args.terrains, args.worlds, args.seconds,
                       args.device, args.seed)
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"scenarios.scaling: {e}") from None
    result = {"command": command_line("scenarios.scaling", argv), "device": device_name(args.device),
              "versions": versions(), **result}
    write_results(result, args.out)
    plot_scaling(result, args.out)
    print(f"wrote {args.out}: scaling.json, summary.md, heat maps", file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
