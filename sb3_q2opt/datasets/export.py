"""Replay-buffer export: an SB3 off-policy run's transitions as a dataset."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecEnv

from sb3_q2opt.datasets.format import DatasetError, _DatasetWriter, _EpisodeArrays
from sb3_q2opt.datasets.validate import _layout_converter

__all__ = ["export_replay_buffer"]


def _native_spaces(env: Any) -> tuple[spaces.Space | None, spaces.Space | None, Any]:
    """Observation space, action space and EnvSpec of the single, unwrapped-by-SB3 env."""
    if env is None:
        return None, None, None
    if isinstance(env, str):
        probe = gym.make(env)
        try:
            return probe.observation_space, probe.action_space, probe.spec
        finally:
            probe.close()
    if isinstance(env, VecEnv):
        obs_space = env.get_attr("observation_space", [0])[0]
        act_space = env.get_attr("action_space", [0])[0]
        spec = env.get_attr("spec", [0])[0]
        return obs_space, act_space, spec
    if isinstance(env, gym.Env):
        return env.observation_space, env.action_space, env.spec
    raise DatasetError(f"env must be an env id, a gymnasium Env or an SB3 VecEnv, got {env!r}")


def _unscale(actions: np.ndarray, space: spaces.Space) -> np.ndarray:
    # SB3 off-policy buffers store Box actions scaled to [-1, 1]; datasets hold env actions.
    if (
        isinstance(space, spaces.Box)
        and np.all(np.isfinite(space.low))
        and np.all(np.isfinite(space.high))
    ):
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        out = low + 0.5 * (actions.astype(np.float64) + 1.0) * (high - low)
        return out.astype(space.dtype)
    return actions


def _episode_bounds(dones: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each episode in one env column: ends at dones, then the running one."""
    ends = np.flatnonzero(dones)
    starts = np.concatenate([[0], ends + 1])[: len(ends)].astype(int)
    bounds = [(int(a), int(b)) for a, b in zip(starts, ends + 1, strict=True)]
    if len(ends) == 0 or ends[-1] + 1 < len(dones):
        bounds.append((int(ends[-1] + 1) if len(ends) else 0, len(dones)))
    return bounds


def export_replay_buffer(
    model_or_buffer: Any,
    dataset_id: str,
    env: Any = None,
    *,
    data_path: str | os.PathLike | None = None,
    description: str | None = None,
) -> minari.MinariDataset:
    """Store an SB3 replay buffer's transitions (e.g. an online run's) as a Minari dataset.

    The buffer's env columns are split into episodes at ``dones``; handles ``n_envs >= 1``,
    a wrapped-around buffer (the oldest episode of each column may start mid-episode: episode
    attribute ``starts_mid_episode``) and ``optimize_memory_usage=True`` (whose buffer cannot
    hold the terminal observation of a finished episode: its last frame repeats the previous one,
    attribute ``terminal_observation_missing``; ``done = 1`` there, so no Bellman target uses it).
    The still running episode of each column is stored truncated. Actions are unscaled from
    SB3's [-1, 1] to the env's action space; channel-first image observations (SB3's
    ``VecTransposeImage``) are stored in the env's own layout.

    :param model_or_buffer: an off-policy SB3 model (its ``replay_buffer`` is used), or a
        ``ReplayBuffer`` / ``DictReplayBuffer``
    :param dataset_id: the new dataset's id
    :param env: the env the transitions came from (id, Env or VecEnv): gives the dataset's spaces
        and env spec; default: the model's env, else the buffer's spaces
    :param data_path: datasets root folder (default: Minari's)
    :param description: free text stored in the metadata
    :return: the dataset
    :raises DatasetError: no buffer, an empty one, a malformed or existing id, or spaces that do
        not fit the buffer
    """
    model = None
    buffer = model_or_buffer
    if not isinstance(buffer, (ReplayBuffer, DictReplayBuffer)):
        model = model_or_buffer
        buffer = getattr(model, "replay_buffer", None)
        if not isinstance(buffer, (ReplayBuffer, DictReplayBuffer)):
            raise DatasetError(
                f"dataset {dataset_id!r}: expected an SB3 ReplayBuffer or a model holding one, "
                f"got {type(model_or_buffer).__name__}"
            )
        if env is None:
            env = model.get_env()
    if buffer.size() == 0:
        raise DatasetError(f"dataset {dataset_id!r}: the replay buffer is empty")
    obs_space, act_space, env_spec = _native_spaces(env)
    obs_space = obs_space or buffer.observation_space
    act_space = act_space or buffer.action_space
    is_dict = isinstance(buffer, DictReplayBuffer)
    if is_dict:
        convert = {
            k: _layout_converter(buffer.observation_space[k], obs_space[k], f"observation {k!r}")
            for k in buffer.observations
        }
    else:
        convert = _layout_converter(buffer.observation_space, obs_space, "observation")
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    size, n_envs = buffer.buffer_size, buffer.n_envs

    def take(arrays: Any, rows: np.ndarray, e: int) -> Any:
        if is_dict:
            return {k: convert[k](arrays[k][rows, e]) for k in arrays}
        return convert(arrays[rows, e])

    def cat(a: Any, b: Any) -> Any:
        if is_dict:
            return {k: np.concatenate([a[k], b[k]]) for k in a}
        return np.concatenate([a, b])

    if buffer.full:
        order = np.concatenate([np.arange(buffer.pos, size), np.arange(0, buffer.pos)])
        if optimize:
            order = order[1:]  # the oldest obs was overwritten by the newest next_obs
    else:
        order = np.arange(0, buffer.pos)
    writer = _DatasetWriter(
        dataset_id,
        observation_space=obs_space,
        action_space=act_space,
        env_spec=env_spec,
        data_path=data_path,
        algorithm_name=type(model).__name__ if model is not None else "replay_buffer",
        description=description,
        q2opt_metadata={
            "collector": "export_replay_buffer",
            "buffer_class": type(buffer).__name__,
            "buffer_size": size,
            "n_envs": n_envs,
            "full": bool(buffer.full),
            "optimize_memory_usage": optimize,
            "handle_timeout_termination": bool(buffer.handle_timeout_termination),
            "num_timesteps": getattr(model, "num_timesteps", None),
            "env_id": getattr(env_spec, "id", None),
            "env_kwargs": getattr(env_spec, "kwargs", None),
        },
    )
    try:
        for e in range(n_envs):
            dones = buffer.dones[order, e] > 0.5
            timeouts = buffer.timeouts[order, e] > 0.5
            for k, (a, b) in enumerate(_episode_bounds(dones)):
                rows = order[a:b]
                finished = bool(dones[b - 1])
                obs = take(buffer.observations, rows, e)
                missing = False
                if not optimize:
                    last = take(buffer.next_observations, rows[-1:], e)
                elif finished:
                    last = take(buffer.observations, rows[-1:], e)  # terminal obs not kept
                    missing = True
                else:
                    last = take(buffer.observations, (rows[-1:] + 1) % size, e)
                terms = dones[a:b] & ~timeouts[a:b]
                truncs = dones[a:b] & timeouts[a:b]
                if not finished:
                    truncs[-1] = True  # a running episode, cut where the buffer ends
                actions = _unscale(buffer.actions[rows, e].reshape(len(rows), -1), act_space)
                if isinstance(act_space, spaces.Box):
                    actions = actions.reshape(len(rows), *act_space.shape)
                writer.write_episode(
                    _EpisodeArrays(
                        observations=cat(obs, last),
                        actions=actions,
                        rewards=buffer.rewards[rows, e].astype(np.float64),
                        terminations=terms,
                        truncations=truncs,
                        attrs={
                            "env_index": e,
                            "starts_mid_episode": bool(buffer.full and k == 0),
                            "terminal_observation_missing": missing,
                        },
                    )
                )
    except BaseException:
        writer.finish("failed")
        raise
    writer.finish("complete")
    return writer.dataset()
