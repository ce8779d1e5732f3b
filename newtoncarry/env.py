"""The paper's MDP over W worlds of one N-robot team, as pure JAX functions.

``env.reset(key) -> (state, obs)`` and ``env.step(state, action) -> (state, obs, reward,
terminated, truncated, info)`` are jittable; the physics runs inside them through
``bridge.SimFunctions`` (a Warp graph), so a whole rollout is one ``lax.scan`` with no
host round trip. Worlds that end an episode are reset inside ``step`` (auto-reset):
``obs`` is then the new episode's first observation and ``info["final_obs"]`` the last
one of the old episode (PPO bootstraps time-outs from it).

The pieces are declared as terms, like Isaac Lab's manager-based envs: observations in
``newtoncarry.mdp.observations`` (Table II), rewards in ``newtoncarry.mdp.rewards`` (Table III),
terminations in ``newtoncarry.mdp.terminations``, curricula in ``newtoncarry.mdp.curricula``,
the walking sums and feet timers in ``newtoncarry.mdp.metrics``. ``step`` runs the stages in
order: actions to joint targets (legs and arm scaled separately) and the push at 15 s; physics; the non-finite guard (a world whose
state turns non-finite is zeroed, terminated and counted in ``info["nan_resets"]``);
terminations and the 30 s truncation (a solver failure, ``terminations.SIM_FAILURES``, also leaves
the walking metrics); feet air time; rewards; episode statistics; curricula; command
resampling at 20 s; the reset of the done worlds with freshly sampled tile, heading, friction,
payload mass, command and push.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import newtoncarry.mdp.metrics as metrics
import newtoncarry.mdp.observations as observations
import newtoncarry.mdp.rewards as rw
from newtoncarry.config import EnvConfig, validate_env_config
from newtoncarry.frames import GRAVITY, quat_rotate_inverse
from newtoncarry.joints import NUM_JOINTS, NUM_LEG_JOINTS
from newtoncarry.mdp.curricula import (column_level_weights, curriculum_tracking, terrain_curriculum_distance,
                                       update_command_level, update_terrain_level, world_columns)
from newtoncarry.mdp.metrics import WALK_SUMS, feet_air_time, swing_peaks, walking_episode_values, walking_increments
from newtoncarry.mdp.terminations import (TERMINATIONS, contact_capacity_overflow, guard_non_finite, left_terrain,
                                          sim_failure, terrain_bounds)
from newtoncarry.overrides import replace
from newtoncarry.sim.bridge import SimFunctions
from newtoncarry.sim.robot import effort_limits
from newtoncarry.sim.simulator import MixedTeamSim, TeamSim

observation_size = observations.proprio_size  # Table II without the scans: 6 + 58 N


class EnvState(NamedTuple):
    key: jax.Array
    t: jnp.ndarray  # [W] int32 control steps into the episode
    command: jnp.ndarray  # [W, 3]
    command_level: jnp.ndarray  # [W] int32
    terrain_level: jnp.ndarray  # [W] int32
    terrain_column: jnp.ndarray  # [W] int32
    spawn_xy: jnp.ndarray  # [W, 2]
    push_velocity: jnp.ndarray  # [W, 3] applied at push_time
    actions: jnp.ndarray  # [W, N, 16] previous actions
    joint_vel: jnp.ndarray  # [W, N, 16] previous joint velocities
    air_time: jnp.ndarray  # [W, N, 4]
    swing_peak: jnp.ndarray  # [W, N, 4] highest foot clearance of the swing so far [m]
    last_contact: jnp.ndarray  # [W, N, 4] bool
    episode_sums: dict  # name -> [W] weighted reward sums
    episode_tracking: jnp.ndarray  # [W] sum of tracking scores
    command_distance: jnp.ndarray  # [W] integral of |v*_xy| dt [m]
    walk_sums: dict  # name -> [W] per-episode sums of the walking metrics (metrics.WALK_SUMS)
    nan_resets: jnp.ndarray  # [] int32 running count
    overflow_resets: jnp.ndarray  # [] int32
    episodes: jnp.ndarray  # [] int32


class TeamCarryEnv:
    """Batched collaborative-carrying environment for one team size."""

    def __init__(self, cfg: EnvConfig, sim: TeamSim | None = None):
        validate_env_config(cfg)
        self.cfg = cfg
        self.sim = sim if sim is not None else TeamSim(cfg.model, friction_floor=cfg.randomization.friction_range[0])
        self.fns = SimFunctions(self.sim, graph_mode=cfg.model.sim.capture.graph_mode)
        self.num_envs = W = self.sim.num_worlds
        self.num_robots = N = self.sim.num_robots
        self.action_dim = NUM_JOINTS * N
        self.dt = self.sim.control_dt
        self.max_steps = int(round(cfg.episode_length / self.dt))
        self.push_step = int(round(cfg.randomization.push_time / self.dt))
        self.resample_step = int(round(cfg.commands.resample_time / self.dt))
        self.default_q = jnp.asarray(self.sim.default_q)
        self.action_scales = jnp.asarray([cfg.action_scale] * NUM_LEG_JOINTS
                                         + [cfg.arm_action_scale] * (NUM_JOINTS - NUM_LEG_JOINTS))
        self.effort_limit = jnp.asarray(effort_limits(cfg.model.robot))
        grid = self.sim.terrain
        self.tile_centers = jnp.asarray(grid.tile_centers, dtype=jnp.float32)
        self.num_levels, self.num_columns = grid.tile_centers.shape[:2]
        self.terrain_column = jnp.asarray(world_columns(W, self.num_columns, cfg.model.terrain.column_weights))
        self.column_level_weights = column_level_weights(grid.columns, np.asarray(self.terrain_column))
        #: xy box the payload and bases must stay in (``terrain_edge_margin``); None on a ground plane
        self.terrain_bounds = None if grid.is_flat else terrain_bounds(grid, cfg.terrain_edge_margin)
        self.reward_names = tuple(rw.active_terms(cfg.rewards))
        #: per-world shapes of the observations the networks read
        self.observation_shapes = observations.observation_shapes(N)
        self.anchors = jnp.asarray(self.sim.team.anchors, jnp.float32)  # [N, 3] payload frame

    # ------------------------------------------------------------------ sampling
    def _command_ranges(self, level):
        c = self.cfg.commands
        return c.range_fraction(level.astype(jnp.float32))[:, None] * jnp.array(c.maxima)

    def _sample_commands(self, key, level):
        r = self._command_ranges(level)
        command = jax.random.uniform(key, r.shape, minval=-r, maxval=r)
        slow = jnp.linalg.norm(command[:, :2], axis=1, keepdims=True) < self.cfg.commands.min_lin_speed
        return command.at[:, :2].set(jnp.where(slow, 0.0, command[:, :2]))

    def joint_targets(self, actions):
        """PD targets ``[W, N, 16]`` for clipped actions ``[W, N, 16]``: default pose + scale x action."""
        return self.default_q + self.action_scales * actions

    def _sample_push(self, key):
        rc = self.cfg.randomization
        k1, k2 = jax.random.split(key)
        speed = jax.random.uniform(k1, (self.num_envs,), minval=rc.push_speed_range[0], maxval=rc.push_speed_range[1])
        if rc.push_direction == "sphere":
            d = jax.random.normal(k2, (self.num_envs, 3))
            d = d / jnp.maximum(jnp.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        elif rc.push_direction == "fixed":
            v = jnp.asarray(rc.push_vector, jnp.float32)
            d = jnp.broadcast_to(v / jnp.linalg.norm(v), (self.num_envs, 3))
        else:
            a = jax.random.uniform(k2, (self.num_envs,), minval=-jnp.pi, maxval=jnp.pi)
            d = jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], axis=1)
        return speed[:, None] * d

    def _sample_reset(self, key, terrain_level, column):
        """Spawn [W, 4], friction [W], payload mass [W] for freshly reset worlds."""
        rc = self.cfg.randomization
        k1, k2, k3, k4 = jax.random.split(key, 4)
        W = self.num_envs
        center = self.tile_centers[terrain_level, column]
        xy = center + jax.random.uniform(k1, (W, 2), minval=-rc.spawn_jitter, maxval=rc.spawn_jitter)
        yaw = jax.random.uniform(k2, (W,), minval=-jnp.pi, maxval=jnp.pi) if rc.spawn_yaw else jnp.zeros(W)
        spawn = jnp.concatenate([xy, jnp.zeros((W, 1)), yaw[:, None]], axis=1)  # spawn pads are at z = 0
        friction = jax.random.uniform(k3, (W,), minval=rc.friction_range[0], maxval=rc.friction_range[1])
        mass = jax.random.uniform(k4, (W,), minval=rc.payload_mass_range[0], maxval=rc.payload_mass_range[1])
        return spawn.astype(jnp.float32), friction, mass

    # ------------------------------------------------------------------ observations
    def quantities(self, ro, state: EnvState, actions, terminated, first_contact, air_time) -> rw.TeamQuantities:
        """What the reward terms read, in the frames they need."""
        qp = ro["payload_pose"][:, 3:]
        qb = ro["base_pose"][..., 3:]
        return rw.TeamQuantities(
            command=state.command,
            payload_lin_vel=quat_rotate_inverse(qp, ro["payload_vel"][:, :3]),
            payload_ang_vel=quat_rotate_inverse(qp, ro["payload_vel"][:, 3:]),
            payload_gravity=quat_rotate_inverse(qp, jnp.broadcast_to(GRAVITY, qp.shape[:-1] + (3,))),
            base_lin_vel=quat_rotate_inverse(qb, ro["base_vel"][..., :3]),
            base_ang_vel=quat_rotate_inverse(qb, ro["base_vel"][..., 3:]),
            base_gravity=quat_rotate_inverse(qb, jnp.broadcast_to(GRAVITY, qb.shape[:-1] + (3,))),
            base_height=observations.height_above_terrain(ro["height_scan"]),
            joint_vel=ro["joint_qd"],
            prev_joint_vel=state.joint_vel,
            joint_tau=ro["joint_tau"],
            effort_limit=self.effort_limit,
            actions=actions,
            prev_actions=state.actions,
            leg_contact=ro["leg_contact"] > self.cfg.contact_threshold,
            first_contact=first_contact,
            air_time=air_time,
            foot_clearance=ro["foot_clearance"],
            foot_speed=ro["foot_speed"],
            terminated=terminated,
            dt=self.dt,
        )

    def observe(self, ro, command, actions) -> dict:
        """Table II's observations (``newtoncarry.mdp.observations``) of the read-out ``ro``."""
        return observations.observe(observations.ObsInputs(ro, command, actions, self.default_q, self.anchors,
                                                           self.cfg))

    # ------------------------------------------------------------------ API
    def reset(self, key) -> tuple[EnvState, dict]:
        W, N, cc = self.num_envs, self.num_robots, self.cfg.curriculum
        key, k_lvl, k_cmd, k_push, k_reset, k_t = jax.random.split(key, 6)
        top = min(cc.initial_max_level, self.num_levels - 1)
        terrain_level = jax.random.randint(k_lvl, (W,), min(cc.initial_min_level, top), top + 1)
        cc_cmd = self.cfg.commands
        start_level = cc_cmd.initial_level if cc_cmd.curriculum else cc_cmd.num_levels - 1
        command_level = jnp.full((W,), start_level, dtype=jnp.int32)
        spawn, friction, mass = self._sample_reset(k_reset, terrain_level, self.terrain_column)
        ro = self.fns.reset(jnp.ones(W, jnp.int32), spawn, friction, mass)
        t0 = (jax.random.randint(k_t, (W,), 0, self.max_steps) if self.cfg.random_initial_time
              else jnp.zeros(W, jnp.int32))
        zeros = jnp.zeros((W, N, NUM_JOINTS))
        state = EnvState(
            key=key, t=t0.astype(jnp.int32), command=self._sample_commands(k_cmd, command_level),
            command_level=command_level, terrain_level=terrain_level.astype(jnp.int32),
            terrain_column=self.terrain_column, spawn_xy=spawn[:, :2], push_velocity=self._sample_push(k_push),
            actions=zeros, joint_vel=ro["joint_qd"], air_time=jnp.zeros((W, N, 4)), swing_peak=jnp.zeros((W, N, 4)),
            last_contact=jnp.zeros((W, N, 4), dtype=bool),
            episode_sums={name: jnp.zeros(W) for name in self.reward_names}, episode_tracking=jnp.zeros(W),
            command_distance=jnp.zeros(W), walk_sums={name: jnp.zeros(W) for name in WALK_SUMS},
            nan_resets=jnp.zeros((), jnp.int32),
            overflow_resets=jnp.zeros((), jnp.int32), episodes=jnp.zeros((), jnp.int32),
        )
        return state, self.observe(ro, state.command, zeros)

    def step(self, state: EnvState, action):
        """One control step of every world, in the stages of the module docstring."""
        cfg, W = self.cfg, self.num_envs
        actions = self.clip_actions(action)
        ro, finite = guard_non_finite(self.simulate(state, actions))
        t = state.t + 1
        ended = {name: f(ro, finite, cfg) for name, f in TERMINATIONS.items()}
        terminated = jnp.any(jnp.stack(list(ended.values())), axis=0)
        off_grid = left_terrain(ro, self.terrain_bounds)
        truncated = ((t >= self.max_steps) | off_grid) & ~terminated
        done = terminated | truncated

        contact, first_contact, air_time = feet_air_time(state.air_time, state.last_contact, ro["foot_force"],
                                                         cfg.contact_threshold, self.dt)
        q = self.quantities(ro, state, actions, terminated, first_contact, air_time)
        terms = rw.weighted_terms(q, cfg.rewards)
        reward = rw.total_reward(terms, cfg.rewards.only_positive_total)
        landed, landed_peak, swing_peak = swing_peaks(state.swing_peak, ro["foot_clearance"], first_contact,
                                                      air_time, contact | state.last_contact)
        air_time = air_time * ~(contact | state.last_contact)  # feet on the ground start a new swing

        episode = self.accumulate_episode(state, q, terms, ro, sim_failure(ended))
        command_level, terrain_level = self.update_curricula(state, episode, t, done)

        key, k_cmd, k_new_cmd, k_push, k_reset = jax.random.split(state.key, 5)
        resample = (t == self.resample_step)[:, None]
        command = jnp.where(resample, self._sample_commands(k_cmd, command_level), state.command)
        final_obs = self.observe(ro, command, actions)

        # Reset the done worlds: the simulator resets them in place; their state starts afresh.
        spawn, friction, mass = self._sample_reset(k_reset, terrain_level, state.terrain_column)
        ro_new = self.fns.reset(done.astype(jnp.int32), spawn, friction, mass)
        d1, d3 = done[:, None], done[:, None, None]
        new_command = jnp.where(d1, self._sample_commands(k_new_cmd, command_level), command)
        actions_kept = jnp.where(d3, 0.0, actions)
        ro_obs = {k: jnp.where(done.reshape((W,) + (1,) * (v.ndim - 1)), ro_new[k], v) for k, v in ro.items()}

        info = self.step_info(state, q, terms, ro, ended, finite, t, done, episode, command_level, terrain_level)
        info[metrics.LEFT_TERRAIN] = (off_grid & ~terminated).astype(jnp.float32)
        info[metrics.FINAL_OBS] = final_obs
        info[metrics.ROBOTS] = {k: ro[k] for k in metrics.ROBOT_READOUTS} | {
            metrics.SWING_LANDED: landed, metrics.SWING_PEAK: landed_peak}
        # [W] swings that ended this step and the sum of their peaks (metrics.SWING_HEIGHT)
        info[metrics.SWINGS] = jnp.sum(landed, axis=(1, 2)).astype(jnp.float32)
        info[metrics.SWING_PEAK_SUM] = jnp.sum(landed_peak, axis=(1, 2))
        new_state = EnvState(
            key=key, t=jnp.where(done, 0, t), command=new_command, command_level=command_level,
            terrain_level=terrain_level, terrain_column=state.terrain_column,
            spawn_xy=jnp.where(d1, spawn[:, :2], state.spawn_xy),
            push_velocity=jnp.where(d1, self._sample_push(k_push), state.push_velocity),
            actions=actions_kept, joint_vel=ro_obs["joint_qd"],
            air_time=jnp.where(d3, 0.0, air_time), swing_peak=jnp.where(d3, 0.0, swing_peak),
            last_contact=jnp.where(d3, False, contact),
            episode_sums={k: jnp.where(done, 0.0, v) for k, v in episode.reward_sums.items()},
            episode_tracking=jnp.where(done, 0.0, episode.tracking),
            command_distance=jnp.where(done, 0.0, episode.command_distance),
            walk_sums={k: jnp.where(done, 0.0, v) for k, v in episode.walk_sums.items()},
            nan_resets=info["nan_resets"], overflow_resets=info["overflow_resets"],
            episodes=state.episodes + jnp.sum(done).astype(jnp.int32),
        )
        obs = self.observe(ro_obs, new_command, actions_kept)
        return new_state, obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ stages of step
    def clip_actions(self, action):
        """Policy output ``[W, 16 N]`` -> clipped actions ``[W, N, 16]``."""
        actions = action.reshape(self.num_envs, self.num_robots, NUM_JOINTS)
        return jnp.clip(actions, -self.cfg.clip_actions, self.cfg.clip_actions)

    def simulate(self, state: EnvState, actions) -> dict:
        """Physics for one control step: PD targets from the actions, the push at its time."""
        push = jnp.where((state.t == self.push_step)[:, None], state.push_velocity, 0.0)
        return self.fns.step(self.joint_targets(actions).astype(jnp.float32), push.astype(jnp.float32))

    def accumulate_episode(self, state: EnvState, q: rw.TeamQuantities, terms: dict, ro: dict,
                           failed) -> "EpisodeStats":
        """The running per-episode sums, with this step added (its walking values only where the
        physics did not fail, ``failed`` [W])."""
        walk = walking_increments(q.command, q.payload_lin_vel, q.payload_ang_vel, self.dt)
        walk = {k: jnp.where(failed, 0.0, v) for k, v in walk.items()}
        return EpisodeStats(
            reward_sums={k: state.episode_sums[k] + terms[k] for k in self.reward_names},
            tracking=state.episode_tracking + rw.tracking_score(q, self.cfg.rewards),
            command_distance=state.command_distance + jnp.linalg.norm(state.command[:, :2], axis=1) * self.dt,
            walk_sums={k: state.walk_sums[k] + v for k, v in walk.items()},
            travelled=jnp.linalg.norm(ro["payload_pose"][:, :2] - state.spawn_xy, axis=1),
        )

    def update_curricula(self, state: EnvState, episode: "EpisodeStats", t, done):
        """(command level, terrain level) after the episodes that end now were judged."""
        cfg = self.cfg
        command_level = state.command_level
        if cfg.commands.curriculum:
            command_level = update_command_level(
                command_level, curriculum_tracking(episode.tracking, t, self.max_steps, cfg.commands), done,
                cfg.commands)
        terrain_level = update_terrain_level(state.terrain_level, terrain_curriculum_distance(episode, cfg.curriculum),
                                             episode.command_distance, done, cfg.curriculum, self.num_levels)
        return command_level, terrain_level

    def step_info(self, state, q, terms, ro, ended, finite, t, done, episode, command_level, terrain_level) -> dict:
        """What a step reports besides its observations: per-world values ``[W]`` (the runner
        logs their means), per-episode values ``episode/*`` (meaningful where the episode
        ended; logged as ``episode/<name>@done``) and scalars under ``"log"``."""
        n_done = jnp.sum(done)
        info = {metrics.REWARD + k: v for k, v in terms.items()}
        info.update({metrics.TERMINATION + k: v.astype(jnp.float32) for k, v in ended.items()})
        info.update({
            "tracking": rw.tracking_score(q, self.cfg.rewards),
            "payload_lin_vel": q.payload_lin_vel,  # [W, 3] payload frame, before any reset
            "payload_ang_vel": q.payload_ang_vel,
            "payload_force": ro["payload_force"],  # [W, 3] world frame
            "hinge_error_m": jnp.max(ro["hinge_error"], axis=1),  # [W] worst tip-anchor gap of the team
            "payload_tilt_rad": jnp.arccos(jnp.clip(-q.payload_gravity[:, 2], -1.0, 1.0)),
            # [W] the joints' mechanical power, sum of |tau x qd| (the cost of transport's numerator)
            "mechanical_power_w": jnp.sum(jnp.abs(ro["joint_tau"] * ro["joint_qd"]), axis=(1, 2)),
            "command": state.command,  # [W, 3] the command this step was rewarded against
            "curriculum/terrain_level": terrain_level.astype(jnp.float32),
            "curriculum/command_level": command_level.astype(jnp.float32),
            "done": done.astype(jnp.float32),
            "sim_failure": sim_failure(ended).astype(jnp.float32),  # [W] see terminations.SIM_FAILURES
            "nan_resets": state.nan_resets + jnp.sum(~finite),
            "overflow_resets": state.overflow_resets + jnp.sum(ended["constraint_overflow"]),
            "contact_overflow_steps": jnp.any(contact_capacity_overflow(ro)).astype(jnp.int32),
            metrics.EPISODE + "length_s": t.astype(jnp.float32) * self.dt,
            metrics.EPISODE + "mean_tracking": episode.tracking / jnp.maximum(t, 1),
            metrics.EPISODE + "travelled_m": episode.travelled,
            metrics.EPISODE + "command_distance_m": episode.command_distance,
            **walking_episode_values(episode.walk_sums, t),
            **{metrics.EPISODE + k: v / self.cfg.episode_length for k, v in episode.reward_sums.items()},
        })
        info[metrics.LOG] = {  # scalars, logged as given
            "counters/nan_resets": info["nan_resets"].astype(jnp.float32),
            "counters/overflow_resets": info["overflow_resets"].astype(jnp.float32),
            "counters/contact_overflow": info["contact_overflow_steps"].astype(jnp.float32),
            "counters/episodes": (state.episodes + n_done).astype(jnp.float32),
            **{f"curriculum/terrain_level/{name}": weights @ terrain_level.astype(jnp.float32)
               for name, weights in self.column_level_weights.items()},
        }
        return info

    def with_command(self, state: EnvState, obs: dict, command) -> tuple[EnvState, dict]:
        """``state`` and ``obs`` with every world's command set to ``command`` ([3] or [W, 3],
        payload frame), for evaluations that drive the team with fixed commands."""
        command = jnp.broadcast_to(jnp.asarray(command, jnp.float32), (self.num_envs, 3))
        cfg = self.cfg
        scaled = command * jnp.array([cfg.lin_vel_scale, cfg.lin_vel_scale, cfg.ang_vel_scale])
        obs = dict(obs, proprio=obs["proprio"].at[:, :3].set(scaled), payload=obs["payload"].at[:, :3].set(scaled))
        return state._replace(command=command), obs

    # Exact resume: the JAX state plus a snapshot of the simulator's buffers.
    def save_state(self, state: EnvState) -> dict:
        return {"env": jax.tree_util.tree_map(np.asarray, state), "sim": self.sim.snapshot()}

    def restore_state(self, saved: dict) -> EnvState:
        self.sim.restore(saved["sim"])
        return jax.tree_util.tree_map(jnp.asarray, EnvState(**saved["env"]) if isinstance(saved["env"], dict)
                                      else saved["env"])


class EpisodeStats(NamedTuple):
    """Running per-episode sums of every world ([W] each), this step included."""

    reward_sums: dict  # reward term -> weighted sum
    tracking: jnp.ndarray  # sum of the tracking scores
    command_distance: jnp.ndarray  # integral of |v*_xy| dt [m]
    walk_sums: dict  # metrics.WALK_SUMS
    travelled: jnp.ndarray  # payload xy displacement from the spawn point [m]


def make_device_envs(cfg: EnvConfig, devices: list[str]) -> list[TeamCarryEnv]:
    """One environment per device for data-parallel training: W = ``cfg.model.num_worlds``
    is split evenly, and each share gets its own simulator built on its device (its own
    Newton model, MuJoCo Warp solver and captured graph, allocated under that device)."""
    G, W = len(devices), cfg.model.num_worlds
    if G < 1 or W % G:
        raise ValueError(f"{W} worlds do not split evenly over {G} devices {devices}")
    import warp as wp

    envs = []
    for device in devices:
        model = replace(cfg.model, num_worlds=W // G, sim=replace(cfg.model.sim, device=device))
        with wp.ScopedDevice(device):
            envs.append(TeamCarryEnv(replace(cfg, model=model)))
    return envs


class MixedTeamEnv:
    """Several team sizes in one batch, on a :class:`sim.MixedTeamSim` (one model and
    solver per N, cheaper than padding: ``eval/perf/bench.py --sections mixed``).
    Observations, actions, rewards and infos are dicts keyed by N."""

    def __init__(self, cfgs: dict[int, EnvConfig]):
        for n, c in cfgs.items():
            validate_env_config(c)
        self.sim = MixedTeamSim({n: c.model for n, c in cfgs.items()})
        self.envs = {n: TeamCarryEnv(c, sim=self.sim.sims[n]) for n, c in sorted(cfgs.items())}

    def reset(self, key):
        keys = jax.random.split(key, len(self.envs))
        out = {n: env.reset(k) for (n, env), k in zip(self.envs.items(), keys)}
        return {n: s for n, (s, _) in out.items()}, {n: o for n, (_, o) in out.items()}

    def step(self, state, action):
        out = {n: env.step(state[n], action[n]) for n, env in self.envs.items()}
        return tuple({n: o[i] for n, o in out.items()} for i in range(6))
