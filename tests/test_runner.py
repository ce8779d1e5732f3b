import csv
import dataclasses
import json
import os
import shutil
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from algos import checkpoint as ckpt
from algos import guards, ppo, runner, train_logger
from algos.ppo_config import make_networks_from_config
from newtoncarry.logging import RunLogger, progress_bar
from tests.toy_env import FAST_COMPILE, MANY_ITERATIONS, ToyCarryEnv, fast_jit, tiny_config

W, K = 32, 16  # envs, iterations of the straight run
CONFIG = tiny_config(num_envs=W, num_steps=8, update_epochs=4)


def _env():
    return ToyCarryEnv(num_envs=W, num_robots=2)


def _train(out_dir, iterations, resume=False, progress=False):
    return runner.train(
        _env(), CONFIG, out_dir, iterations, seed=3, resume=resume, checkpoint_every=K // 2,
        progress=progress, compiler_options=MANY_ITERATIONS,
    )


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    ts, history = _train(out, K)
    return out, ts, history


def _csv_rows(path):
    with open(path, newline="") as f:
        lines = f.read().splitlines()
    assert sum(line.startswith("step,") for line in lines) == 1  # exactly one header
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _evaluate(ts, steps=32):
    """Mean reward of the train state's deterministic policy from a fixed reset."""
    env = _env()
    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(123))
    policy = fast_jit(ppo.make_policy(CONFIG, make_networks_from_config(CONFIG, env.action_dim)))
    step = fast_jit(env.step)
    total = 0.0
    for _ in range(steps):
        env_state, obs, reward, *_ = step(env_state, policy(ts.params, ts.normalizer, obs))
        total += float(reward.mean())
    return total / steps


def _checkpointed_params(run_dir):
    raw, _ = ckpt.restore_checkpoint(ckpt.latest_checkpoint(run_dir / "checkpoints"))
    return raw["train_state"]["params"]


def test_training_improves_reward(straight, tmp_path):
    out, _, history = straight
    rewards = np.array([h["rollout/reward_mean"] for h in history])
    assert rewards[-4:].mean() > rewards[:4].mean() + 0.05, rewards
    # Deterministic policy: trained vs untrained (0 iterations, same seed -> same initial params),
    # each the state its run returned and checkpointed last.
    ts_untrained, _ = runner.train(_env(), CONFIG, tmp_path, 0, seed=3, progress=False,
                                   compiler_options=MANY_ITERATIONS)
    ts_trained = straight[1]
    for ts, run_dir in ((ts_untrained, tmp_path), (ts_trained, out)):
        jax.tree.map(np.testing.assert_array_equal, _checkpointed_params(run_dir),
                     serialization.to_state_dict(jax.device_get(ts.params)))
    untrained, trained = _evaluate(ts_untrained), _evaluate(ts_trained)
    assert trained > untrained + 0.1, (untrained, trained)


def test_the_profiled_iteration_is_the_trained_one(straight):
    """``runner.run_iteration`` (what ``eval.perf.profile_iteration`` times) from the run's initial
    state gives the train state and metrics of the run's first iteration."""
    env = _env()
    jit = lambda f: jax.jit(f, compiler_options=MANY_ITERATIONS)  # noqa: E731
    networks = make_networks_from_config(CONFIG, env.action_dim)
    group, update = runner.iteration_parts(env, CONFIG, networks, jit)
    ts, env_states, obs = runner.initial_state(group, CONFIG, networks, jit, seed=3)
    step = runner.run_iteration(group, update, ts, env_states, obs)
    assert step.iteration == 1 and set(step.times) == {f"{k}_s" for k in ("rollout", "update", *runner.HOST_READS)}
    first = straight[2][0]
    for k, v in {**step.rollout_metrics, **step.update_metrics}.items():
        assert v == first[k] or (np.isnan(v) and np.isnan(first[k])), k
    ts_two = runner.run_iteration(group, update, step.ts, step.env_states, step.obs).ts
    assert int(ts_two.iteration) == 2 and not np.array_equal(ts_two.params["actor"]["log_std"],
                                                              step.ts.params["actor"]["log_std"])


def test_resume_matches_straight_run(straight, tmp_path):
    out, ts_straight, hist_straight = straight
    # The split run's first half is the straight run's own (same seed): a copy of its folder
    # without the last checkpoint is a run killed after logging iterations K/2+1..K but before
    # checkpointing them. The resume continues from K/2 and replaces those CSV rows.
    shutil.copytree(out, tmp_path, dirs_exist_ok=True)
    os.remove(ckpt.checkpoint_path(tmp_path / "checkpoints", K))
    ts_resumed, hist_b = _train(tmp_path, K // 2, resume=True)
    assert [h["iteration"] for h in hist_b] == list(range(K // 2 + 1, K + 1))
    assert int(ts_resumed.iteration) == K
    np.testing.assert_array_equal(ts_resumed.key, ts_straight.key)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
        ts_resumed, ts_straight,
    )
    for a, b in zip(hist_b, hist_straight[K // 2:]):  # same rollouts after the resume
        assert a["rollout/reward_mean"] == pytest.approx(b["rollout/reward_mean"], rel=1e-6)
        assert a["train/learning_rate"] == pytest.approx(b["train/learning_rate"], rel=1e-6)
    # One CSV, one header, steps 1..K continuing across the resume.
    rows = _csv_rows(tmp_path / "metrics.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, K + 1))
    assert [os.path.basename(p) for p in ckpt.list_checkpoints(tmp_path / "checkpoints")] == [
        f"ckpt_{K // 2:09d}.msgpack", f"ckpt_{K:09d}.msgpack"]
    with open(tmp_path / "config.json") as f:
        saved = json.load(f)
    assert saved["config"]["num_envs"] == W and saved["env"]["num_robots"] == 2


def test_resume_keeps_the_checkpoints_learning_rate_and_warns_only_of_real_changes(straight, tmp_path):
    out, _, hist_straight = straight
    shutil.copytree(out, tmp_path, dirs_exist_ok=True)
    os.remove(ckpt.checkpoint_path(tmp_path / "checkpoints", K))
    resume = lambda config: runner.train(  # noqa: E731
        _env(), config, tmp_path, 1, seed=3, resume=True, checkpoint_every=K, progress=False,
        compiler_options=MANY_ITERATIONS)
    # Another starting rate (as a resume without the --init-from of the run's first call builds):
    # no warning, and the rate the run had reached continues.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, hist = resume(dataclasses.replace(CONFIG, learning_rate=CONFIG.learning_rate * 7))
    assert hist[0]["train/learning_rate"] == pytest.approx(hist_straight[K // 2]["train/learning_rate"], rel=1e-6)
    os.remove(ckpt.checkpoint_path(tmp_path / "checkpoints", K // 2 + 1))
    with pytest.warns(UserWarning, match="ent_coef"):
        resume(dataclasses.replace(CONFIG, ent_coef=CONFIG.ent_coef + 0.01))


def test_time_budget_stops_early_with_a_checkpoint(tmp_path):
    # A zero budget is spent by the first iteration: the run stops there, checkpointed,
    # and --resume continues from iteration 1.
    _, history = runner.train(_env(), CONFIG, tmp_path, K, seed=3, checkpoint_every=K, progress=False,
                              compiler_options=MANY_ITERATIONS, time_budget_s=0.0)
    assert [h["iteration"] for h in history] == [1]
    assert os.path.basename(ckpt.latest_checkpoint(tmp_path / "checkpoints")) == "ckpt_000000001.msgpack"
    _, more = runner.train(_env(), CONFIG, tmp_path, 2, seed=3, resume=True, progress=False,
                           compiler_options=MANY_ITERATIONS)
    assert [h["iteration"] for h in more] == [2, 3]


class _NaNRewardEnv(ToyCarryEnv):
    """The toy task whose reward turns NaN once its episodes pass step 4 (a blown-up reward term)."""

    def step(self, state, action):
        state, obs, reward, terminated, truncated, info = super().step(state, action)
        return state, obs, jnp.where(state["t"] > 4, jnp.nan, reward), terminated, truncated, info


def test_a_non_finite_update_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    finite = {"train/loss": 1.0, "train/policy_loss": 0.1, "train/value_loss": 0.5}
    guards.check_finite(3, finite, None)
    with pytest.raises(guards.TrainingDiverged, match=r"^iteration 3: the update gave non-finite parameters; "
                                                      r"training stopped \(no checkpoint was written\)"):
        guards.check_finite(3, finite, None, params_finite=False)
    with pytest.raises(guards.TrainingDiverged, match="a non-finite train/value_loss"):
        guards.check_finite(3, finite | {"train/value_loss": float("nan")}, 2)
    # a healthy run keeps its checkpoint; the continuation whose rewards turn NaN (iteration 2,
    # steps 1-8 of each episode) stops there and leaves it the newest
    runner.train(_env(), CONFIG, tmp_path / "run", 1, seed=3, progress=False, compiler_options=MANY_ITERATIONS)
    with pytest.raises(guards.TrainingDiverged, match="iteration 2: .*checkpoint of iteration 1 kept"):
        runner.train(_NaNRewardEnv(num_envs=W, num_robots=2), CONFIG, tmp_path / "run", K, seed=3, resume=True,
                     progress=False, compiler_options=MANY_ITERATIONS)
    assert os.path.basename(ckpt.latest_checkpoint(tmp_path / "run" / "checkpoints")) == "ckpt_000000001.msgpack"


def test_report_lines_stand_on_their_own_lines(tmp_path):
    import contextlib
    import io

    # one stream for both, as in `... 2>&1 > log`: the bar's text must not precede a report line
    both = io.StringIO()
    with contextlib.redirect_stdout(both), contextlib.redirect_stderr(both):
        runner.train(_env(), CONFIG, tmp_path, 2, seed=3, progress=True, compiler_options=MANY_ITERATIONS,
                     report_every=1)
    lines = both.getvalue().replace("\r", "\n").splitlines()
    assert sum(line.startswith("it 1: ") for line in lines) == 1
    assert sum(line.startswith("it 2: ") for line in lines) == 1


def test_training_into_a_log_draws_its_bar_only_at_the_start_and_the_end(tmp_path):
    import contextlib
    import io

    log = io.StringIO()
    with contextlib.redirect_stderr(log):
        runner.train(_env(), CONFIG, tmp_path, 6, seed=3, progress=True, compiler_options=MANY_ITERATIONS)
    draws = [line for line in log.getvalue().replace("\r", "\n").splitlines() if line.startswith("ppo:")]
    assert len(draws) == 2 and "6/6" in draws[-1], draws


def test_a_report_line_shows_no_data_as_a_dash():
    line = train_logger.report_line(3, {"walk/xy_vel_rmse": float("nan"), "walk/swing_height_m": 0.0375,
                                        "perf/samples_per_s": 51234.4})
    assert line.startswith("it 3: xy rmse - m/s") and "swing 3.8 cm" in line and "51234 samples/s" in line
    assert "nan" not in line


def test_logged_metrics(straight):
    out, _, history = straight
    keys = set(history[-1])
    expected = {
        "rollout/reward_mean", "reward/tracking", "curriculum/level", "episode/length@done",
        "episode/return@done", "rollout/episode_length_est", "train/kl", "train/learning_rate",
        "train/policy_loss", "train/value_loss", "train/entropy", "train/grad_norm",
        "perf/samples_per_s", "perf/rollout_time_s", "perf/update_time_s",
    }
    assert expected <= keys, expected - keys
    assert "per_robot_thing" not in keys  # only [W] entries are averaged
    assert history[-1]["curriculum/level"] == pytest.approx(0.5)
    assert 1.0 <= history[-1]["episode/length@done"] <= 32.0
    rows = _csv_rows(out / "metrics.csv")
    assert float(rows[-1]["train/kl"]) == pytest.approx(history[-1]["train/kl"])
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(out / "tb"))


def test_run_logger_new_keys_and_resume(tmp_path):
    with RunLogger(tmp_path) as log:
        log.log({"a": 1.0}, step=1)
        log.log({"a": 2.0, "b": 5.0}, step=2)  # new column -> header widened
        log.log({"a": 3.0, "b": 6.0}, step=3)
    rows = _csv_rows(tmp_path / "metrics.csv")
    assert list(rows[0]) == ["step", "a", "b"]
    assert [(r["step"], r["a"], r["b"]) for r in rows] == [("1", "1", ""), ("2", "2", "5"), ("3", "3", "6")]
    # Resume from a checkpoint at step 2: the stale row 3 goes, numbering continues, no 2nd header.
    with RunLogger(tmp_path, resume_step=2) as log:
        log.log({"a": 30.0, "b": 60.0}, step=3)
        log.log({"a": 40.0, "b": 70.0}, step=4)
    rows = _csv_rows(tmp_path / "metrics.csv")
    assert [(r["step"], r["a"]) for r in rows] == [("1", "1"), ("2", "2"), ("3", "30"), ("4", "40")]
    # A fresh (non-resume) logger starts a new file.
    with RunLogger(tmp_path, tensorboard=False) as log:
        log.log({"c": 1.0}, step=1)
    assert [list(r) for r in _csv_rows(tmp_path / "metrics.csv")] == [["step", "c"]]


def test_logged_values_keep_whole_counts_exact_and_six_digits_of_the_rest(tmp_path):
    values = {"perf/total_samples": 178372608.0, "lr": 7.593750342493877e-05, "loss": -0.123456789,
              "nan": float("nan"), "big": 1.234567891e20}
    with RunLogger(tmp_path, tensorboard=False) as log:
        log.log(values, step=7)
    row = _csv_rows(tmp_path / "metrics.csv")[0]
    assert row["perf/total_samples"] == "178372608" and row["lr"] == "7.59375e-05" and row["loss"] == "-0.123457"
    assert row["nan"] == "nan" and row["big"] == "1.23457e+20"
    for k, v in values.items():
        if k != "nan":
            assert float(row[k]) == pytest.approx(v, rel=5e-6)


def test_a_progress_bar_written_to_a_log_file_redraws_rarely():
    import io

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    def draws(stream):
        bar = progress_bar(total=200, desc="eval", unit="step", stream=stream)
        for _ in range(200):
            bar.update(1)
            bar.last_print_t -= 1.0  # as if a second had passed between steps
        bar.close()
        return stream.getvalue().count("\r")

    # over 200 (simulated) seconds, a log gets a line each 30 s, a terminal a redraw each second
    assert draws(io.StringIO()) <= 200 // 30 + 2
    assert draws(Terminal()) > 100


def test_an_observation_added_after_the_checkpoint_keeps_its_fresh_value():
    # a run checkpointed before the env gained an observation view still resumes
    fresh = {"proprio": np.zeros((2, 3), np.float32), "robot_anchor": np.ones((2, 2, 3), np.float32)}
    saved = {"proprio": np.full((2, 3), 7.0, np.float32)}
    restored = runner._restore_obs(fresh, saved)
    np.testing.assert_array_equal(restored["proprio"], saved["proprio"])
    np.testing.assert_array_equal(restored["robot_anchor"], fresh["robot_anchor"])


def test_peak_device_memory_is_logged_where_the_backend_reports_it(tmp_path, monkeypatch):
    """On a GPU each iteration's row carries the run's peak memory (JAX's allocator plus Warp's
    pool), which is what says how many arms or worlds fit on one card; the CPU reports none."""
    import newtoncarry.sim.device_memory as device_memory

    assert device_memory.peak_memory_gb() is None  # this CPU backend reports nothing

    class Card:
        def memory_stats(self):
            return {"peak_bytes_in_use": 6_000_000_000, "bytes_in_use": 1}

    with monkeypatch.context() as patched:
        patched.setattr(jax, "devices", lambda *backend: [Card()])
        assert device_memory.peak_memory() == {"jax_peak_bytes": 6_000_000_000}
        assert device_memory.peak_memory_gb() == pytest.approx(6.0)
    monkeypatch.setattr(train_logger, "peak_memory_gb", lambda: 6.0)  # the runner's reading, as on a card
    _, history = runner.train(_env(), CONFIG, tmp_path, 2, seed=3, progress=False, compiler_options=FAST_COMPILE)
    assert all(row["perf/peak_memory_gb"] == pytest.approx(6.0) for row in history)
    assert float(_csv_rows(tmp_path / "metrics.csv")[-1]["perf/peak_memory_gb"]) == pytest.approx(6.0)
