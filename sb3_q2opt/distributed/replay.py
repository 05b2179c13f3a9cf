"""The replay of the distributed system: whole episodes, each frame once, added exactly once.

Transitions are drawn uniformly over the episodes held (an episode of T steps gives T
transitions; s and s' are frames t and t + 1 of one stored array). The oldest episodes are
dropped when more than ``capacity`` transitions are held. ``add_episode`` is idempotent: an id
seen before (also one already dropped) is not added again, so re-sent episodes after a restart
count once.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from sb3_q2opt.distributed.episodes import EpisodeId, EpisodeRecord

__all__ = ["EpisodeReplay", "to_samples"]


class EpisodeReplay:
    """
    :param capacity: the most transitions held
    :raises ValueError: ``capacity`` < 1
    """

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"replay capacity must be an int >= 1, got {capacity!r}")
        self.capacity = capacity
        self.episodes: deque[EpisodeRecord] = deque()
        self.seen: set[EpisodeId] = set()
        self.size = 0  # transitions held
        self.inserted = 0  # transitions ever added
        self._cumulative: np.ndarray | None = None

    def __len__(self) -> int:
        return self.size

    def add_episode(self, episode: EpisodeRecord) -> bool:
        """Add ``episode`` unless its id was added before.

        :return: whether it was added (False: a duplicate)
        :raises ValueError: an empty episode, or observations that do not number T + 1
        """
        key = tuple(int(x) for x in episode.episode_id)
        if key in self.seen:
            return False
        n = len(episode)
        if n < 1:
            raise ValueError(f"episode {key} has no transitions")
        obs = episode.observations
        frames = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
        if frames != n + 1:
            raise ValueError(
                f"episode {key}: {frames} observations for {n} transitions (need T + 1)"
            )
        self.seen.add(key)
        self.episodes.append(episode)
        self.size += n
        self.inserted += n
        while self.size > self.capacity and len(self.episodes) > 1:
            self.size -= len(self.episodes.popleft())
        self._cumulative = None
        return True

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, Any]:
        """``n`` transitions, uniform over those held, as numpy arrays (``observations``,
        ``actions``, ``next_observations``, ``rewards`` (n, 1), ``dones`` (n, 1)).

        :raises ValueError: an empty replay
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        if self._cumulative is None:
            self._cumulative = np.cumsum([len(e) for e in self.episodes])
        flat = rng.integers(0, self.size, size=n)
        which = np.searchsorted(self._cumulative, flat, side="right")
        starts = np.concatenate([[0], self._cumulative[:-1]])
        steps = flat - starts[which]
        parts: dict[str, list[Any]] = {k: [] for k in ("obs", "next", "a", "r", "d")}
        for i in range(n):
            ep, t = self.episodes[which[i]], steps[i]
            parts["obs"].append(ep.frames(np.array([t])))
            parts["next"].append(ep.frames(np.array([t + 1])))
            parts["a"].append(ep.actions[t])
            parts["r"].append(ep.rewards[t])
            # a truncated end bootstraps from s' (done 0), as SB3 does with its timeouts
            parts["d"].append(ep.dones[t])

        def cat(frames: list[Any]) -> Any:
            if isinstance(frames[0], dict):
                return {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
            return np.concatenate(frames)

        return {
            "observations": cat(parts["obs"]),
            "actions": np.stack(parts["a"]).astype(np.float32),
            "next_observations": cat(parts["next"]),
            "rewards": np.asarray(parts["r"], np.float32).reshape(-1, 1),
            "dones": np.asarray(parts["d"], np.float32).reshape(-1, 1),
        }


def to_samples(batch: dict[str, Any], device: th.device | str = "cpu") -> Any:
    """A numpy batch of :meth:`EpisodeReplay.sample` as SB3's ``(Dict)ReplayBufferSamples`` of
    tensors (what :meth:`~sb3_q2opt.Q2Opt.bellman_targets` and ``fit`` take)."""

    def tensor(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: th.as_tensor(np.array(v), device=device) for k, v in x.items()}
        return th.as_tensor(np.array(x), device=device)

    cls = (
        DictReplayBufferSamples if isinstance(batch["observations"], dict) else ReplayBufferSamples
    )
    return cls(
        observations=tensor(batch["observations"]),
        actions=tensor(batch["actions"]),
        next_observations=tensor(batch["next_observations"]),
        dones=tensor(batch["dones"]),
        rewards=tensor(batch["rewards"]),
    )
