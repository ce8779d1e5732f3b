"""Training over several processes (``jax.distributed``, gloo collectives on the CPU), with real
processes on localhost (``tests/distributed_worker.py``, toy env; the CLI for its own checks):
the 2-process update equals the 1-process one, a 2-process run killed mid-run ends with one line
and resumes exactly, and the one-line failures (no coordinator, a resume over another layout,
worlds that do not split); a single process killed at random points while writing its
checkpoints and policy leaves loadable files."""

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(REPO, "tests", "distributed_worker.py")
PEER_LOST_EXIT = 75  # algos.distributed.PEER_LOST_EXIT (not imported: it would start JAX here)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment(devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    return env


def start(args: list[str], devices: int = 1) -> subprocess.Popen:
    """A process whose stderr goes to a file (a pipe nobody reads would block a long run)."""
    proc = subprocess.Popen([sys.executable, *args], cwd=REPO, env=environment(devices), text=True,
                            stdout=subprocess.PIPE, stderr=(err := tempfile.TemporaryFile("w+")))
    proc.err = err
    return proc


def wait(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str, str]:
    stdout, _ = proc.communicate(timeout=timeout)
    proc.err.seek(0)
    return proc.returncode, stdout, proc.err.read()


def workers(mode: str, out: str, processes: int, *extra: str, devices: int = 1) -> list[subprocess.Popen]:
    port = str(free_port())
    return [start([WORKER, mode, out, port, str(processes), str(i), *extra], devices) for i in range(processes)]


def finish(procs: list[subprocess.Popen], timeout: float = 300) -> list[tuple[int, str, str]]:
    return [wait(p, timeout) for p in procs]


def last_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("[Gloo]")]
    return lines[-1] if lines else ""


def test_two_process_update_equals_one_process_update(tmp_path):
    """Four devices over two processes (two forced host devices each) update as one device does
    on the same batch: gradients averaged, normalizer statistics summed over every process."""
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir(), two.mkdir()
    runs = finish(workers("update", str(one), 1, devices=1) + workers("update", str(two), 2, devices=2))
    for rc, _, stderr in runs:
        assert rc == 0, stderr[-3000:]
    a, b = np.load(one / "update.npz"), np.load(two / "update.npz")
    assert a.files == b.files and len(a.files) > 10
    err = max(float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)))) for k in a.files)
    assert err < 1e-4, err


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A 2-process run whose process 1 is SIGKILLed after its third checkpoint: ``(folder, the
    survivor's (returncode, stderr, seconds from the kill to its end))``."""
    out = str(tmp_path_factory.mktemp("killed"))
    procs = workers("train", out, 2, "100000")
    ckpt_dir = os.path.join(out, "checkpoints")
    deadline = time.monotonic() + 300
    while not os.path.exists(os.path.join(ckpt_dir, "ckpt_000000003.msgpack")):
        assert time.monotonic() < deadline and procs[0].poll() is None, finish(procs, 5)[0][2][-3000:]
        time.sleep(0.1)
    procs[1].send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    rc, _, stderr = wait(procs[0], 120)
    seconds = time.monotonic() - killed_at
    wait(procs[1])
    return out, (rc, stderr, seconds)


def test_a_killed_process_ends_the_others_with_one_line(killed_run):
    _, (rc, stderr, seconds) = killed_run
    assert rc == PEER_LOST_EXIT, stderr[-3000:]
    assert "Traceback" not in stderr
    assert "process 1 stopped answering" in last_line(stderr) and "--resume" in last_line(stderr)
    assert seconds < 60  # the workers' peer timeout is 5 s


def test_two_process_run_resumes_exactly_from_its_last_checkpoint(killed_run, tmp_path):
    """After the kill, --resume on two processes continues from the last checkpoint: redoing the
    last iteration from the one before gives the same checkpoint, every process's carries included."""
    from algos import checkpoint as ckpt

    out, _ = killed_run
    saved = ckpt.list_checkpoints(os.path.join(out, "checkpoints"))
    last = saved[-1]
    copy = str(tmp_path / "resumed")
    shutil.copytree(out, copy)
    os.remove(os.path.join(copy, "checkpoints", os.path.basename(last)))
    runs = finish(workers("train", copy, 2, "1", "--resume"))
    for rc, _, stderr in runs:
        assert rc == 0, stderr[-3000:]
    iteration = int(os.path.basename(last)[5:14])
    assert json.loads(runs[0][1].split("RESULT")[1])["iterations"] == [iteration]
    mine, theirs = (ckpt.restore_checkpoint(p) for p in (ckpt.checkpoint_path(os.path.join(copy, "checkpoints"),
                                                                                iteration), last))
    assert mine[1]["iteration"] == theirs[1]["iteration"] == iteration
    assert mine[1]["env"]["num_processes"] == 2
    assert set(mine[0]["env_state"]) == {"0", "1"}  # both processes' worlds
    assert ckpt.tree_equal(mine[0], theirs[0])


def test_resume_over_another_layout_is_one_line(killed_run, tmp_path):
    from algos import runner
    from tests.toy_env import FAST_COMPILE, ToyCarryEnv, tiny_config

    out, _ = killed_run
    copy = str(tmp_path / "one_process")
    shutil.copytree(out, copy)
    env = ToyCarryEnv(num_envs=8, num_robots=2, episode_length=5, arena=0.6)
    config = tiny_config(num_envs=8, num_steps=4, num_minibatches=2, update_epochs=2)
    with pytest.raises(ValueError, match=r"run over 2 device\(s\) in 2 process\(es\), this one has 1 in 1"):
        runner.train(env, config, copy, 1, resume=True, progress=False, compiler_options=FAST_COMPILE)


def test_unreachable_coordinator_is_one_line():
    proc = start(["-m", "scenarios.train", "--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", "2",
                  "--process-id", "1", "--join-timeout", "3"])
    rc, _, stderr = finish([proc], 120)[0]
    assert rc == PEER_LOST_EXIT
    assert stderr.strip().splitlines() == [last_line(stderr)]
    assert "process 1 of 2: could not join the coordinator" in stderr and "within 3 s" in stderr


def test_worlds_that_do_not_split_over_the_processes_are_one_line(tmp_path):
    port = str(free_port())
    procs = [start(["-m", "scenarios.train", "--robots", "2", "--envs", "3", "--iterations", "1", "--out",
                    str(tmp_path), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                    "--process-id", str(i)]) for i in range(2)]
    for rc, _, stderr in finish(procs, 300):
        assert rc == 1, stderr[-3000:]
        assert last_line(stderr) == ("scenarios.train: --envs 3: the worlds do not split evenly over the run's 2 "
                                     "devices (2 process(es)); use a multiple of 2")
        assert "Traceback" not in stderr


def test_killed_writes_leave_the_previous_files_loadable(tmp_path):
    """A process rewriting a checkpoint, a policy and progress.json (the writers training uses),
    SIGKILLed at random points: each time the newest files load."""
    from algos import checkpoint as ckpt
    from algos.policy_file import load_policy

    rng, iterations = random.Random(0), set()
    for _ in range(4):
        proc = start([WORKER, "write", str(tmp_path), "0", "1", "0"])
        assert proc.stdout.readline().strip() == "READY", wait(proc)[2][-3000:]
        time.sleep(rng.uniform(0.2, 3.0))
        proc.send_signal(signal.SIGKILL)
        wait(proc)
        latest = ckpt.latest_checkpoint(tmp_path / "checkpoints")
        if latest is None:  # killed before its first checkpoint
            continue
        tree, meta = ckpt.restore_checkpoint(latest)
        assert tree["padding"].shape == (4_000_000,) and meta["iteration"] >= 1
        iterations.add(meta["iteration"])
        policy = load_policy(str(tmp_path / "policy"))
        assert policy.meta["progress"]["iteration"] >= 1
        with open(tmp_path / "progress.json") as f:
            assert json.load(f)["iteration"] >= 1
    assert iterations  # at least one kill came after the first files


LOCAL_MINIBATCHES = """
import json
import jax, numpy as np
from algos import ppo
from algos.rollout import make_rollout
from algos.sharding import make_mesh, replicate, shard_update
from algos.ppo_config import make_networks_from_config
from tests.toy_env import FAST_COMPILE, ToyCarryEnv, fast_jit, tiny_config

W = 8
env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
out, mesh = {}, make_mesh()
for local in (False, True):
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2, local_minibatches=local)
    nets = make_networks_from_config(config, env.action_dim)
    state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    ts, state, obs, batch, _ = fast_jit(make_rollout(env, config, nets))(ts, state, obs)
    update = jax.jit(jax.shard_map(ppo.make_update(config, nets, "data"), mesh=mesh,
                                   in_specs=(jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec(None, "data")),
                                   out_specs=(jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec()), check_vma=False))
    hlo = update.lower(replicate(ts, mesh), batch).as_text()
    new, metrics = shard_update(ppo.make_update(config, nets, "data"), mesh, FAST_COMPILE)(ts, batch)
    change = [np.asarray(a, np.float64) - np.asarray(b, np.float64)
              for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(ts.params))]
    out[str(local)] = {"all_gathers": hlo.count("all_gather"), "value_loss": float(metrics["train/value_loss"]),
                       "change": float(np.sqrt(sum(np.sum(c * c) for c in change))),
                       "finite": bool(all(np.isfinite(c).all() for c in change))}
print("RESULT" + json.dumps(out))
"""


def test_local_minibatches_skip_the_all_gather():
    """``local_minibatches``: every device draws its minibatch share from its own samples, so the
    update has no all-gather of the batch, and takes a step of the same size on the same data."""
    from tests.host_devices import run_on_two_host_devices

    out = run_on_two_host_devices(LOCAL_MINIBATCHES)
    gathered, local = out["False"], out["True"]
    assert gathered["all_gathers"] > 0 and local["all_gathers"] == 0
    assert local["finite"] and 0.5 < local["change"] / gathered["change"] < 2.0
    assert abs(local["value_loss"] - gathered["value_loss"]) < 0.2 * abs(gathered["value_loss"])


TINY = ["--ppo-set", "network.hidden_sizes=32,32", "--ppo-set", "network.latent_dim=8", "--ppo-set",
        "network.conv_channels=4,4", "--ppo-set", "num_steps=6", "--ppo-set", "num_minibatches=2",
        "--ppo-set", "update_epochs=2"]


def test_the_training_cli_runs_on_two_processes_and_process_0_writes_the_run(tmp_path):
    """``scenarios.train`` on the simulator over two processes of one host device each: W = 4
    worlds, two per process; one run folder, written by process 0, whose policy loads."""
    from algos.policy_file import load_policy

    port = str(free_port())
    procs = [start(["-m", "scenarios.train", "--robots", "2", "--envs", "4", "--iterations", "1", "--out",
                    str(tmp_path), *TINY, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                    "--process-id", str(i)]) for i in range(2)]
    (rc0, out0, err0), (rc1, out1, err1) = finish(procs, 500)
    assert rc0 == 0 and rc1 == 0, (err0 + err1)[-4000:]
    assert "wrote " in out0 and "wrote " not in out1  # the summary: process 0's alone
    with open(tmp_path / "config.json") as f:
        env = json.load(f)["env"]
    assert (env["num_processes"], env["num_devices"], env["num_envs"]) == (2, 2, 4)
    assert load_policy(str(tmp_path / "policy")).num_robots == 2
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["ckpt_000000001.msgpack"]
