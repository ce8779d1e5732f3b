"""Shared fixtures: a tiny untrained policy file and its one-world environment on Warp's CPU.

MuJoCo picks its OpenGL backend when it is first imported (``newtoncarry.sim.simulator`` imports it
through MuJoCo Warp, before any test runs), so the headless one is chosen here."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# One on-disk XLA compilation cache for the whole run, both xdist workers and the subprocess
# tests (they inherit the environment): compile time, not run time, dominates these tests,
# and many of them build the same programs (the same tiny team, the same PPO update). Keyed by
# the program and the JAX version, so a stale entry is never used.
_JAX_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "jax-compile")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _JAX_CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# LLVM -O0 for every XLA program of the run (tests.toy_env.FAST_COMPILE does it per jit where a
# test passes it): 17 % less CPU time over the CLI and evaluation tests, which jit with defaults.
# XLA's older (non-MLIR) CPU fusion emitters compile the N = 2 team's step in 2 s instead of 5
# at the same run time: 4 CPU-minutes less over the run. Toy PPO loops that run for many
# iterations opt back in (tests.toy_env.MANY_ITERATIONS): their programs run 3x slower without.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false").strip()

import pytest  # noqa: E402

TINY_NETWORKS = dict(hidden_sizes=(32, 32), latent_dim=8, conv_channels=(4, 4))


def write_tiny_policy(directory, robots: int = 2, action_gain: float = 100.0, seed: int = 0,
                      learning_rate: float = 1e-3, **config) -> str:
    """An untrained policy file with small networks (``config``: other PPOConfig fields). The
    normalizer has seen random data (so the normalization is not the identity) and the mean
    head is scaled by ``action_gain`` so that the team visibly moves; ``learning_rate`` is the
    adaptive rate it records as its training's last."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from algos import ppo
    from algos.ppo_config import PPOConfig, make_networks_from_config
    from algos.normalizer import init_normalizer, update_normalizer
    from algos.policy_file import save_policy
    from newtoncarry.mdp.observations import observation_shapes
    from tests.toy_env import FAST_COMPILE

    config = PPOConfig.from_flat(num_envs=1, **(TINY_NETWORKS | config))
    networks = make_networks_from_config(config, 16 * robots)
    shapes = {k: observation_shapes(robots)[k] for k in networks.obs_keys}
    rng = np.random.default_rng(seed)  # numpy: eager jax.random takes seconds to compile here
    obs = {k: jnp.asarray(2.0 * rng.normal(size=(64, *s)) + 0.5, jnp.float32) for k, s in shapes.items()}
    key = jax.random.PRNGKey(seed)
    # jitted: eager Flax init takes ~10 s on this CPU
    params = jax.jit(networks.init, compiler_options=FAST_COMPILE)(key, {k: v[:1] for k, v in obs.items()})
    head = params["actor"]["Dense_0"]
    params["actor"]["Dense_0"] = dict(head, kernel=head["kernel"] * action_gain)
    normalizer = update_normalizer(init_normalizer(obs, keys=config.normalize_keys), obs)
    state = ppo.TrainState(params=params, opt_state=None, normalizer=normalizer, lr=jnp.float32(learning_rate),
                           key=key, iteration=jnp.zeros((), jnp.int32))
    return save_policy(str(directory), state, config, {"num_robots": robots, "action_dim": 16 * robots}, shapes,
                       scenario={"robots": robots, "terrain": "flat"})


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory):
    return write_tiny_policy(tmp_path_factory.mktemp("policy") / "tiny")


@pytest.fixture(scope="session")
def tiny_policy(tiny_policy_dir):
    from algos.policy_file import load_policy

    return load_policy(tiny_policy_dir)


@pytest.fixture(scope="session")
def tiny_env(tiny_policy):
    """The tiny policy's environment with one world, as the replay tools build it."""
    from eval.export.replay import replay_env

    return replay_env(tiny_policy, "cpu")


# The files that take longest from empty caches (2 cores), longest first after the two that
# compile most of the Warp kernels, so that no long file starts last while the other worker
# idles (pyproject's --no-loadscope-reorder keeps this order; xdist would order by test count).
SLOW_FILES_FIRST = ("test_model.py", "test_terrain_collider.py", "test_multidevice.py", "test_set_policy.py",
                    "test_runner.py", "test_env.py", "test_mixed_training.py", "test_suite.py", "test_bench.py",
                    "test_graph_capture.py", "test_shipped_policies.py", "test_train_real_env.py",
                    "test_distributed.py")

# The ``slow`` tier (``pytest -m "not slow"`` leaves it out; the full suite, which CI runs, has it):
# file -> (why, its slow tests; None: every test of the file). Simulators cost a Warp build (minutes
# from an empty cache, seconds from a warm one) and XLA programs that call Warp, which the
# persistent compilation cache above cannot keep.
_SIM = "builds a simulator (Warp / MuJoCo Warp kernels) and steps it"
_XLA = "compiles gradients of several architectures (XLA programs)"
SLOW = {
    "test_model.py": ("builds and steps N = 2..6 teams and terrain scenes: most of the suite's Warp compiles", None),
    "test_terrain_collider.py": ("its module fixture builds a Warp collision scene; a team stands on cells", None),
    "test_multidevice.py": ("trains and resumes a team on two host devices in a subprocess", None),
    "test_set_policy.py": ("one PPO update per architecture: many XLA programs to compile", None),
    "test_runner.py": ("trains the toy team for up to 16 PPO iterations", (
        "test_training_improves_reward", "test_resume_matches_straight_run",
        "test_resume_keeps_the_checkpoints_learning_rate_and_warns_only_of_real_changes",
        "test_time_budget_stops_early_with_a_checkpoint",
        "test_a_non_finite_update_stops_the_run_and_keeps_the_last_good_checkpoint",
        "test_report_lines_stand_on_their_own_lines", "test_training_into_a_log_draws_its_bar_only_at_the_start_and_the_end",
        "test_logged_metrics", "test_peak_device_memory_is_logged_where_the_backend_reports_it")),
    "test_env.py": ("builds TeamCarryEnv teams of 1-6 robots and steps them", None),
    "test_mixed_training.py": ("trains mixed-size teams (the toy team and the simulator through the CLI)", None),
    "test_suite.py": ("runs the evaluation suite's --quick experiments on the simulator", (
        "test_the_quick_suite_writes_every_experiment_with_finite_metrics",
        "test_paper_figs_all_draws_every_figure_from_the_suite_files",
        "test_one_experiment_reruns_alone_and_the_summary_keeps_the_others")),
    "test_bench.py": ("builds a team and times its steps and its PPO iteration", (
        "test_benchmark_json_has_every_field_positive", "test_solver_load_shows_moving_teams_need_more_solver_iterations")),
    "test_graph_capture.py": (_SIM + " under every graph-capture variant", None),
    "test_shipped_policies.py": ("rolls the shipped policies out on the simulator", (
        "test_a_shipped_policy_tracks_a_fixed_command_on_the_cpu", "test_the_set_policy_walks_at_a_team_size_it_never_saw")),
    "test_train_real_env.py": ("trains on the simulator twice (straight and resumed)", None),
    "test_distributed.py": ("starts real training processes on localhost (jax.distributed over gloo)", (
        "test_two_process_update_equals_one_process_update", "test_a_killed_process_ends_the_others_with_one_line",
        "test_two_process_run_resumes_exactly_from_its_last_checkpoint", "test_resume_over_another_layout_is_one_line",
        "test_killed_writes_leave_the_previous_files_loadable", "test_local_minibatches_skip_the_all_gather",
        "test_the_training_cli_runs_on_two_processes_and_process_0_writes_the_run")),
    "test_hinge_solref.py": (_SIM, (
        "test_mujocos_values_leave_newtons_rows_bit_identical_and_the_default_is_2_dt",
        "test_a_setting_lands_in_exactly_the_hinge_rows_of_every_world_and_stays_there",
        "test_the_team_keeps_the_setting_through_resets_randomization_and_steps",
        "test_a_stiffer_hinge_closes_the_gap_of_a_loaded_standing_team")),
    "test_scratch.py": (_SIM, (
        "test_the_team_step_asks_for_the_same_blocks_every_time_and_steps_the_same", "test_arena_on_cpu_is_refused",
        "test_python_calls_count_every_uncaptured_run_of_the_callables")),
    "test_sim_api.py": (_SIM + " (one in a fresh interpreter)", None),
    "test_record.py": (_SIM + " (the tiny policy's one-world env)", ("test_mcap_holds_one_message_per_step_on_every_channel",)),
    "test_video.py": (_SIM + " (the tiny policy's one-world env)", (
        "test_newton_body_poses_place_the_mjcf_geoms_where_mujoco_kinematics_does",
        "test_frames_show_the_moving_team_and_the_mp4_holds_them")),
    "test_falls.py": (_SIM, ("test_a_pushed_team_falls_and_the_end_is_recorded",)),
    "test_reward_signal.py": (_SIM, ("test_exploration_noise_costs_the_untrained_team_its_reward_signal",
                                     "test_a_policy_is_measured_under_its_own_sampled_and_mean_actions")),
    "test_scaling.py": (_SIM, ("test_a_one_team_size_policy_runs_at_its_n_and_declines_the_others",)),
    "test_solver_load.py": (_SIM, ("test_policy_mode_reports_each_cap_within_its_limits",)),
    "test_walking_eval.py": (_SIM, (
        "test_an_untrained_team_does_not_walk_the_commanded_distance", "test_evaluation_refuses_staggered_episodes",
        "test_play_writes_one_row_per_world_and_step_at_the_fixed_command",
        "test_the_error_splits_by_commanded_speed_and_direction",
        "test_each_end_is_counted_in_the_class_of_the_command_it_happened_under")),
    "test_policy_file.py": ("trains the simulated team twice through the CLI, or compiles policies of two sizes", (
        "test_init_from_runs_start_at_the_policys_last_learning_rate", "test_round_trip_reproduces_the_actor_within_fp16",
        "test_a_policy_for_another_team_size_is_refused")),
    "test_profile_iteration.py": ("profiles a simulated team's iterations, or the update in a subprocess", (
        "test_profile_json_has_every_piece_positive_and_no_steady_state_compilation",
        "test_the_profiles_shares_are_parts_of_their_wholes",
        "test_update_only_times_the_update_without_the_simulator")),
    "test_gradient_chunks.py": ("compiles and times whole updates (two devices in a subprocess, memory, profile)", (
        "test_chunks_split_each_devices_share_in_the_data_parallel_update",
        "test_the_memory_report_compiles_the_update_and_chunks_shrink_its_temp",
        "test_the_update_profile_times_the_chunked_gradient_and_counts_the_whole_minibatch",
        "test_chunked_gradients_give_the_same_update_over_several_team_sizes",
        "test_chunked_gradients_give_the_same_update_for_the_paper_network")),
    # no simulator, but many XLA programs (an update or a gradient per architecture, size or dtype)
    "test_recipes.py": ("trains a recipe's stages on the toy team and resumes across a boundary; every shipped "
                        "recipe one iteration a stage on the real team",
                        ("test_a_recipe_runs_its_stages_and_resumes_exactly_across_a_stage_boundary",
                         "test_every_shipped_recipe_runs_its_stages_on_the_real_team",
                         "test_a_minimum_length_holds_a_stop_that_is_met_from_the_first_iteration")),
    "test_bf16.py": (_XLA, ("test_set_archs_take_bf16_in_the_cnn_and_token_mlp_on_the_float32_parameters",)),
    "test_ppo.py": (_XLA, ("test_ratio_per_robot_clips_each_robots_joints",)),
    "test_networks.py": (_XLA, (
        "test_a_critic_on_the_actors_scan_latents_has_no_cnn_and_leaves_the_actor_as_it_is",
        "test_a_shared_scan_encoder_is_trained_by_the_value_loss_and_nothing_else_of_the_actor_is",
        "test_actor_and_critic_in_one_pass_is_the_two_calls_with_their_gradient")),
    "test_cnn_dtype.py": (_XLA, ("test_every_arch_and_critic_scan_runs_its_cnns_in_bf16",)),
    "test_compare_runs.py": ("draws the comparison figure of several runs", ("test_figure_and_table",)),
    "test_paper_figs.py": ("draws every figure of the committed results",
                           ("test_all_draws_every_figure_it_picked_and_names_what_it_read",)),
}


# The ``long`` tier, inside the slow one: real multi-process runs and the recipe in miniature, left
# out of the default run so that the suite CI runs stays under 10 minutes on 2 cores
# (``pytest -m long tests`` runs them; ``-m "slow or long"`` is everything).
LONG = {
    "test_distributed.py": SLOW["test_distributed.py"][1],
    "test_recipes.py": SLOW["test_recipes.py"][1],
}


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept
    modules = {}
    for item in items:
        why, tests = SLOW.get(item.path.name, (None, ()))
        modules.setdefault(item.path.name, getattr(item, "module", None))
        if why is not None and (tests is None or getattr(item, "originalname", item.name) in tests):
            item.add_marker(pytest.mark.slow(reason=why))
        if getattr(item, "originalname", item.name) in LONG.get(item.path.name, ()):
            item.add_marker(pytest.mark.long)
    # a renamed test must not leave the slow tier silently
    stale = [f"{name}::{test}" for name, module in modules.items() if module is not None
             for test in (SLOW.get(name, (None, ()))[1] or ()) if not hasattr(module, test)]
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW names tests that do not exist: {', '.join(stale)}")
