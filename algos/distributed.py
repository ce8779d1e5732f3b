"""Training as P cooperating processes on JAX's distributed runtime (``jax.distributed``).

``initialize`` joins the processes (explicit coordinator / count / id, or the cluster
auto-detection of ``jax.distributed.initialize`` under SLURM or Open MPI); afterwards
``jax.devices()`` is the global device list, on which ``algos.sharding.make_mesh`` builds the
mesh of the update, while each process simulates on its own ``jax.local_devices()``.

A process that dies mid-run leaves the others blocked in a collective; JAX's heartbeat would
abort them with a stack trace. ``PeerWatchdog`` ends them first with one line: every process
stamps a key of the coordination service's key-value store every second and checks the
others' stamps; a stamp older than ``peer_timeout_s`` (or a lost coordinator) exits the process.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from typing import Optional

import jax
import numpy as np

#: What a dead peer leaves behind: the process exits with this status after its one line.
PEER_LOST_EXIT = 75


_WATCHDOG: Optional["PeerWatchdog"] = None


class DistributedError(ValueError):
    """A distributed run that cannot start: its message is the CLI's one line."""


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, auto: bool = False, timeout_s: int = 60,
               peer_timeout_s: float = 20.0) -> "PeerWatchdog":
    """Join the run's processes (before anything touches a JAX backend) and start the watchdog.
    ``auto``: JAX's cluster detection (SLURM, Open MPI) fills what is not given. On the CPU the
    collectives go over gloo. Raises ``DistributedError`` when the coordinator is not reached
    within ``timeout_s``."""
    if not auto and (coordinator is None or num_processes is None or process_id is None):
        raise DistributedError("--coordinator, --num-processes and --process-id go together "
                               "(or --distributed auto under SLURM / Open MPI)")
    if num_processes is not None and not 0 <= (process_id or 0) < num_processes:
        raise DistributedError(f"--process-id {process_id}: must be in 0..{num_processes - 1}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    where = f"the coordinator {coordinator}" if coordinator else "the cluster's coordinator"
    # JAX aborts with a stack trace when its own initialization timeout passes: this one comes first
    deadline = threading.Timer(timeout_s, _end, (process_id, num_processes,
                                                 f"could not join {where} within {timeout_s:g} s (is process 0 "
                                                 "running, and the address reachable from this host?)", ""))
    deadline.daemon = True
    deadline.start()
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id,
                                   initialization_timeout=int(timeout_s) + 30,
                                   # JAX's own abort comes well after the watchdog's one line
                                   heartbeat_timeout_seconds=int(max(3 * peer_timeout_s, 10)))
    except Exception as e:  # noqa: BLE001 - the runtime raises plain RuntimeError / XlaRuntimeError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DistributedError(f"process {process_id} of {num_processes} could not join {where}: {first[:200]}") from None
    finally:
        deadline.cancel()
    global _WATCHDOG
    _WATCHDOG = PeerWatchdog(peer_timeout_s)
    _WATCHDOG.start()
    return _WATCHDOG


def is_lead() -> bool:
    """Whether this process writes the run's files (logs, checkpoints, policy): process 0."""
    return jax.process_index() == 0


def gather_trees(tree) -> list:
    """Every process's ``tree`` (same structure and shapes on all), in process order: one
    collective; a single process gets ``[tree]``."""
    if jax.process_count() == 1:
        return [tree]
    from jax.experimental import multihost_utils

    stacked = multihost_utils.process_allgather(jax.tree.map(np.asarray, tree))
    return [jax.tree.map(lambda x: np.asarray(x[p]), stacked) for p in range(jax.process_count())]


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (a stop decision all of them must take together)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(bool(flag))))


@contextlib.contextmanager
def peer_errors():
    """Where collectives run: an error there (a collective whose peer is gone fails in its own
    words) waits until every other process has been heard from since; a dead one is not, and the
    watchdog ends this process with its one line instead."""
    try:
        yield
    except Exception:
        if _WATCHDOG is not None:
            _WATCHDOG.wait_for_peers(time.monotonic())
        raise


def barrier(name: str) -> None:
    """Every process waits here for the others (process 0's files are then written)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


class PeerWatchdog(threading.Thread):
    """Ends this process with one line when another stops stamping its liveness key."""

    def __init__(self, peer_timeout_s: float, period_s: float = 1.0):
        super().__init__(name="peer-watchdog", daemon=True)
        from jax._src import distributed as _runtime  # the client jax.distributed connected

        self.client = _runtime.global_state.client
        self.me, self.count = jax.process_index(), jax.process_count()
        self.peer_timeout_s, self.period_s = peer_timeout_s, period_s
        self.seen = {p: time.monotonic() for p in range(self.count)}
        self.changes = {p: 0 for p in range(self.count)}  # stamps seen change, per process
        self.stamps: dict[int, str] = {}

    def run(self) -> None:
        beat = 0
        while True:
            try:
                self.client.key_value_set(f"newtoncarry/alive/{self.me}", str(beat), allow_overwrite=True)
                stamps = dict(self.client.key_value_dir_get("newtoncarry/alive/"))
            except Exception:  # noqa: BLE001 - the coordinator (process 0's host) is gone
                self._end("lost the coordinator (process 0 stopped or its host is unreachable)")
            for p in range(self.count):
                if p != self.me:
                    self._check(p, stamps.get(f"newtoncarry/alive/{p}"))
            beat += 1
            time.sleep(self.period_s)

    def wait_for_peers(self, since: float) -> None:
        """Return once every other process has stamped twice after ``since`` (the watchdog exits
        the process first when one has stopped). Twice: a peer that died just before ``since``
        may still have one stamp this process had not read yet."""
        start = dict(self.changes)
        while any(self.changes[p] < start[p] + 2 for p in range(self.count) if p != self.me):
            time.sleep(0.1)

    def _check(self, p: int, stamp: Optional[str]) -> None:
        now = time.monotonic()
        if stamp is not None and stamp != self.stamps.get(p):
            self.stamps[p], self.seen[p] = stamp, now
            self.changes[p] += 1
        elif now - self.seen[p] > self.peer_timeout_s:
            self._end(f"process {p} stopped answering for {self.peer_timeout_s:.0f} s (killed or crashed)")

    def _end(self, why: str) -> None:
        _end(self.me, self.count, f"{why}; ending this one", " Restart all processes with --resume to go on "
             "from the last checkpoint.")


def _end(process_id, num_processes, why: str, advice: str) -> None:
    """The one line of a distributed run that cannot go on, then exit (from any thread)."""
    print(f"scenarios.train: process {process_id} of {num_processes}: {why}.{advice}", file=sys.stderr, flush=True)
    os._exit(PEER_LOST_EXIT)
