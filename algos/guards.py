"""Training guards: a run that diverges or runs out of device memory stops with one line that says
where, at what size and what to try, instead of saving NaNs or printing XLA's allocation dump."""

from __future__ import annotations

import contextlib
import math
import re
from typing import Optional

import jax
import numpy as np

from algos.ppo_config import PPOConfig


class TrainingDiverged(RuntimeError):
    """The update produced non-finite parameters or losses; the run stopped without saving them."""


class OutOfDeviceMemory(RuntimeError):
    """JAX ran out of device memory in the rollout or the update; the message is one line that
    says where, at what size, and what to try (``out_of_memory_line``)."""


def out_of_memory_line(exc: BaseException, stage: str, worlds: int, robots, gradient_chunks: int = 1,
                       worlds_flag: str = "--envs") -> Optional[str]:
    """One line for an XLA ``RESOURCE_EXHAUSTED`` error in ``stage`` ("rollout", "PPO update"), None
    for any other error. ``robots``: N, or the team sizes of a mixed run. Only the update's
    activations shrink with ``gradient_chunks`` and bf16 matmuls, so the rollout's line offers
    fewer worlds alone. It starts with XLA's "Out of memory", which log readers look for
    (``eval.studies.recipe_ab.failure_line``), and fits the sweep table's 200 characters."""
    message = str(exc)
    if "RESOURCE_EXHAUSTED" not in message:
        return None
    size = re.search(r"allocate (\d[\d.]*\s*[KMGT]?i?B)", message)
    teams = ",".join(map(str, robots)) if isinstance(robots, (list, tuple)) else robots
    levers = "" if stage == "rollout" else (f"--ppo-set gradient_chunks={2 * gradient_chunks} (same update, less "
                                             "memory), network.matmul_dtype=bfloat16, or ")
    return (f"Out of memory in the {stage} at W={worlds}, N={teams}"
            f"{f' (allocating {size.group(1)})' if size else ''}: try {levers}fewer worlds ({worlds_flag})")


@contextlib.contextmanager
def one_line_out_of_memory(stage: str, config: PPOConfig, robots):
    """Re-raise XLA's out-of-memory error inside the block as ``OutOfDeviceMemory`` (one line)."""
    try:
        yield
    except jax.errors.JaxRuntimeError as e:
        line = out_of_memory_line(e, stage, config.num_envs, robots, config.gradient_chunks)
        if line is None:
            raise
        raise OutOfDeviceMemory(line) from e


def check_finite(iteration: int, metrics: dict, last_saved: Optional[int], params_finite: bool = True) -> None:
    """``TrainingDiverged`` when this iteration's update gave a non-finite loss (``metrics``) or
    left non-finite parameters (``params_finite``, checked before every checkpoint)."""
    bad = sorted(k for k in ("train/loss", "train/policy_loss", "train/value_loss")
                 if not math.isfinite(metrics.get(k, 0.0)))
    if not params_finite or bad:
        what = "non-finite parameters" if not params_finite else "a non-finite " + ", ".join(bad)
        kept = f"checkpoint of iteration {last_saved} kept" if last_saved is not None else "no checkpoint was written"
        raise TrainingDiverged(f"iteration {iteration}: the update gave {what}; training stopped ({kept}). "
                               "A smaller --ppo-set learning_rate / lr_max or max_grad_norm usually helps.")


def check_finite_params(iteration: int, params, last_saved: Optional[int]) -> None:
    """``check_finite`` of the parameters, read to the host: once per checkpoint, since a
    reduction inside the update would add to every compile."""
    if not all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(params))):
        check_finite(iteration, {}, last_saved, params_finite=False)
