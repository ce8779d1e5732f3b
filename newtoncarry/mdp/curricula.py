"""Curricula of the team MDP: the command level (by tracking) and the terrain row (by distance)
of each world, judged when its episode ends; and how the worlds spread over the grid's columns."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def curriculum_tracking(tracking_sum, steps, max_steps: int, cfg):
    """The episode's mean tracking score as the command curriculum judges it: over the full
    episode length (``cfg.mean_over_full_episode``, legged_gym) or over the steps run."""
    return tracking_sum / (max_steps if cfg.mean_over_full_episode else jnp.maximum(steps, 1))


def update_command_level(level, mean_tracking, done, cfg):
    """Promote above ``promote_threshold`` x max tracking reward (1), demote below
    ``demote_threshold``; only for worlds whose episode just ended."""
    up = done & (mean_tracking > cfg.promote_threshold)
    down = done & (mean_tracking < cfg.demote_threshold)
    return jnp.clip(level + up.astype(jnp.int32) - down.astype(jnp.int32), 0, cfg.num_levels - 1)


def world_columns(num_worlds: int, num_columns: int, weights: tuple[float, ...] = ()) -> np.ndarray:
    """[W] int32 column of each world: shares as ``weights`` (equal when empty), interleaved so
    that any run of consecutive worlds mixes the types; equal weights give ``i % num_columns``."""
    share = np.full(num_columns, 1.0 / num_columns) if not weights else np.asarray(weights, float) / sum(weights)
    counts = np.zeros(num_columns)
    column = np.empty(num_worlds, np.int32)
    for i in range(num_worlds):  # each world goes to the column furthest below its share so far
        column[i] = np.argmax((i + 1) * share - counts)
        counts[column[i]] += 1
    return column


def column_level_weights(columns: tuple[str, ...], terrain_column: np.ndarray) -> dict[str, jnp.ndarray]:
    """``{tile type: [W] weights}`` whose dot product with the worlds' terrain levels is the mean
    level of that type's worlds (``terrain_column[i]``: world i's column). A mixed grid's overall
    mean hides which type holds the teams back, so the curriculum logs one per type; empty for a
    one-type grid, and types with no world are left out."""
    if len(columns) < 2:
        return {}
    on_column = np.arange(len(columns))[:, None] == np.asarray(terrain_column)[None, :]
    return {name: jnp.asarray(row / row.sum(), jnp.float32) for name, row in zip(columns, on_column) if row.any()}


def terrain_curriculum_distance(episode, cfg) -> jnp.ndarray:
    """[W] the distance the terrain curriculum judges (``cfg.terrain_distance``) from the env's
    ``EpisodeStats``: covered along the command, or the displacement from the spawn point."""
    return episode.walk_sums["progress_m"] if cfg.terrain_distance == "along_command" else episode.travelled


def update_terrain_level(level, travelled, command_distance, done, cfg, num_levels):
    """Next row when the payload travelled more than ``terrain_promote`` x the commanded
    distance, previous row below ``terrain_demote``; short commanded distances keep the row.
    ``travelled``: the distance that ``cfg.terrain_distance`` names."""
    judged = done & (command_distance >= cfg.min_command_distance)
    up = judged & (travelled > cfg.terrain_promote * command_distance)
    down = judged & (travelled < cfg.terrain_demote * command_distance)
    return jnp.clip(level + up.astype(jnp.int32) - down.astype(jnp.int32), 0, num_levels - 1)
