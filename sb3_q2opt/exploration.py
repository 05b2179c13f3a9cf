"""Scripted-then-ε-greedy exploration (paper, "Experimental Setup": the first 5000 steps act with
a scripted policy, then ε-greedy around the CEM policy with ε = 0.2).

Nothing here is env-specific: the exploration policy is a name the env offers through its
``named_policies`` (:mod:`sb3_q2opt.protocol`), ``"random"``, an object with SB3's ``predict``,
or a factory ``(env, seed) -> predictor``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sb3_q2opt.protocol import binary_action_dims, make_named_policy, named_policies
from sb3_q2opt.rollout import check_binary_probs

__all__ = ["Exploration"]


def _check_unit(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return float(value)


def _env_id(env: Any) -> str:
    """The Gymnasium id of ``env`` or of a VecEnv's first env, else its class name."""
    spec = getattr(env, "spec", None)
    if spec is None and hasattr(env, "get_attr"):  # a VecEnv: ask its first env
        try:
            spec = env.get_attr("spec", [0])[0]
        except Exception:  # noqa: BLE001 - a name for a warning, never an error
            spec = None
    first = getattr(env, "envs", [env])[0]  # DummyVecEnv's first env (SubprocVecEnv: its own)
    return getattr(spec, "id", None) or type(getattr(first, "unwrapped", first)).__name__


class Exploration:
    """
    Which actions the algorithm takes while it learns.

    - env steps ``t < steps``: the exploration policy acts (its actions are stored scaled, with
      binary dimensions as exactly ±1);
    - afterwards: the greedy CEM policy, each env independently replaced by a random action with
      probability ``epsilon``; with ``mix > 0`` each episode that starts after the hand-over is
      driven by the exploration policy instead with probability ``mix`` (its episodes keep
      coming into the replay).

    Random actions are uniform on [−1, 1] in the continuous dimensions; binary dimension ``i``
    (of the env's ``binary_action_dims``) is on with probability ``binary_probs[i]`` (0.5 each
    by default: a uniform action). An episode-ending switch on with probability 1/2 ends half
    of the random steps' episodes; a small probability keeps random steps inside episodes.

    The predictor is built on first use (:meth:`bind`), from the env the algorithm learns on.

    :param steps: env steps acting with ``policy`` (paper: 5000)
    :param policy: a name in the env's ``named_policies`` (default ``"scripted"``: the paper's
        scripted policy where the env offers one; elsewhere uniform random actions, with one
        warning), ``"random"``, an object with ``predict``, or a factory ``(env, seed)``
    :param epsilon: ε of the ε-greedy phase (paper: 0.2)
    :param binary_probs: probability that each binary dimension is on in a random action: one
        number for all, or one per binary dimension
    :param mix: share of the episodes after the hand-over that the exploration policy drives
    :param policy_epsilon: probability that a step of the exploration policy is replaced by a
        random action (a stochastic scripted policy: its data then shows what early terminations
        and other actions it never takes are worth)
    :raises ValueError: a negative ``steps``; ``epsilon``, ``mix`` or a probability outside
        [0, 1]; or a ``policy`` that is neither a name, a predictor nor a factory
    """

    def __init__(
        self,
        steps: int = 5000,
        policy: Any = "scripted",
        epsilon: float = 0.2,
        binary_probs: float | Sequence[float] = 0.5,
        mix: float = 0.0,
        policy_epsilon: float = 0.0,
    ) -> None:
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 0:
            raise ValueError(f"exploration_steps must be an int >= 0, got {steps!r}")
        _check_unit("epsilon", epsilon)
        _check_unit("exploration_mix", mix)
        _check_unit("exploration_epsilon", policy_epsilon)
        probs = check_binary_probs(binary_probs, None)  # the env's dims: check_env
        if probs is None:
            raise ValueError("random_binary_probs must be numbers in [0, 1], got None")
        self.factory: Callable[[Any, int | None], Any] | None = None
        self.predictor: Any = None
        if isinstance(policy, str):
            if not policy:
                raise ValueError("exploration_policy must not be an empty name")
        elif isinstance(policy, type) or (callable(policy) and not hasattr(policy, "predict")):
            self.factory = policy
        elif callable(getattr(policy, "predict", None)):
            self.predictor = policy
        else:
            raise ValueError(
                "exploration_policy must be a policy name (e.g. 'scripted', 'random'), an object "
                f"with predict(), or a factory (env, seed) -> predictor; got {policy!r}"
            )
        self.steps = int(steps)
        self.policy = policy
        self.epsilon = float(epsilon)
        self.binary_probs = probs
        self.mix = float(mix)
        self.policy_epsilon = float(policy_epsilon)
        self._bound = self.predictor is not None
        self._state: Any = None
        self._starts: np.ndarray | None = None
        self._driven: np.ndarray | None = None  # envs whose episode the exploration policy drives
        #: per env, whether the last :meth:`scaled_actions` came from the exploration policy
        self.last_teacher: np.ndarray = np.zeros(0, dtype=bool)

    @property
    def name(self) -> str:
        """The policy's name as saved with a model ("custom" for objects and factories)."""
        return self.policy if isinstance(self.policy, str) else "custom"

    def check_env(self, env: Any) -> None:
        """Refuse a policy name that ``env`` does not offer (except the default "scripted", which
        falls back to random actions with a warning, see :meth:`bind`).

        :raises ValueError: naming the policies the env offers
        """
        check_binary_probs(self.binary_probs, binary_action_dims(env))
        name = self.policy if isinstance(self.policy, str) else None
        offered = named_policies(env)
        if name is not None and name not in ("random", "scripted") and name not in offered:
            raise ValueError(
                f"exploration_policy={name!r}: the env offers no such policy (its named_policies: "
                f"{', '.join(sorted(offered)) or 'none'}); use 'random', an object with "
                "predict(), or a factory (env, seed) -> predictor"
            )

    def bind(self, env: Any, seed: int | None) -> None:
        """Build the exploration predictor for ``env`` (once; later calls do nothing).

        :param env: the env (or VecEnv) the algorithm learns on
        :param seed: the predictor's seed
        """
        if self._bound:
            return
        self._bound = True
        if self.factory is not None:
            self.predictor = self.factory(env, seed)
        elif self.policy != "random":
            if self.policy in named_policies(env):
                self.predictor = make_named_policy(env, self.policy, seed)
            elif self.steps > 0:
                warnings.warn(
                    f"exploration_policy={self.policy!r}: the env {_env_id(env)} offers no such "
                    f"policy (see sb3_q2opt.protocol); the first {self.steps} steps act with "
                    "uniform random actions instead",
                    stacklevel=4,
                )

    def epsilon_at(self, timestep: int) -> float:
        """1.0 while the exploration policy acts, ``epsilon`` afterwards."""
        return 1.0 if timestep < self.steps else self.epsilon

    def episode_ended(self, dones: np.ndarray) -> None:
        """Tell a stateful exploration policy which envs start a new episode next."""
        self._starts = np.asarray(dones, dtype=bool).copy()

    def scaled_actions(self, timestep: int, obs: Any, n_envs: int, policy: Any) -> np.ndarray:
        """
        The next actions of ``n_envs`` envs, in the scaled [−1, 1] space, binary dimensions ±1.

        :param timestep: env steps so far
        :param obs: the current observations (a VecEnv batch)
        :param n_envs: number of envs
        :param policy: the learned :class:`~sb3_q2opt.policies.Q2OptPolicy` (its ``predict``,
            ``scale_action``, ``canonical`` and ``binary_action_dims``)
        :return: scaled actions (n_envs, A)
        """

        def scaled(actions: Any) -> np.ndarray:
            return policy.canonical(policy.scale_action(np.asarray(actions).reshape(n_envs, -1)))

        starts = self._starts
        if starts is None or self._state is None:
            starts = np.ones(n_envs, dtype=bool)
        before = timestep < self.steps
        if self._driven is None or before:
            self._driven = np.full(n_envs, before)
        elif self.mix > 0.0 and starts.any():
            # after the hand-over, a new episode is the exploration policy's with probability mix
            self._driven[starts] = np.random.rand(int(starts.sum())) < self.mix
        teacher = None
        if self.predictor is not None and (before or self.mix > 0.0):
            teacher, self._state = self.predictor.predict(
                obs, state=self._state, episode_start=starts, deterministic=False
            )
            teacher = scaled(teacher)
            noisy = np.random.rand(n_envs) < self.policy_epsilon if self.policy_epsilon else None
            if noisy is not None and noisy.any():
                teacher[noisy] = self.random_actions(int(noisy.sum()), policy)
        if before:
            self.last_teacher = np.ones(n_envs, dtype=bool)
            return self.random_actions(n_envs, policy) if teacher is None else teacher
        actions = scaled(policy.predict(obs, deterministic=False)[0])
        # ε-greedy around CEM: each env independently takes a random action w.p. ε
        explore = np.random.rand(n_envs) < self.epsilon
        if explore.any():
            actions[explore] = self.random_actions(int(explore.sum()), policy)
        self.last_teacher = np.zeros(n_envs, dtype=bool)
        if teacher is not None:
            actions[self._driven] = teacher[self._driven]
            self.last_teacher = self._driven.copy()
        return actions

    def random_actions(self, n: int, policy: Any) -> np.ndarray:
        """``n`` random scaled actions: uniform continuous dimensions, binary dimension ``i`` on
        with probability ``binary_probs[i]``.

        :param n: number of actions
        :param policy: gives the action space and the binary dimensions
        """
        dim = int(np.prod(policy.action_space.shape))
        u = np.random.uniform(-1.0, 1.0, size=(n, dim)).astype(np.float32)
        dims = list(policy.binary_action_dims)
        if dims:
            # u > 1 − 2p is on with probability p (for p = 1/2: u > 0, a uniform action)
            on = u[:, dims] > (1.0 - 2.0 * np.broadcast_to(self.binary_probs, (len(dims),)))
            u[:, dims] = np.where(on, 1.0, -1.0)
        return policy.canonical(u)

    @classmethod
    def restore(cls, name: str, previous: Any, **settings: Any) -> Exploration:
        """The exploration of a model built or loaded with these saved settings.

        :param name: the saved policy name ("custom" for an object or factory, never saved)
        :param previous: the :class:`Exploration` of this process, which may hold the object
        :param settings: ``steps``, ``epsilon``, ``binary_probs``, ``mix``
        """
        policy: Any = name
        if name == "custom":
            held = previous is not None and previous.name == "custom"
            policy = previous.policy if held else "random"
            if not held:
                warnings.warn(
                    "the custom exploration policy is not saved with the model; exploring with "
                    "uniform random actions",
                    stacklevel=3,
                )
        return cls(policy=policy, **settings)
