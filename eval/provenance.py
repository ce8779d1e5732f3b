"""What every results file records about how it was made: the command line, the device, the
package versions; and the atomic JSON write that keeps a file whole when a run is cut off."""

from __future__ import annotations

import json
import os
import platform
import sys


def command_line(module: str, argv=None) -> str:
    """``python -m module ARGS`` as run: ``argv``, or the process's own arguments when ``None``."""
    return f"python -m {module} " + " ".join(sys.argv[1:] if argv is None else argv)


def versions() -> dict:
    """The Python version and those of the simulation and learning packages."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    dists = {"newton": "newton", "warp": "warp-lang", "mujoco": "mujoco", "mujoco_warp": "mujoco-warp",
             "mujoco_mjx": "mujoco-mjx", "jax": "jax", "jaxlib": "jaxlib", "flax": "flax", "optax": "optax",
             "numpy": "numpy"}
    for name, dist in dists.items():
        try:
            out[name] = version(dist)
        except PackageNotFoundError:  # e.g. unpacked onto PYTHONPATH without metadata
            try:
                out[name] = getattr(__import__(name), "__version__", "unknown")
            except ImportError:
                out[name] = "not installed"
    return out


def device_name(device) -> str:
    """The GPU's name, or ``cpu (<processor>)``, of a Warp device string (``None``: Warp's default)."""
    import warp as wp

    import newtoncarry.sim.warp_setup as warp_setup

    warp_setup.init()  # else get_device initialises Warp with its banner before any simulation is built
    d = wp.get_device(device)
    return d.name if d.is_cuda else f"cpu ({platform.processor() or platform.machine()})"


def write_json(path: str, results: dict) -> None:
    """Write ``results`` to ``path`` through a temporary file, so a reader never sees half of it."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=2)
    os.replace(tmp, path)
