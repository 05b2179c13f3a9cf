"""Whole episodes as collectors send them: each frame once, an id, the weights version acted with.

:class:`EpisodeRecorder` stands where SB3's replay buffer stands in
``OffPolicyAlgorithm.collect_rollouts`` (it has the buffer's ``add``), so a collector acts through
exactly the code path of single-process :class:`~sb3_q2opt.Q2Opt` (its exploration, action
scaling, image transposition, terminal observations) and gets whole episodes out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["EpisodeId", "EpisodeRecord", "EpisodeRecorder"]

#: (collector index, incarnation, episode number within that incarnation)
EpisodeId = tuple[int, int, int]


def _stack(frames: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(frames[0], dict):
        return {key: np.stack([f[key] for f in frames]) for key in frames[0]}
    return np.stack(frames)


@dataclass
class EpisodeRecord:
    """
    One finished episode of T transitions, in the algorithm's spaces (observations as the
    policy sees them, e.g. channel-first images; actions scaled to [−1, 1] as SB3 stores them).

    :param episode_id: ``(collector, incarnation, n)``, unique in a run
    :param observations: T + 1 observations (the reset one first; the last is s' of the last
        transition), one array or one per key
    :param actions: (T, A) scaled actions
    :param rewards: (T,) float32
    :param dones: (T,) float32, 1 where the transition ends the episode by termination
    :param timeouts: (T,) float32, 1 where it ends by truncation (its s' is bootstrapped)
    :param weights_version: the weights version the collector acted with
    :param success: ``info["is_success"]`` of the last step (None if the env never says)
    """

    episode_id: EpisodeId
    observations: np.ndarray | dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray
    weights_version: int = 0
    success: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rewards)

    def frames(self, index: np.ndarray) -> np.ndarray | dict[str, np.ndarray]:
        """Observations at ``index`` (an int array into 0..T)."""
        if isinstance(self.observations, dict):
            return {key: value[index] for key, value in self.observations.items()}
        return self.observations[index]

    @property
    def nbytes(self) -> int:
        obs = self.observations
        arrays = list(obs.values()) if isinstance(obs, dict) else [obs]
        return sum(a.nbytes for a in [*arrays, self.actions, self.rewards, self.dones])


class EpisodeRecorder:
    """
    Collects the transitions SB3's ``collect_rollouts`` stores (one env) into whole episodes.

    :param collector: this collector's index (the first part of every episode id)
    :param incarnation: how many times the collector was started before (restarts count)
    """

    def __init__(self, collector: int = 0, incarnation: int = 0) -> None:
        self.collector, self.incarnation = int(collector), int(incarnation)
        self.count = 0
        self.weights_version = 0
        self._open: dict[str, list[Any]] = self._empty()
        self.finished: list[EpisodeRecord] = []

    @staticmethod
    def _empty() -> dict[str, list[Any]]:
        return {"obs": [], "actions": [], "rewards": [], "dones": [], "timeouts": []}

    def _copy(self, obs: Any) -> Any:
        if isinstance(obs, dict):
            return {key: np.array(value[0]) for key, value in obs.items()}
        return np.array(obs[0])

    def add(
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``ReplayBuffer.add`` for one env: ``next_obs`` is the terminal observation where
        the step ended the episode (SB3 puts it there)."""
        if len(np.atleast_1d(reward)) != 1:
            raise ValueError("EpisodeRecorder takes one env (a collector runs one env)")
        part = self._open
        part["obs"].append(self._copy(obs))
        part["actions"].append(np.array(action[0], dtype=np.float32))
        part["rewards"].append(float(np.asarray(reward).ravel()[0]))
        info = infos[0]
        ended = bool(np.asarray(done).ravel()[0])
        truncated = ended and bool(info.get("TimeLimit.truncated", False))
        part["dones"].append(float(ended and not truncated))
        part["timeouts"].append(float(truncated))
        if ended:
            part["obs"].append(self._copy(next_obs))
            self.finished.append(
                EpisodeRecord(
                    episode_id=(self.collector, self.incarnation, self.count),
                    observations=_stack(part["obs"]),
                    actions=np.stack(part["actions"]),
                    rewards=np.asarray(part["rewards"], dtype=np.float32),
                    dones=np.asarray(part["dones"], dtype=np.float32),
                    timeouts=np.asarray(part["timeouts"], dtype=np.float32),
                    weights_version=self.weights_version,
                    success=bool(info["is_success"]) if "is_success" in info else None,
                )
            )
            self.count += 1
            self._open = self._empty()

    def drop_unfinished(self) -> int:
        """Forget the open episode (e.g. after the env crashed); returns its length."""
        n = len(self._open["rewards"])
        self._open = self._empty()
        return n

    def pop_finished(self) -> list[EpisodeRecord]:
        out, self.finished = self.finished, []
        return out
