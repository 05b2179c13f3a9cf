"""The roles of the paper's Figure 1 as plain classes (no Ray: unit tests and the inline driver use
them as they are; :mod:`sb3_q2opt.distributed.actors` wraps each as a Ray actor).

Every role holds an ordinary :class:`~sb3_q2opt.Q2Opt` model built with the run's settings, so
that acting, targets and gradient steps are the single-process code:

- :class:`Collector`: its own env, acting through ``Q2Opt.collect_rollouts`` (scripted, then
  ε-greedy CEM) into an :class:`~sb3_q2opt.distributed.episodes.EpisodeRecorder`;
- :class:`Updater`: θ̄1, θ̄2 and ``Q2Opt.bellman_targets``;
- :class:`Learner`: θ, the optimizer and ``Q2Opt.fit``; its model is what ``learn`` returns.

Updaters and learners never step an env: their model is built on :class:`SpacesEnv`, an env that
only carries the spaces (and the binary action dimensions) of the real one.
"""

from __future__ import annotations

import copy
import importlib
import io
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import update_learning_rate

from sb3_q2opt.distributed.episodes import EpisodeRecord, EpisodeRecorder
from sb3_q2opt.distributed.replay import to_samples
from sb3_q2opt.distributed.wire import small
from sb3_q2opt.protocol import binary_action_dims
from sb3_q2opt.q2opt import Q2Opt

__all__ = ["Collector", "EnvSpec", "Learner", "SpacesEnv", "Updater", "Weights"]

_NEVER = 2**62  # learning_starts of models that never train themselves


class SpacesEnv(gym.Env):
    """An env that only has the spaces of another (for models that never act).

    :param observation_space: the real env's observation space
    :param action_space: its action space
    :param binary_dims: its ``binary_action_dims``
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, binary_dims=()
    ) -> None:
        self.observation_space, self.action_space = observation_space, action_space
        self.binary_action_dims = tuple(binary_dims)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        raise RuntimeError("SpacesEnv carries spaces only; it cannot step")


@dataclass
class EnvSpec:
    """How to build the run's env anywhere: ``gym.make(env_id, **env_kwargs)`` (envs are never
    pickled), and its spaces, read once at the start.

    :param env_id: a registered id
    :param env_kwargs: its keyword arguments
    """

    env_id: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    observation_space: spaces.Space | None = None
    action_space: spaces.Space | None = None
    binary_dims: tuple[int, ...] = ()
    max_episode_steps: int | None = None
    #: the longest episode: the registered TimeLimit, else an env's own ``max_steps`` or
    #: ``max_episode_steps`` attribute (BinGrasp ends its episodes itself); None if neither
    episode_limit: int | None = None

    entry_point: Any = None

    def __getstate__(self) -> dict[str, Any]:
        # every actor's constructor argument: its spaces pickle small at any image size
        return small(dict(self.__dict__))

    def make(self) -> gym.Env:
        """The env, in any process: where the id is not registered yet (a fresh Ray worker),
        the module of its entry point is imported first (the package that registers it, e.g.
        ``grasp_gym``), or the id is registered with the entry point found at :meth:`probe`."""
        if self.env_id not in gym.registry and self.entry_point is not None:
            if isinstance(self.entry_point, str):
                importlib.import_module(self.entry_point.split(":")[0])
            if self.env_id not in gym.registry:
                gym.register(
                    self.env_id,
                    entry_point=self.entry_point,
                    max_episode_steps=self.max_episode_steps,
                )
        return gym.make(self.env_id, **self.env_kwargs)

    def probe(self) -> EnvSpec:
        """Make the env once (here, not in a worker later), read its spaces, close it.

        :raises ValueError: an id Gymnasium does not know, with the ids it suggests
        """
        try:
            env = self.make()
        except gym.error.Error as err:
            raise ValueError(f"env {self.env_id!r}: {err}") from None
        self.entry_point = gym.spec(self.env_id).entry_point
        try:
            self.observation_space, self.action_space = env.observation_space, env.action_space
            self.binary_dims = tuple(binary_action_dims(env))
            self.max_episode_steps = getattr(env.spec, "max_episode_steps", None)
            self.episode_limit = self.max_episode_steps or _own_limit(env.unwrapped)
        finally:
            env.close()
        return self

    def spaces_env(self) -> SpacesEnv:
        if self.observation_space is None:
            self.probe()
        return SpacesEnv(self.observation_space, self.action_space, self.binary_dims)


def _own_limit(env: gym.Env) -> int | None:
    for name in ("max_episode_steps", "max_steps"):
        value = getattr(env, name, None)
        if isinstance(value, int | np.integer) and not isinstance(value, bool) and value > 0:
            return int(value)
    return None


@dataclass
class Weights:
    """A version of the critic's three networks, by value: each a ``torch.save`` blob (plain
    bytes travel through Ray as one buffer; tensors deserialised in place from Ray's shared
    memory crashed a driver that loaded them, so none are sent).

    :param version: how many times the learner published (0: the initial weights)
    :param critic: θ, what collectors act with
    :param target1: θ̄1 (evaluates the target action)
    :param target2: θ̄2 (picks it by CEM)
    :param num_timesteps: env steps of the run when published
    """

    version: int
    critic: bytes
    target1: bytes
    target2: bytes
    num_timesteps: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (bytes and ints), as the weight store holds them: unpickling this
        needs no class of this package, so the store's process never imports torch."""
        return {
            "version": self.version,
            "critic": self.critic,
            "target1": self.target1,
            "target2": self.target2,
            "num_timesteps": self.num_timesteps,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Weights | None:
        """The inverse of :meth:`to_dict` (None stays None)."""
        return None if data is None else cls(**data)

    @staticmethod
    def pack(module: th.nn.Module) -> bytes:
        buffer = io.BytesIO()
        th.save(module.state_dict(), buffer)
        return buffer.getvalue()

    def state(self, part: str) -> dict[str, th.Tensor]:
        """The state dict of ``part`` ("critic", "target1" or "target2")."""
        return th.load(io.BytesIO(getattr(self, part)), map_location="cpu", weights_only=True)

    def load_into(self, policy: Any, parts: tuple[str, ...] = ("critic", "target1", "target2")):
        """Load the named parts into a :class:`~sb3_q2opt.policies.Q2OptPolicy`."""
        nets = {
            "critic": policy.critic,
            "target1": policy.critic_target1,
            "target2": policy.critic_target2,
        }
        for part in parts:
            nets[part].load_state_dict(self.state(part))


class _NoOptimizer:
    """The optimizer of a model that never takes a gradient step (a collector's, an updater's):
    it holds nothing, and spares the process torch's import of ``torch._dynamo`` (which
    building any ``torch.optim`` optimizer triggers: ~1.5 s of CPU, most of an actor's start)."""

    def __init__(self, params: Any, **kwargs: Any) -> None:
        self.param_groups = [{"params": list(params), **kwargs}]
        self.state: dict[Any, Any] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        pass

    def step(self, closure: Any = None) -> None:
        raise RuntimeError("this role's model takes no gradient steps (only the learner does)")

    def state_dict(self) -> dict[str, Any]:
        return {"state": {}, "param_groups": []}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass


class _Role:
    """A role's model: ``Q2Opt(policy, env, **settings)`` that never trains on its own (and,
    unless ``trains``, holds no optimizer: :class:`_NoOptimizer`)."""

    def __init__(
        self,
        policy: Any,
        env: gym.Env,
        settings: dict[str, Any],
        seed: int | None,
        trains: bool = False,
    ):
        kwargs = {**settings, "seed": seed, "learning_starts": _NEVER, "device": "cpu"}
        if not trains:
            kwargs["policy_kwargs"] = {
                **(settings.get("policy_kwargs") or {}),
                "optimizer_class": _NoOptimizer,
            }
        kwargs["buffer_size"] = 1
        kwargs["optimize_memory_usage"] = False
        kwargs.pop("n_steps", None)  # n-step windows are the replay's business
        self.model = Q2Opt(policy, env, **kwargs)
        self.version = -1

    def load(self, weights: Weights, parts: tuple[str, ...]) -> bool:
        """Load the named networks of ``weights`` if they are newer than what is held."""
        if weights.version <= self.version:
            return False
        weights.load_into(self.model.policy, parts)
        self.version = weights.version
        return True


class Collector(_Role):
    """
    One env and a CPU copy of the critic; acts as single-process ``Q2Opt`` does.

    :param spec: the env to build (here, inside the collector)
    :param policy: the policy name or class
    :param settings: the run's Q2Opt settings
    :param index: the collector's index (episode ids start with it)
    :param incarnation: how many times this collector was started before
    :param seed: the run's seed (the env's is derived from it, index and incarnation)
    :param rebuild_every: close and rebuild the env every this many episodes (None: never),
        for envs whose memory a new instance frees; not BinGrasp's: pybullet keeps every shape
        it built for the life of the process, so a new env in the same process builds them again
        and grows faster (docs/distributed.md, "Memory of a long-running collector")
    """

    def __init__(
        self,
        spec: EnvSpec,
        policy: Any,
        settings: dict[str, Any],
        index: int = 0,
        incarnation: int = 0,
        seed: int | None = None,
        rebuild_every: int | None = None,
    ) -> None:
        self.spec, self.index, self.incarnation = spec, index, incarnation
        self.seed = None if seed is None else int(seed) + 1 + index + 1000 * incarnation
        super().__init__(policy, spec.make(), settings, self.seed)
        self.recorder = EpisodeRecorder(index, incarnation)
        self.rebuild_every = rebuild_every
        self.episodes_since_build = 0
        self.rebuilds = 0
        _, self._callback = self.model._setup_learn(_NEVER, None, True, "collector", False)

    def set_weights(self, weights: Weights) -> bool:
        """Act with ``weights.critic`` (``weights.target1`` with ``acting_critic="average"``)
        from now on, if newer than what is held."""
        average = self.model.policy.cem_config.acting_critic == "average"
        changed = self.load(weights, ("target1",) if average else ("critic",))
        self.recorder.weights_version = self.version
        return changed

    def run_episodes(self, n: int, num_timesteps: int) -> list[EpisodeRecord]:
        """
        Act ``n`` whole episodes.

        :param n: episodes
        :param num_timesteps: the run's env steps so far (where the exploration schedule is)
        :return: the finished episodes, in order
        """
        model = self.model
        model.num_timesteps = int(num_timesteps)
        if self.rebuild_every and self.episodes_since_build >= self.rebuild_every:
            self.rebuild_env()
        try:
            model.collect_rollouts(
                model.env,
                callback=self._callback,
                train_freq=TrainFreq(n, TrainFrequencyUnit.EPISODE),
                replay_buffer=self.recorder,  # type: ignore[arg-type]
                learning_starts=_NEVER,
                log_interval=None,
            )
        except BaseException:
            self.recorder.drop_unfinished()  # an unfinished episode is never sent
            raise
        episodes = self.recorder.pop_finished()
        self.episodes_since_build += len(episodes)
        return episodes

    def rebuild_env(self) -> None:
        """Close the env and build a new one (a new seed, a new exploration policy)."""
        model = self.model
        model.env.close()
        self.rebuilds += 1
        model.set_env(self.spec.make())
        model.env.seed(None if self.seed is None else self.seed + 7919 * self.rebuilds)
        model._last_obs = model.env.reset()
        model._exploration = model.make_exploration()  # its policy may hold the old env
        self.episodes_since_build = 0

    def close(self) -> None:
        self.model.env.close()


class Updater(_Role):
    """
    θ̄1 and θ̄2; labels batches with ``Q2Opt.bellman_targets``.

    :param spec: gives the spaces
    :param policy: the policy name or class
    :param settings: the run's Q2Opt settings
    :param seed: seeds the generator of τ', τ'' and CEM
    """

    def __init__(
        self, spec: EnvSpec, policy: Any, settings: dict[str, Any], seed: int | None = None
    ) -> None:
        super().__init__(policy, spec.spaces_env(), settings, seed)
        self.generator = th.Generator().manual_seed(0 if seed is None else int(seed))

    def set_weights(self, weights: Weights) -> bool:
        return self.load(weights, ("target1", "target2"))

    def label(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The batch with its Bellman targets (``targets``, (B, N')) and the target version.

        :param batch: a numpy batch of :meth:`EpisodeReplay.sample`
        """
        target = self.model.bellman_targets(to_samples(batch), self.generator)
        out = dict(batch)
        out["targets"] = target.numpy()
        out["target_version"] = self.version
        return out


class Learner(_Role):
    """
    θ, Adam, θ̄1 (Polyak) and θ̄2 (every ``target_lag``); runs ``Q2Opt.fit`` on labelled batches.

    :param spec: gives the spaces
    :param policy: the policy name or class
    :param settings: the run's Q2Opt settings
    :param seed: the model's seed (its initial weights)
    """

    def __init__(
        self, spec: EnvSpec, policy: Any, settings: dict[str, Any], seed: int | None = None
    ) -> None:
        super().__init__(policy, spec.spaces_env(), settings, seed, trains=True)
        self.settings = dict(settings)
        self.published = 0
        self.stats: dict[str, list[float]] = {}

    def fit(self, labelled: dict[str, Any]) -> float:
        """One gradient step on a labelled batch (:meth:`Updater.label`)."""
        model = self.model
        model.policy.set_training_mode(True)
        # the schedule at the model's progress (SB3's _update_learning_rate, without its logging)
        lr = model.lr_schedule(model._current_progress_remaining)
        update_learning_rate(model.policy.optimizer, lr)
        target = th.as_tensor(np.array(labelled["targets"]))
        return model.fit(to_samples(labelled), target, self.stats)

    @property
    def gradient_steps(self) -> int:
        return int(self.model._n_updates)

    def weights(self, num_timesteps: int = 0) -> Weights:
        """The current networks as a new version."""
        self.published += 1
        policy = self.model.policy
        return Weights(
            version=self.published,
            critic=Weights.pack(policy.critic),
            target1=Weights.pack(policy.critic_target1),
            target2=Weights.pack(policy.critic_target2),
            num_timesteps=int(num_timesteps),
        )

    def initial_weights(self) -> Weights:
        w = self.weights()
        self.published = 0
        return Weights(0, w.critic, w.target1, w.target2)

    def state(self) -> dict[str, Any]:
        """Everything a checkpoint restores: networks, optimizer, counts."""
        policy = self.model.policy
        return {
            "policy": copy.deepcopy(policy.state_dict()),
            "optimizer": copy.deepcopy(policy.optimizer.state_dict()),
            "n_updates": int(self.model._n_updates),
            "published": self.published,
        }

    def restore(self, state: dict[str, Any]) -> None:
        policy = self.model.policy
        policy.load_state_dict(state["policy"])
        policy.optimizer.load_state_dict(state["optimizer"])
        self.model._n_updates = int(state["n_updates"])
        self.published = int(state["published"])
