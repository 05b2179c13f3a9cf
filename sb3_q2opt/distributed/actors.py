"""The roles as Ray actors (core Ray, no RLlib). Each sets its torch threads, builds what it
needs inside its own process (envs are never pickled) and survives a restart:

- :class:`WeightStoreActor` holds the newest weights by value (plain bytes: it never imports
  torch, so it starts in a fraction of a second), and hands out incarnation numbers, so both
  outlive every other actor;
- :class:`ReplayActor` (async) holds the replay, the rate limiter and the episode database;
  every wait has a timeout; a restarted replay rebuilds itself from the database;
- :class:`CollectorActor` acts and pushes whole episodes to the replay itself (frames never pass
  through the driver); it keeps an episode until the replay acknowledges it, so a re-sent
  episode is deduplicated, never lost;
- :class:`UpdaterActor` labels a batch (a reference the driver holds, so another updater can
  label it again if this one dies);
- :class:`LearnerActor` runs the gradient steps, publishes weights and writes checkpoints; a
  restarted learner continues from the newest checkpoint.
"""

from __future__ import annotations

import asyncio
import os
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch as th

from sb3_q2opt.distributed.database import EpisodeDatabase, dataset_records
from sb3_q2opt.distributed.episodes import EpisodeRecord
from sb3_q2opt.distributed.ratelimit import SampleToInsertRatio
from sb3_q2opt.distributed.replay import EpisodeReplay
from sb3_q2opt.distributed.roles import Collector, EnvSpec, Learner, Updater, Weights

__all__ = [
    "CollectorActor",
    "LearnerActor",
    "ReplayActor",
    "UpdaterActor",
    "WeightStoreActor",
    "checkpoint_path",
]

CHECKPOINT = "learner.pt"


def checkpoint_path(directory: str | os.PathLike) -> Path:
    return Path(directory) / CHECKPOINT


def _threads(n: int) -> None:
    th.set_num_threads(max(1, int(n)))


def _join(threads: int, store: str, role: str) -> tuple[Any, int]:
    """An actor's start: its torch threads, the weight store (by name, not handle: a restart
    must not depend on a constructor argument's lineage, ray-project/ray#53727) and this start's
    incarnation number for ``role``."""
    _threads(threads)
    handle = ray.get_actor(store)
    return handle, ray.get(handle.next_incarnation.remote(role))


def _newest(store: Any, since: int, wait_s: float = 0.0) -> Weights | None:
    """The store's weights if newer than version ``since``, else None. A role that holds none
    yet (``since < 0``) waits up to ``wait_s`` seconds for the first: all actors start at once,
    and none acts or labels with weights of its own."""
    deadline = time.monotonic() + wait_s
    while True:
        data = ray.get(store.get.remote(since))
        if data is not None or since >= 0 or time.monotonic() >= deadline:
            return Weights.from_dict(data)
        time.sleep(0.05)


@ray.remote
class WeightStoreActor:
    """The parameter server: the newest weights by value (:meth:`Weights.to_dict`: bytes and
    ints, so this process never imports torch), and incarnation numbers."""

    def __init__(self, incarnation_base: int = 0) -> None:
        self.weights: dict[str, Any] | None = None
        self.incarnations: dict[str, int] = {}
        self.base = int(incarnation_base)  # a resumed run's ids never repeat the earlier ones
        self.pulls = 0

    def publish(self, weights: dict[str, Any]) -> int:
        if self.weights is None or weights["version"] > self.weights["version"]:
            self.weights = weights
        return self.weights["version"]

    def get(self, since: int = -1) -> dict[str, Any] | None:
        """The newest weights if their version is above ``since``, else None (cheap)."""
        if self.weights is None or self.weights["version"] <= since:
            return None
        self.pulls += 1
        return self.weights

    def version(self) -> int:
        return -1 if self.weights is None else self.weights["version"]

    def next_incarnation(self, role: str) -> int:
        n = self.incarnations.get(role, self.base - 1) + 1
        self.incarnations[role] = n
        return n

    def restarts(self) -> dict[str, int]:
        return dict(self.incarnations)


@ray.remote
class ReplayActor:
    """
    :param capacity: transitions held
    :param limiter: :class:`SampleToInsertRatio` keyword arguments
    :param database: :class:`EpisodeDatabase` keyword arguments (None: no database)
    :param timeout: seconds a blocked insert or sample waits before answering None
    :param dataset: offline: :func:`dataset_records` keyword arguments; the replay then holds
        that dataset, takes no inserts and samples without a rate limit
    """

    def __init__(
        self,
        capacity: int,
        limiter: dict[str, Any] | None,
        database: dict[str, Any] | None,
        timeout: float = 30.0,
        threads: int = 1,
        dataset: dict[str, Any] | None = None,
    ) -> None:
        _threads(threads)
        self.replay = EpisodeReplay(capacity)
        self.limiter = None if limiter is None else SampleToInsertRatio(**limiter)
        if dataset is not None:
            records = dataset_records(**dataset)
            self.replay = EpisodeReplay(max(capacity, sum(len(r) for r in records)))
            for record in records:
                self.replay.add_episode(record)
        self.timeout = float(timeout)
        self.database = EpisodeDatabase(**database) if database else None
        self.rebuilt = 0
        if self.database is not None and self.database.total_episodes:
            # a restart or a resumed run: the acknowledged episodes are all in the database
            for record in self.database.records(capacity):
                self.replay.add_episode(record)
            self.replay.seen.update(self.database.episode_ids())  # also those too old to hold
            self.replay.inserted = self.database.total_steps
            self.limiter.inserted = self.database.total_steps
            # the samples drawn before are not recorded: start at the ratio's centre
            centre = self.limiter.centre
            self.limiter.sampled = max(0, int(self.limiter.diff - centre))
            self.rebuilt = self.database.total_episodes
        self._cond: asyncio.Condition | None = None

    def _condition(self) -> asyncio.Condition:
        if self._cond is None:
            self._cond = asyncio.Condition()
        return self._cond

    async def _wait(self, predicate) -> bool:
        cond = self._condition()
        try:
            await asyncio.wait_for(cond.wait_for(predicate), self.timeout)
            return True
        except TimeoutError:
            return False

    async def add_episodes(self, episodes: list[EpisodeRecord]) -> dict[str, int] | None:
        """Add (each id once), commit to the database first; None if the rate limiter kept the
        insert waiting longer than the timeout (the caller sends them again)."""
        cond = self._condition()
        async with cond:
            if not await self._wait(self.limiter.can_insert):
                return None
            added = 0
            for episode in episodes:
                if tuple(episode.episode_id) in self.replay.seen:
                    continue
                if self.database is not None:
                    self.database.write(episode)
                self.replay.add_episode(episode)
                self.limiter.insert(len(episode))
                added += len(episode)
            cond.notify_all()
            return {"added": added, "inserted": self.limiter.inserted}

    async def sample(self, n: int, seed: int) -> dict[str, Any] | None:
        """``n`` transitions, once the rate limiter admits them; None after the timeout."""
        cond = self._condition()
        async with cond:
            if self.limiter is None:  # offline: the dataset is all there is
                return self.replay.sample(n, np.random.default_rng(seed))
            if not await self._wait(lambda: self.limiter.can_sample(n)):
                return None
            self.limiter.sample(n)
            cond.notify_all()
            return self.replay.sample(n, np.random.default_rng(seed))

    def stats(self) -> dict[str, Any]:
        limiter = self.limiter
        return {
            "inserted": self.replay.inserted if limiter is None else limiter.inserted,
            "sampled": 0 if limiter is None else limiter.sampled,
            "size": self.replay.size,
            "episodes": len(self.replay.seen),
            "database_steps": None if self.database is None else self.database.total_steps,
            "database_episodes": None if self.database is None else self.database.total_episodes,
            "rebuilt_from_database": self.rebuilt,
        }

    def close(self) -> None:
        if self.database is not None:
            self.database.close("complete")


@ray.remote
class CollectorActor:
    """One env, a CPU copy of the critic; pushes whole episodes to the replay."""

    def __init__(
        self,
        index: int,
        spec: EnvSpec,
        policy: Any,
        settings: dict[str, Any],
        seed: int | None,
        replay: str,
        store: str,
        rebuild_every: int | None = None,
        threads: int = 1,
        env_failures: int = 3,
        timeout: float = 30.0,
    ) -> None:
        self.store, incarnation = _join(threads, store, f"collector-{index}")
        self.replay = ray.get_actor(replay)
        self.role = Collector(spec, policy, settings, index, incarnation, seed, rebuild_every)
        self.pending: list[EpisodeRecord] = []
        self.env_failures, self.failures_in_a_row = env_failures, 0
        self.timeout = float(timeout)
        self._pull()

    def _pull(self, wait_s: float = 0.0) -> None:
        weights = _newest(self.store, self.role.version, wait_s)
        if weights is not None:
            self.role.set_weights(weights)

    def collect(self, num_timesteps: int, episodes: int = 1) -> dict[str, Any]:
        """Act ``episodes`` episodes (unless some are still unacknowledged) and push them.

        :return: transitions the replay acknowledged, its total, the weights version acted with
            (nothing acted or added while no weights are published yet)
        """
        self._pull(self.timeout)
        env_error = None
        if not self.pending and self.role.version >= 0:
            try:
                self.pending = self.role.run_episodes(episodes, num_timesteps)
                self.failures_in_a_row = 0
            except Exception as err:  # noqa: BLE001 - a crashing env: rebuild it, go on
                self.failures_in_a_row += 1
                if self.failures_in_a_row > self.env_failures:
                    raise
                env_error = f"{type(err).__name__}: {err}"
                self.role.rebuild_env()
        out = {
            "added": 0,
            "inserted": None,
            "version": self.role.version,
            "incarnation": self.role.incarnation,
            "env_error": env_error,
            "successes": [],
            "episodes_acted": self.role.recorder.count,  # in this incarnation (process)
        }
        if not self.pending:
            return out
        try:
            ack = ray.get(self.replay.add_episodes.remote(self.pending))
        except (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError):
            return out  # the replay is restarting: the episodes are sent again next call
        if ack is not None:
            out.update(added=ack["added"], inserted=ack["inserted"])
            out["successes"] = [e.success for e in self.pending]
            self.pending = []
        return out

    def incarnation(self) -> int:
        return self.role.incarnation

    def close(self) -> None:
        self.role.close()


@ray.remote
class UpdaterActor:
    """θ̄1, θ̄2 from the weight store; labels batches."""

    def __init__(
        self,
        index: int,
        spec: EnvSpec,
        policy: Any,
        settings: dict[str, Any],
        seed: int | None,
        store: str,
        threads: int = 1,
        timeout: float = 30.0,
    ) -> None:
        self.store, incarnation = _join(threads, store, f"updater-{index}")
        base = 0 if seed is None else int(seed)
        self.role = Updater(spec, policy, settings, base + 101 + index + 1000 * incarnation)
        self.timeout = float(timeout)

    def label(self, batch: dict[str, Any] | None) -> tuple[int | None, dict[str, Any] | None]:
        """(the target version used, the labelled batch); (None, None) for no batch (a sample
        that timed out, or no target weights published within the timeout). Called with
        ``num_returns=2``: the driver reads the small first part only and hands the second to
        the learner."""
        if batch is None:
            return None, None
        weights = _newest(self.store, self.role.version, self.timeout)
        if weights is not None:
            self.role.set_weights(weights)
        if self.role.version < 0:
            return None, None
        return self.role.version, self.role.label(batch)

    def version(self) -> int:
        return self.role.version


@ray.remote
class LearnerActor:
    """
    The gradient steps; publishes weights every ``weight_sync_steps`` and checkpoints every
    ``checkpoint_every`` gradient steps to ``checkpoint_dir`` (a restart continues from there).
    """

    def __init__(
        self,
        spec: EnvSpec,
        policy: Any,
        settings: dict[str, Any],
        seed: int | None,
        store: str,
        weight_sync_steps: int,
        checkpoint_dir: str | None,
        checkpoint_every: int,
        threads: int = 1,
    ) -> None:
        self.store, self.incarnation = _join(threads, store, "learner")
        self.role = Learner(spec, policy, settings, seed)
        self.sync, self.every = int(weight_sync_steps), int(checkpoint_every)
        self.dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.num_timesteps = 0
        self.restored_at = None
        if self.dir is not None and checkpoint_path(self.dir).is_file():
            state = th.load(checkpoint_path(self.dir), weights_only=False)
            self.role.restore(state["learner"])
            self.num_timesteps = int(state["num_timesteps"])
            self.restored_at = self.role.gradient_steps
            # the store may hold newer weights than the checkpoint: keep its version moving
            self.role.published = max(self.role.published, ray.get(self.store.version.remote()))
        first = None
        if self.restored_at is None and self.incarnation == 0:
            # a new run: the driver published version 0 from its own model (so nobody waits for
            # this start); take those networks, whatever the seed. Else publish our own.
            first = _newest(self.store, -1)
        if first is not None and first.version == 0:
            first.load_into(self.role.model.policy)
        else:
            weights = (
                self.role.initial_weights()
                if self.restored_at is None and self.incarnation == 0
                else self.role.weights(self.num_timesteps)
            )
            ray.get(self.store.publish.remote(weights.to_dict()))

    def fit(self, labelled: dict[str, Any] | None, num_timesteps: int) -> dict[str, Any]:
        if labelled is None:
            return {"gradient_steps": self.role.gradient_steps, "loss": None}
        self.num_timesteps = max(self.num_timesteps, int(num_timesteps))
        loss = self.role.fit(labelled)
        steps = self.role.gradient_steps
        if steps % self.sync == 0:
            self.store.publish.remote(self.role.weights(self.num_timesteps).to_dict())
        if self.dir is not None and steps % self.every == 0:
            self.checkpoint()
        return {"gradient_steps": steps, "loss": loss, "target_version": labelled["target_version"]}

    def checkpoint(self) -> str | None:
        """Write networks, optimizer and counts (atomically)."""
        if self.dir is None:
            return None
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".{CHECKPOINT}.{os.getpid()}.tmp"
        state = {"learner": self.role.state(), "num_timesteps": self.num_timesteps}
        th.save(state, tmp, pickle_protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, checkpoint_path(self.dir))
        return str(checkpoint_path(self.dir))

    def state(self) -> dict[str, Any]:
        return {
            "learner": self.role.state(),
            "num_timesteps": self.num_timesteps,
            "restored_at": self.restored_at,
            "incarnation": self.incarnation,
        }

    def stats(self) -> dict[str, Any]:
        out = {k: (sum(v) / len(v)) for k, v in self.role.stats.items() if v}
        self.role.stats.clear()
        out["gradient_steps"] = self.role.gradient_steps
        out["time"] = time.time()
        return out
