"""A disk-streaming, buffer-like sampler over a dataset (:class:`DatasetReplay`), for offline RL."""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.utils import get_device

from sb3_q2opt.datasets.format import _MAIN_FILE, DatasetError
from sb3_q2opt.datasets.validate import _layout_converter, _space_leaves, load, validate
from sb3_q2opt.nstep import check_switch, check_switch_rows, nstep_window

__all__ = ["DatasetReplay"]


def _available_memory() -> int:
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 4 << 30


class _FrameStore:
    """Frames of one observation key across all episodes, fetched by global frame index.

    Global frame ``F_e + t`` is frame ``t`` of episode ``e``. A direct-mapped cache of
    ``capacity`` frames (slot ``g % capacity``) holds frames already read; with
    ``capacity == total frames`` (the dataset fits the budget) every frame is read from disk at
    most once and later batches are one vectorised gather. Frames are kept in the target layout
    (e.g. SB3's channel-first), uint8 as stored.
    """

    def __init__(
        self,
        reader: _EpisodeReader,
        key: str,
        frame_offsets: np.ndarray,
        dtype: np.dtype,
        convert: Callable[[np.ndarray], np.ndarray],
        target_shape: tuple[int, ...],
        capacity: int,
    ):
        self.reader = reader
        self.key = key
        self.offsets = frame_offsets  # (E + 1,) first global frame of each episode, then total
        self.total = int(frame_offsets[-1])
        self.convert = convert
        self.shape = target_shape
        self.dtype = dtype
        self.capacity = max(1, min(int(capacity), self.total))
        self.slab = np.empty((self.capacity, *target_shape), dtype=dtype)
        self.tags = np.full(self.capacity, -1, dtype=np.int64)
        self.disk_reads = 0  # frames read from disk (for tests and benchmarks)

    @property
    def fully_cached(self) -> bool:
        return self.capacity == self.total

    def preload(self) -> None:
        """Read every frame (only when they all fit)."""
        if not self.fully_cached:
            return
        for e in range(len(self.offsets) - 1):
            a, b = int(self.offsets[e]), int(self.offsets[e + 1])
            if (self.tags[a:b] == np.arange(a, b)).all():
                continue
            self.slab[a:b] = self.convert(self.reader.read(e, self.key, None))
            self.tags[a:b] = np.arange(a, b)
            self.disk_reads += b - a

    def gather(self, frames: np.ndarray) -> np.ndarray:
        slots = frames % self.capacity
        hit = self.tags[slots] == frames
        if hit.all():
            return self.slab[slots]
        out = np.empty((len(frames), *self.shape), dtype=self.dtype)
        out[hit] = self.slab[slots[hit]]
        miss_pos = np.flatnonzero(~hit)
        wanted = np.unique(frames[miss_pos])  # sorted
        episodes = np.searchsorted(self.offsets, wanted, side="right") - 1
        read = np.empty((len(wanted), *self.shape), dtype=self.dtype)
        for e in np.unique(episodes):
            sel = np.flatnonzero(episodes == e)
            local = wanted[sel] - self.offsets[e]
            read[sel] = self.convert(self.reader.read(int(e), self.key, local))
        self.disk_reads += len(wanted)
        out[miss_pos] = read[np.searchsorted(wanted, frames[miss_pos])]
        # cache what was read; where two frames share a slot keep the later one
        slot_w = wanted % self.capacity
        _, last = np.unique(slot_w[::-1], return_index=True)
        keep = len(slot_w) - 1 - last
        self.slab[slot_w[keep]] = read[keep]
        self.tags[slot_w[keep]] = wanted[keep]
        return out


class _EpisodeReader:
    """Reads episode arrays through ``main_data.hdf5`` (opened once), with an LRU of open groups."""

    def __init__(self, path: Path, episode_indices: np.ndarray, max_open: int = 512):
        self.path = path
        self.ids = episode_indices
        self.file = h5py.File(path, "r")
        self.max_open = max_open
        self._open: OrderedDict[int, h5py.Group] = OrderedDict()

    def group(self, e: int) -> h5py.Group:
        g = self._open.get(e)
        if g is None:
            g = self.file[f"episode_{int(self.ids[e])}"]
            self._open[e] = g
            if len(self._open) > self.max_open:
                _, old = self._open.popitem(last=False)
                old_file = old.file
                del old
                if old_file != self.file:
                    old_file.close()
        else:
            self._open.move_to_end(e)
        return g

    def read(self, e: int, key: str, local: np.ndarray | None) -> np.ndarray:
        ds = self.group(e)["observations"]
        for part in key.split("/") if key else ():
            ds = ds[part]
        if local is None:
            return ds[()]
        if len(local) == 1:
            return ds[int(local[0])][None]
        return ds[np.asarray(local, dtype=np.int64)]

    def close(self) -> None:
        for g in self._open.values():
            if g.file != self.file:
                g.file.close()
        self._open.clear()
        self.file.close()


class DatasetReplay:
    """A buffer-like, disk-streaming sampler over a Minari dataset, for offline training.

    Drop-in for ``model.replay_buffer`` in SB3 off-policy ``train()``: ``sample(batch_size, env)``
    returns ``ReplayBufferSamples`` (``DictReplayBufferSamples`` for dict observations) with
    observations, actions (scaled to [-1, 1] for Box spaces, as SB3 buffers store them),
    next observations (frame ``t + 1`` of the same episode: each frame is stored once), dones
    (terminations only: a truncated episode end bootstraps, as with SB3's
    ``handle_timeout_termination``) and rewards, as torch tensors on ``device``.

    Transitions are drawn uniformly. Small per-step arrays (actions, rewards, dones, low-dimensional
    observations) are read at construction; image frames are read on demand and kept in a cache
    of at most ``cache_bytes``: a dataset that fits is read from disk once, a larger one is
    streamed.

    :param dataset: a ``MinariDataset`` or a dataset id
    :param observation_space: the model's observation space (channel-first images are served
        channel-first); default the dataset's
    :param action_space: the model's action space; default the dataset's
    :param device: torch device for the tensors ("auto": CUDA if available)
    :param cache_bytes: frame cache budget in bytes ("auto": half the available memory)
    :param preload: read all frames at construction when they fit the cache
    :param seed: seed of the sampling generator
    :param n_steps: n of n-step returns (1: one-step transitions). With n > 1 a sample at step t
        of an episode carries r_t + γ r_{t+1} + … + γ^{k-1} r_{t+k-1}, the observation of step
        t + k and the bootstrap discount γ^k in ``discounts``, k = n or fewer where the episode
        ends (as :class:`~sb3_q2opt.nstep.NStepDictReplayBuffer` and SB3's NStepReplayBuffer do
        online)
    :param gamma: the discount of n-step returns
    :param switch_dims: binary action dimensions whose switches (on where > 0, off at an
        episode's start) mark a transition, as Q2Opt's replay buffers mark them
    :param switch_share: expected share of each batch drawn from the marked transitions
    :param switch_rows: "all" (every switch), "last_on" (per episode, the last step at which
        a watched dimension turns on) or "before_end" (per episode, its second-to-last
        transition), as Q2Opt's replay buffers mark them
    """

    def __init__(
        self,
        dataset: Any,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        device: th.device | str = "auto",
        cache_bytes: int | str = "auto",
        preload: bool = False,
        seed: int | None = None,
        n_steps: int = 1,
        gamma: float = 0.99,
        switch_dims: tuple[int, ...] = (),
        switch_share: float = 0.0,
        switch_rows: str = "all",
    ):
        if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
            raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.n_steps, self.gamma = int(n_steps), float(gamma)
        if cache_bytes == "auto":
            budget = _available_memory() // 2
        elif isinstance(cache_bytes, (int, np.integer)) and cache_bytes >= 0:
            budget = int(cache_bytes)
        else:
            raise ValueError(f"cache_bytes must be 'auto' or an int >= 0, got {cache_bytes!r}")
        self.dataset = load(dataset, check=False)
        name = self.dataset.id
        if observation_space is None:
            observation_space = self.dataset.observation_space
        if action_space is None:
            action_space = self.dataset.action_space
        self.observation_space, self.action_space = observation_space, action_space
        validate(self.dataset, observation_space, action_space)  # structure and fit, once
        self.device = get_device(device)
        self.rng = np.random.default_rng(seed)
        self.n_envs = 1
        self.full = True
        self.pos = 0
        main = Path(self.dataset.storage.data_path) / _MAIN_FILE
        ids = np.asarray(self.dataset.episode_indices, dtype=np.int64)
        if len(ids) == 0:
            raise DatasetError(f"dataset {name!r}: has no episodes to sample from")
        self._reader = _EpisodeReader(main, ids)

        acts, rews, dones, lengths = [], [], [], []
        for e in range(len(ids)):
            g = self._reader.group(e)
            acts.append(g["actions"][()])
            rews.append(g["rewards"][()])
            dones.append(g["terminations"][()])
            lengths.append(len(rews[-1]))
        lengths_arr = np.asarray(lengths, dtype=np.int64)
        self.total_steps = int(lengths_arr.sum())
        self.buffer_size = self.total_steps
        # transition k of episode e, step t: frames F_e + t and F_e + t + 1 (F_e = sum of T + 1)
        frame_offsets = np.concatenate([[0], np.cumsum(lengths_arr + 1)])
        episode_of = np.repeat(np.arange(len(ids)), lengths_arr)
        step_of = np.arange(self.total_steps) - np.repeat(
            np.concatenate([[0], np.cumsum(lengths_arr)[:-1]]), lengths_arr
        )
        self._frame = frame_offsets[episode_of] + step_of
        actions = np.concatenate(acts).reshape(self.total_steps, -1)
        if isinstance(self.action_space, spaces.Box):
            low = self.action_space.low.reshape(-1).astype(np.float64)
            high = self.action_space.high.reshape(-1).astype(np.float64)
            if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
                actions = 2.0 * (actions - low) / (high - low) - 1.0  # SB3's scale_action
        self._actions = actions.astype(np.float32)
        self._rewards = np.concatenate(rews).astype(np.float32).reshape(-1, 1)
        self._dones = np.concatenate(dones).astype(np.float32).reshape(-1, 1)
        self._episode_end = np.zeros(self.total_steps, dtype=bool)
        self._episode_end[np.cumsum(lengths_arr) - 1] = True
        # the transitions where a binary action dimension of switch_dims switches (Q2Opt's
        # switch_share, as its replay buffers sample them: all off at an episode's start)
        self.switch_rows = check_switch_rows(switch_rows)
        self.switch_share, self.switch_dims = check_switch(
            switch_share, switch_dims, self._actions.shape[1], self.switch_rows
        )
        on = self._actions[:, list(self.switch_dims)] > 0
        before = np.zeros_like(on)
        before[1:] = on[:-1]
        before[step_of == 0] = False
        if self.switch_rows == "before_end":  # per episode, its second-to-last transition
            self._switches = (np.cumsum(lengths_arr) - 2)[lengths_arr >= 2]
        elif self.switch_rows == "all":
            self._switches = np.flatnonzero((on != before).any(axis=1))
        else:  # per episode, the last step at which a watched dimension turns on
            turned_on = np.flatnonzero((on & ~before).any(axis=1))
            ep = episode_of[turned_on]
            self._switches = turned_on[np.r_[ep[1:] != ep[:-1], True]] if len(ep) else turned_on

        ds_leaves = _space_leaves(self.dataset.observation_space)
        want_leaves = _space_leaves(self.observation_space)
        total_frames = int(frame_offsets[-1])
        self._stores: dict[str, _FrameStore] = {}
        for key, want in want_leaves.items():
            have = ds_leaves[key]
            frame_bytes = int(np.prod(want.shape or (1,))) * np.dtype(want.dtype).itemsize
            # low-dimensional observations (not images) are read whole at construction
            small = len(want.shape or ()) < 3 and frame_bytes * total_frames <= (64 << 20)
            capacity = total_frames if small else budget // max(1, frame_bytes)
            store = _FrameStore(
                self._reader,
                key,
                frame_offsets,
                np.dtype(want.dtype),
                _layout_converter(have, want, f"observation {key!r}"),
                tuple(want.shape or ()),
                max(1, capacity),
            )
            if small or preload:
                store.preload()
            self._stores[key] = store
        self._is_dict = isinstance(self.observation_space, spaces.Dict)

    def size(self) -> int:
        """Number of transitions."""
        return self.total_steps

    def seed(self, seed: int | None) -> None:
        """Reseed the sampling generator."""
        self.rng = np.random.default_rng(seed)

    @property
    def disk_reads(self) -> int:
        """Frames read from disk so far, all observation keys together."""
        return sum(s.disk_reads for s in self._stores.values())

    @property
    def fully_cached(self) -> bool:
        """Whether every frame fits the cache (then each is read from disk at most once)."""
        return all(s.fully_cached for s in self._stores.values())

    def add(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError(f"DatasetReplay of dataset {self.dataset.id!r} is read-only (offline)")

    def transitions(self, indices: np.ndarray, last: np.ndarray | None = None) -> dict[str, Any]:
        """The transitions at ``indices`` (0 .. size-1, episodes in order) as numpy arrays; with
        ``last`` (transition indices of the same episodes, ``>= indices``) the next observation
        and done are those of transition ``last`` (an n-step window's end)."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= self.total_steps):
            raise IndexError(f"transition indices must be in [0, {self.total_steps})")
        last = indices if last is None else np.asarray(last, dtype=np.int64)
        frames = self._frame[indices]
        both = np.concatenate([frames, self._frame[last] + 1])
        n = len(indices)
        obs, next_obs = {}, {}
        for key, store in self._stores.items():
            got = store.gather(both)
            obs[key], next_obs[key] = got[:n], got[n:]
        if not self._is_dict:
            obs, next_obs = obs[""], next_obs[""]
        return {
            "observations": obs,
            "actions": self._actions[indices],
            "next_observations": next_obs,
            "dones": self._dones[last],
            "rewards": self._rewards[indices],
        }

    def sample(self, batch_size: int, env: Any = None):
        """Sample ``batch_size`` transitions uniformly (with replacement), SB3-style.

        :param batch_size: number of transitions
        :param env: SB3 ``VecNormalize`` to normalise observations and rewards, or None
        :return: ``ReplayBufferSamples`` or ``DictReplayBufferSamples``
        """
        idx = self.rng.integers(0, self.total_steps, size=int(batch_size))
        k = self.rng.binomial(len(idx), self.switch_share) if len(self._switches) else 0
        if k:  # switch_share of the batch from the switching transitions
            idx[:k] = self._switches[self.rng.integers(0, len(self._switches), size=k)]
        discounts = None
        if self.n_steps > 1:  # every episode ends on its last row: windows never wrap
            returns, last, gammas = nstep_window(
                self._rewards,
                self._episode_end[:, None],
                idx,
                np.zeros_like(idx),
                self.n_steps,
                self.gamma,
                self.total_steps - 1,
                self.total_steps,
                None if env is None else env.normalize_reward,
            )
            t = self.transitions(idx, last)
            rewards, discounts = returns.reshape(-1, 1), gammas.reshape(-1, 1)
        else:
            t = self.transitions(idx)
            rewards = t["rewards"]
            if env is not None:
                rewards = env.normalize_reward(rewards).astype(np.float32)
        obs, next_obs = t["observations"], t["next_observations"]
        if env is not None:
            obs = env.normalize_obs(obs)
            next_obs = env.normalize_obs(next_obs)

        def to_torch(x: np.ndarray) -> th.Tensor:
            return th.from_numpy(np.ascontiguousarray(x)).to(self.device)

        if self._is_dict:
            return DictReplayBufferSamples(
                observations={k: to_torch(v) for k, v in obs.items()},
                actions=to_torch(t["actions"]),
                next_observations={k: to_torch(v) for k, v in next_obs.items()},
                dones=to_torch(t["dones"]),
                rewards=to_torch(rewards),
                discounts=None if discounts is None else to_torch(discounts),
            )
        return ReplayBufferSamples(
            observations=to_torch(obs),
            actions=to_torch(t["actions"]),
            next_observations=to_torch(next_obs),
            dones=to_torch(t["dones"]),
            rewards=to_torch(rewards),
            discounts=None if discounts is None else to_torch(discounts),
        )

    def fill(
        self,
        buffer: Any,
        max_transitions: int | None = None,
        chunk_size: int = 512,
        teacher: bool = False,
    ) -> int:
        """Add the dataset's transitions, episodes in order, to an SB3 replay buffer (e.g. a
        model's ``replay_buffer`` before it learns online: the replay then starts with them).

        Each transition goes through ``buffer.add`` as one env's step, so the buffer's own rules
        apply (a full buffer overwrites its oldest). Every episode end is added with
        ``done = 1``; a truncated one also with ``infos = [{"TimeLimit.truncated": True}]``,
        which a buffer with ``handle_timeout_termination`` bootstraps from (one without it, as
        ``optimize_memory_usage`` requires, counts it as a termination, as SB3 does online).

        :param buffer: an SB3 ``ReplayBuffer`` / ``DictReplayBuffer`` with ``n_envs == 1`` whose
            spaces are this sampler's (``observation_space`` / ``action_space`` given here)
        :param max_transitions: add at most this many, the dataset's first (None: all)
        :param chunk_size: transitions read from disk at a time
        :param teacher: add each transition with ``infos = [{"teacher": True}]``: the dataset is
            a teacher's (a scripted policy's) episodes, whose n-step returns a buffer with
            ``n_steps_on="teacher"`` takes (:mod:`sb3_q2opt.nstep`)
        :return: the number of transitions added
        :raises ValueError: a buffer with ``n_envs != 1`` or a bad ``max_transitions``
        """
        if getattr(buffer, "n_envs", 1) != 1:
            raise ValueError(f"fill() adds one env's steps; the buffer has n_envs={buffer.n_envs}")
        n = self.total_steps
        if max_transitions is not None:
            if (
                isinstance(max_transitions, bool)
                or not isinstance(max_transitions, (int, np.integer))
                or max_transitions < 0
            ):
                raise ValueError(f"max_transitions must be an int >= 0, got {max_transitions!r}")
            n = min(n, int(max_transitions))
        marks = {"teacher": True} if teacher else {}
        for start in range(0, n, max(1, int(chunk_size))):
            idx = np.arange(start, min(start + chunk_size, n))
            t = self.transitions(idx)
            for j, k in enumerate(idx):
                end = bool(self._episode_end[k])
                done = bool(t["dones"][j, 0]) or end
                truncated = end and not bool(t["dones"][j, 0])
                if self._is_dict:
                    obs = {key: v[j : j + 1] for key, v in t["observations"].items()}
                    nxt = {key: v[j : j + 1] for key, v in t["next_observations"].items()}
                else:
                    obs, nxt = t["observations"][j : j + 1], t["next_observations"][j : j + 1]
                buffer.add(
                    obs,
                    nxt,
                    t["actions"][j : j + 1],
                    t["rewards"][j],
                    np.array([done]),
                    [{**marks, **({"TimeLimit.truncated": True} if truncated else {})}],
                )
        return n

    def close(self) -> None:
        """Close the dataset's files."""
        self._reader.close()

    def __iter__(self) -> Iterator[Any]:  # pragma: no cover - not a sequence
        raise TypeError("DatasetReplay is sampled with sample(batch_size), not iterated")
