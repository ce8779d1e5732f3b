"""Atomic msgpack checkpoints (``flax.serialization``).

File layout: ``<dir>/ckpt_<iteration:09d>.msgpack`` holding
``{"state": to_state_dict(tree), "metadata": <json string>}``. Arrays are stored as raw bytes
with dtype and shape, so a restore reproduces every leaf bit-exactly.

Writes are atomic: serialize to a temp file in the same directory, flush + fsync, then
``os.replace`` onto the final name (and fsync the directory), so a crash leaves either the old
set of checkpoints or the new complete file, never a truncated one. Temp files start with ``.``
and are never returned by ``latest_checkpoint``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from typing import Any, Optional

import jax
import numpy as np
from flax import serialization

_CKPT_RE = re.compile(r"^ckpt_(\d+)\.msgpack$")


def checkpoint_path(directory: str | os.PathLike, iteration: int) -> str:
    return os.path.join(os.fspath(directory), f"ckpt_{int(iteration):09d}.msgpack")


def atomic_write(path: str, data: bytes) -> None:
    directory = os.path.dirname(path) or "."
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".msgpack", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; these files are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    # Persist the rename itself (POSIX; directories cannot be opened on Windows).
    if hasattr(os, "O_DIRECTORY"):
        dir_fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def save_checkpoint(
    directory: str | os.PathLike,
    iteration: int,
    tree: Any,
    metadata: Optional[dict] = None,
    keep: Optional[int] = None,
) -> str:
    """Write ``tree`` (any serializable pytree: dicts, flax struct dataclasses, NamedTuples,
    arrays) plus JSON ``metadata`` as checkpoint ``iteration``; keep the newest ``keep`` files
    (all if ``None``). Returns the path."""
    os.makedirs(directory, exist_ok=True)
    state = serialization.to_state_dict(jax.device_get(tree))
    payload = {"state": state, "metadata": json.dumps(metadata or {}, sort_keys=True)}
    path = checkpoint_path(directory, iteration)
    atomic_write(path, serialization.msgpack_serialize(payload))
    if keep is not None:
        for old in list_checkpoints(directory)[:-keep]:
            os.remove(old)
    return path


def restore_checkpoint(path: str | os.PathLike, target: Any = None) -> tuple[Any, dict]:
    """Load ``(tree, metadata)``. With ``target`` (a pytree of the saved structure) the tree is
    rebuilt into that structure (numpy leaves); without, the raw state dict is returned."""
    with open(path, "rb") as f:
        payload = serialization.msgpack_restore(f.read())
    metadata = json.loads(payload["metadata"])
    state = payload["state"]
    if target is not None:
        state = serialization.from_state_dict(target, state)
    return state, metadata


def list_checkpoints(directory: str | os.PathLike) -> list[str]:
    """Complete checkpoint files in ``directory``, oldest first."""
    if not os.path.isdir(directory):
        return []
    found = []
    for name in os.listdir(directory):
        m = _CKPT_RE.match(name)
        if m:
            found.append((int(m.group(1)), os.path.join(os.fspath(directory), name)))
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike) -> Optional[str]:
    """Path of the highest-iteration checkpoint in ``directory``, or ``None``."""
    found = list_checkpoints(directory)
    return found[-1] if found else None


def tree_equal(a: Any, b: Any) -> bool:
    """Same structure, dtypes, shapes and bits (used by tests and resume sanity checks)."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(
        np.asarray(x).dtype == np.asarray(y).dtype
        and np.asarray(x).shape == np.asarray(y).shape
        and np.asarray(x).tobytes() == np.asarray(y).tobytes()
        for x, y in zip(la, lb)
    )
