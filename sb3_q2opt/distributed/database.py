"""The paper's "database of episodes": every episode the replay accepts, in a Minari dataset.

It is written with the crash-safe writer of :mod:`sb3_q2opt.datasets` (each episode committed
before the replay acknowledges it), in the env's own layout (images as the env gives them,
actions unscaled), so it is an ordinary dataset: ``minari.load_dataset``, ``q2opt train
--dataset`` and batch RL read it. Each episode keeps its distributed id as attributes
(``collector``, ``incarnation``, ``n``) and the weights version it was acted with. A restarted
replay, or a resumed run, rebuilds itself from it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from gymnasium import spaces

from sb3_q2opt.datasets.export import _unscale
from sb3_q2opt.datasets.format import (
    _MAIN_FILE,
    DatasetError,
    _datasets_root,
    _DatasetWriter,
    _EpisodeArrays,
)
from sb3_q2opt.datasets.validate import _layout_converter, check_spaces, load
from sb3_q2opt.distributed.episodes import EpisodeId, EpisodeRecord

__all__ = ["EpisodeDatabase", "dataset_records"]

ROLE = "distributed-episode-database"


def _converters(stored: spaces.Space, target: spaces.Space) -> Any:
    if isinstance(stored, spaces.Dict):
        parts = {k: _layout_converter(stored[k], target[k], k) for k in stored.spaces}
        return lambda obs: {k: parts[k](v) for k, v in obs.items()}
    return _layout_converter(stored, target, "observations")


def _scale(actions: np.ndarray, space: spaces.Space) -> np.ndarray:
    if isinstance(space, spaces.Box) and np.all(np.isfinite(space.low)):
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)
    return actions.astype(np.float32)


def _read_obs(node: Any) -> Any:
    if isinstance(node, h5py.Group):
        return {k: _read_obs(v) for k, v in node.items()}
    return node[()]


class EpisodeDatabase:
    """
    :param dataset_id: the dataset (created, or continued when it exists and is a q2opt
        distributed database)
    :param env_observation_space: the env's observation space (the dataset's)
    :param action_space: the env's action space
    :param algorithm_observation_space: the space the episodes arrive in (the policy's, e.g.
        channel-first images)
    :param data_path: datasets root (default: Minari's)
    :param env_spec: stored for ``recover_environment``
    :param metadata: q2opt metadata stored with it (e.g. env id and variant, checked on resume)
    :raises DatasetError: an existing dataset that is not a distributed episode database
    """

    def __init__(
        self,
        dataset_id: str,
        env_observation_space: spaces.Space,
        action_space: spaces.Space,
        algorithm_observation_space: spaces.Space,
        data_path: str | os.PathLike | None = None,
        env_spec: Any = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.dataset_id, self.data_path = dataset_id, data_path
        self.action_space = action_space
        self.to_env = _converters(algorithm_observation_space, env_observation_space)
        self.from_env = _converters(env_observation_space, algorithm_observation_space)
        root = _datasets_root(data_path) / dataset_id
        if root.exists():
            self.writer = _DatasetWriter.reopen(dataset_id, data_path)
            role = self.writer.metadata["q2opt"].get("role")
            if role != ROLE:
                raise DatasetError(
                    f"dataset {dataset_id!r} exists and is not a distributed episode database "
                    f"(its role: {role!r}); choose another id"
                )
        else:
            self.writer = _DatasetWriter(
                dataset_id,
                observation_space=env_observation_space,
                action_space=action_space,
                env_spec=env_spec,
                data_path=data_path,
                algorithm_name="q2opt-distributed",
                description="episodes of a distributed Q2-Opt run (the replay's durable copy)",
                q2opt_metadata={"role": ROLE, **(metadata or {})},
            )

    @property
    def metadata(self) -> dict[str, Any]:
        return self.writer.metadata["q2opt"]

    @property
    def total_steps(self) -> int:
        return self.writer.total_steps

    @property
    def total_episodes(self) -> int:
        return self.writer.total_episodes

    def write(self, record: EpisodeRecord) -> int:
        """Commit one episode (crash-safe); returns its index in the dataset."""
        collector, incarnation, n = (int(x) for x in record.episode_id)
        episode = _EpisodeArrays(
            observations=self.to_env(record.observations),
            actions=_unscale(np.asarray(record.actions), self.action_space),
            rewards=np.asarray(record.rewards, dtype=np.float64),
            terminations=np.asarray(record.dones, dtype=bool),
            truncations=np.asarray(record.timeouts, dtype=bool),
            attrs={
                "collector": collector,
                "incarnation": incarnation,
                "n": n,
                "weights_version": int(record.weights_version),
            },
        )
        return self.writer.write_episode(episode)

    def _main(self) -> Path:
        return self.writer.data_dir / _MAIN_FILE

    def episode_ids(self) -> list[EpisodeId]:
        """The ids of every committed episode, in order."""
        out: list[EpisodeId] = []
        with h5py.File(self._main(), "r") as f:
            for i in range(self.total_episodes):
                a = f[f"episode_{i}"].attrs
                out.append((int(a["collector"]), int(a["incarnation"]), int(a["n"])))
        return out

    def records(self, capacity: int) -> list[EpisodeRecord]:
        """The newest committed episodes that fit ``capacity`` transitions, oldest first, as the
        replay holds them (algorithm layout, scaled actions)."""
        out: list[EpisodeRecord] = []
        held = 0
        with h5py.File(self._main(), "r") as f:
            for i in reversed(range(self.total_episodes)):
                g = f[f"episode_{i}"]
                n = int(g.attrs["total_steps"])
                if out and held + n > capacity:
                    break
                a = g.attrs
                out.append(
                    EpisodeRecord(
                        episode_id=(int(a["collector"]), int(a["incarnation"]), int(a["n"])),
                        observations=self.from_env(_read_obs(g["observations"])),
                        actions=_scale(g["actions"][()], self.action_space),
                        rewards=g["rewards"][()].astype(np.float32),
                        dones=g["terminations"][()].astype(np.float32),
                        timeouts=g["truncations"][()].astype(np.float32),
                        weights_version=int(a["weights_version"]),
                    )
                )
                held += n
        return out[::-1]

    def close(self, status: str = "complete") -> None:
        self.writer.finish(status)


def dataset_records(
    dataset_id: str,
    env_observation_space: spaces.Space,
    action_space: spaces.Space,
    algorithm_observation_space: spaces.Space,
    data_path: str | os.PathLike | None = None,
) -> list[EpisodeRecord]:
    """Every episode of any Minari dataset as the replay holds them (offline training): ids
    ``(0, 0, i)``, observations in the algorithm's layout, actions scaled.

    :raises DatasetError: an unknown or damaged dataset, or spaces that do not fit the env's
    """
    dataset = load(dataset_id, data_path=data_path)
    check_spaces(dataset, env_observation_space, action_space)
    convert = _converters(env_observation_space, algorithm_observation_space)
    out = []
    for i, episode in enumerate(dataset.iterate_episodes()):
        out.append(
            EpisodeRecord(
                episode_id=(0, 0, i),
                observations=convert(episode.observations),
                actions=_scale(np.asarray(episode.actions), action_space),
                rewards=np.asarray(episode.rewards, dtype=np.float32),
                dones=np.asarray(episode.terminations, dtype=np.float32),
                timeouts=np.asarray(episode.truncations, dtype=np.float32),
            )
        )
    return out
