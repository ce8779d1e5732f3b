"""The flags of every command that runs a policy, defined once, and what they resolve to.

    p = argparse.ArgumentParser(...)
    add_policy_flags(p, Defaults(worlds=(256, 16), seconds=(30.0, 10.0), out="walking.json"))
    args = parse(p, "eval.walking", argv)  # --device checked, Warp started quietly, sizes resolved
    policy, env = open_policy_env(args)    # bad input: one line naming the tool

``--policy``, ``--robots``, ``--command``, ``--seconds``, ``--worlds``, ``--set``, ``--seed``,
``--device`` and ``--out``; the defaults of ``--worlds`` and ``--seconds`` are a GPU's and a
CPU's (a CPU is one to two orders of magnitude slower), chosen by the device the run gets. A
command that has no use for one of them leaves it out (``omit``). Old names stay as hidden
aliases: ``--envs`` (``--worlds``), ``--csv`` and ``--json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Optional



@dataclass(frozen=True)
class Defaults:
    """A command's defaults: ``worlds`` and ``seconds`` as (on a GPU, on the CPU); ``out`` the
    file or folder it writes (``None``: it writes nothing unless asked)."""

    worlds: tuple[int, int] = (1, 1)
    seconds: tuple[float, float] = (10.0, 10.0)
    out: Optional[str] = None
    out_help: str = "file to write"


FLAGS = ("policy", "robots", "command", "seconds", "worlds", "set", "seed", "device", "out")


def add_policy_flags(parser: argparse.ArgumentParser, defaults: Defaults, omit=()) -> None:
    """Add :data:`FLAGS` (less ``omit``) to ``parser``."""
    add = {k: k not in omit for k in FLAGS}
    parser.add_argument("--policy", required=True, help="policy folder (policies/<name>, or a run's policy/)")
    if add["robots"]:
        parser.add_argument("--robots", type=int, default=None, metavar="N",
                            help="team size (default: the policy's); any N in 2..6 for a set or decentralized policy")
    if add["command"]:
        parser.add_argument("--command", type=float, nargs=3, default=None, metavar=("VX", "VY", "WZ"),
                            help="fixed payload command [m/s, m/s, rad/s], payload frame (default: sampled)")
    if add["seconds"]:
        parser.add_argument("--seconds", type=float, default=None, help=f"rollout length [s] {_shown(defaults.seconds)}")
    if add["worlds"]:
        parser.add_argument("--worlds", type=int, default=None, help=f"parallel worlds {_shown(defaults.worlds)}")
        parser.add_argument("--envs", type=int, dest="worlds", help=argparse.SUPPRESS)
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                        help="override any EnvConfig field, e.g. --set model.team.payload_mass=30")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--device", default=None, help="Warp device: cpu, cuda:0 (default: cuda:0 if there is a GPU)")
    if add["out"]:
        shown = f" (default: {defaults.out})" if defaults.out else ""
        parser.add_argument("--out", default=defaults.out, help=defaults.out_help + shown)
        for alias in ("--csv", "--json"):
            parser.add_argument(alias, dest="out", help=argparse.SUPPRESS)
    parser.set_defaults(_defaults=defaults)


def _shown(gpu_cpu) -> str:
    gpu, cpu = gpu_cpu
    return f"(default: {gpu:g})" if gpu == cpu else f"(default: {gpu:g} on a GPU, {cpu:g} on the CPU)"


def init_warp() -> None:
    """Start Warp as the simulation does (``newtoncarry.sim.warp_setup.init``: quiet, without the
    CUDA-driver warning on a CPU machine)."""
    from newtoncarry.sim import warp_setup

    warp_setup.init()


def on_gpu(device: Optional[str]) -> bool:
    """Whether Warp runs ``device`` (``None``: its default) on a GPU."""
    import warp as wp

    return wp.get_device(device).is_cuda


def parse(parser: argparse.ArgumentParser, tool: str, argv=None) -> argparse.Namespace:
    """Parse ``argv``, start Warp, refuse a CUDA ``--device`` without a GPU (one line that
    starts with ``tool``), and fill in the device-sized defaults of ``--worlds`` and ``--seconds``."""
    args = parser.parse_args(argv)
    args.tool = tool
    init_warp()
    import warp as wp

    if args.device is not None:
        if args.device.startswith("cuda") and wp.get_cuda_device_count() == 0:
            raise SystemExit(f"{tool}: --device {args.device}: this machine has no CUDA GPU; use --device cpu")
        try:
            wp.get_device(args.device)
        except Exception as e:  # Warp's message names the device it does not know
            raise SystemExit(f"{tool}: --device {args.device}: {e}") from None
    d: Defaults = args._defaults
    gpu = on_gpu(args.device)
    if getattr(args, "worlds", "absent") is None:
        args.worlds = d.worlds[0 if gpu else 1]
    if getattr(args, "seconds", "absent") is None:
        args.seconds = d.seconds[0 if gpu else 1]
    for name in ("worlds", "robots"):  # a --seconds too short is control_steps' one line
        value = getattr(args, name, None)
        if value is not None and value <= 0:
            raise SystemExit(f"{tool}: --{name} must be positive, got {value:g}")
    return args


def team_change(args) -> dict:
    """``policy_env``'s scenario change for ``--robots`` (none without it)."""
    robots = getattr(args, "robots", None)
    return {} if robots is None else {"robots": robots}


def open_policy(args):
    """The policy of ``--policy`` (a bad folder: one line)."""
    from algos.policy_file import PolicyFileError, load_policy

    try:
        return load_policy(args.policy)
    except PolicyFileError as e:
        raise SystemExit(f"{args.tool}: {e}") from None


def open_policy_env(args, worlds: Optional[int] = None, overrides: Optional[dict] = None):
    """``(policy, env)``: the policy and its environment with ``worlds`` (default ``--worlds``)
    worlds, ``overrides`` under ``--set``, and ``--robots``; bad input is one line."""
    from algos.policy_file import PolicyFileError
    from eval.rollout import policy_env
    from newtoncarry.overrides import parse_overrides

    policy = open_policy(args)
    try:
        merged = dict(overrides or {}) | parse_overrides(args.overrides)
        env = policy_env(policy, worlds if worlds is not None else args.worlds, args.device, merged,
                         **team_change(args))
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"{args.tool}: {e}") from None
    return policy, env


def wrote(*paths: str) -> None:
    """The last line of a command: where it wrote its files."""
    print("wrote " + ", ".join(paths), file=sys.stderr)
