"""Q2Opt: QT-Opt, Q2R-Opt and Q2F-Opt (Bodnar et al.) on Stable-Baselines3's OffPolicyAlgorithm."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_q2opt.augment import shift_observations
from sb3_q2opt.bellman import BellmanUpdater
from sb3_q2opt.ensemble import member
from sb3_q2opt.exploration import Exploration
from sb3_q2opt.losses import check_kappa
from sb3_q2opt.nstep import (
    NStepBoxReplayBuffer,
    NStepDictReplayBuffer,
    check_n_steps_on,
    check_switch,
    check_switch_rows,
)
from sb3_q2opt.offline import learn_offline, warm_start
from sb3_q2opt.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, Q2OptPolicy
from sb3_q2opt.protocol import action_alternatives as protocol_alternatives
from sb3_q2opt.protocol import binary_action_dims
from sb3_q2opt.replay_io import compact, restore
from sb3_q2opt.selector import CEMConfig
from sb3_q2opt.variants import get_variant

SelfQ2Opt = TypeVar("SelfQ2Opt", bound="Q2Opt")

# set by _setup_model from the algorithm's own settings; older models saved them in policy_kwargs
_POLICY_SETTINGS = ("variant", "n_quantiles", "risk", "binary_action_dims", "cem", "cem_seed")


def _check_action_space(space: spaces.Space) -> None:
    """CEM searches a bounded box."""
    if not isinstance(space, spaces.Box):
        raise ValueError(f"Q2Opt needs a Box action space, got {space}")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise ValueError(f"Q2Opt needs a bounded Box action space for CEM, got {space}")


def _check_counts(**counts: Any) -> None:
    for name, value in counts.items():
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")


def _record(
    stats: dict[str, list[float]],
    values: th.Tensor,
    loss: th.Tensor,
    target: th.Tensor,
    cem_scores: th.Tensor | None,
) -> None:
    """Append one gradient step's numbers to the lists logged under ``train/``."""
    spread = values.max(dim=1).values - values.min(dim=1).values
    row = {"loss": loss, "q_mean": values, "quantile_spread": spread, "target_mean": target}
    if cem_scores is not None:
        row["cem_score"] = cem_scores
    for key, value in row.items():
        stats.setdefault(key, []).append(value.detach().mean().item())


def _settle_policy_kwargs(model: Q2Opt) -> None:
    """Put the algorithm's own settings into ``model.policy_kwargs`` for the policy it builds.

    Models saved before :class:`CEMConfig` existed hold the CEM settings as plain attributes
    (and in their ``policy_kwargs``) and acted deterministically from a fixed seed.
    """
    # as attributes: an old layout's saved settings, or ``Q2Opt.load(path, cem_samples=...)``
    given = {k: model.__dict__.pop(k) for k in CEMConfig.KEYWORDS if k in model.__dict__}
    if given and any(k in model.policy_kwargs for k in CEMConfig.KEYWORDS):  # the old layout
        given.setdefault("deterministic_seeding", "fixed")
        given.setdefault("acting_critic", "online")
    elif "acting_critic" not in vars(model.cem):  # saved before the setting existed: θ acted
        given.setdefault("acting_critic", "online")
    model.cem = CEMConfig.from_keywords({**model.cem.keywords(), **given})
    for key in _POLICY_SETTINGS + tuple(CEMConfig.KEYWORDS):
        model.policy_kwargs.pop(key, None)
    model.policy_kwargs.update(
        variant=model.variant,
        n_quantiles=model.n_quantiles,
        risk=model.risk,
        binary_action_dims=model.binary_action_dims,
        cem=model.cem,
        cem_seed=0 if model.seed is None else int(model.seed),
    )


def _replay_settings(
    env: GymEnv | None,
    optimize_memory_usage: bool | None,
    replay_buffer_class: type[ReplayBuffer] | None,
    replay_buffer_kwargs: dict[str, Any] | None,
    n_steps: int = 1,
) -> tuple[bool, dict[str, Any]]:
    """Each frame stored once for Box observations (SB3 cannot do it for Dict ones, nor for
    n-step returns)."""
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if optimize_memory_usage is None:
        optimize_memory_usage = (
            n_steps == 1 and env is not None and not isinstance(env.observation_space, spaces.Dict)
        )
    kwargs = dict(replay_buffer_kwargs or {})
    if optimize_memory_usage and replay_buffer_class is None:
        # SB3 cannot combine both; every BinGrasp episode end is a termination anyway
        kwargs.setdefault("handle_timeout_termination", False)
    return optimize_memory_usage, kwargs


def _alternatives_rule(env: Any) -> Any:
    """The ``action_alternatives`` rule of ``env``.

    :raises ValueError: the env offers none
    """
    rule = protocol_alternatives(env)
    if rule is None:
        raise ValueError(
            "action_alternatives=True: the env offers no action_alternatives rule "
            "(see sb3_q2opt.protocol)"
        )
    return rule


class Q2Opt(OffPolicyAlgorithm):
    """
    Quantile QT-Opt (Bodnar et al., "Quantile QT-Opt for Risk-Aware Vision-Based Robotic
    Grasping") and QT-Opt (Kalashnikov et al. 2018): actor-free Q-learning for continuous (and
    mixed binary) Box actions, acting by CEM on the critic. What differs between the variants is
    in :mod:`sb3_q2opt.variants`; targets in :class:`~sb3_q2opt.bellman.BellmanUpdater`:
    q̂ = r·1 + γ(1 − done)·q_θ̄1(s', π_θ̄2(s', τ''), τ'). θ̄1 is a Polyak average of θ (``tau``
    every gradient step), θ̄2 a copy of θ̄1 every ``target_lag`` gradient steps.

    Replay: SB3's ReplayBuffer with ``optimize_memory_usage=True`` for Box observations (each frame
    stored once) and ``handle_timeout_termination=False``: every done counts as a termination,
    exact for BinGrasp (its step limit ends with the lift-and-check). For envs with time-limit
    truncations pass ``optimize_memory_usage=False``. Dict observations use DictReplayBuffer.
    With ``n_steps > 1``: SB3's NStepReplayBuffer (Box) or
    :class:`~sb3_q2opt.nstep.NStepDictReplayBuffer` (Dict), frames stored per transition.

    :param policy: "CnnPolicy", "MlpPolicy", "MultiInputPolicy" or a Q2OptPolicy class
    :param env: the environment (or its registered id)
    :param variant: "qtopt", "q2r" or "q2f"
    :param risk: q2f: a distortion ("cpw(0.71)", "wang(-0.75)", "cvar(0.4)", "norm(3)", "pow(-2)")
        or callable β(τ); q2r: a spec turned into quantile weights, or N weights; qtopt: None
    :param learning_rate: Adam learning rate (paper: 1e-4; see docs/results.md for 1e-3)
    :param buffer_size: replay capacity (about 0.67 MB a transition at 472×472, 12 kB at 64×64)
    :param learning_starts: env steps before the first gradient step
    :param batch_size: minibatch size (64 for a CPU; the paper: 4096)
    :param tau: Polyak coefficient of θ̄1
    :param target_lag: gradient steps between copies θ̄2 ← θ̄1 (the first release: 1000)
    :param gamma: discount (paper: 0.9)
    :param train_freq: update every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: gradient steps per update (−1: as many as env steps)
    :param n_steps: n of n-step returns (1: the paper's one-step targets)
    :param n_steps_on: "all" (default) or "teacher": with ``n_steps > 1``, n-step returns on
        every transition or only on the exploration policy's steps (before the hand-over, its
        ``exploration_mix`` episodes, and datasets filled with ``teacher=True``), one-step
        returns on the agent's own (:mod:`sb3_q2opt.nstep`; docs/results.md 1k)
    :param switch_share: expected share of each batch drawn from the transitions where a binary
        action dimension of ``switch_dims`` switches (the gripper closes or opens); 0 (default):
        uniform replay. The rest of the batch stays uniform (docs/results.md 1k)
    :param switch_dims: the binary action dimensions ``switch_share`` watches (None: all of the
        env's ``binary_action_dims``)
    :param switch_rows: the transitions ``switch_share`` draws: "all" (default; every switch of
        a watched dimension), "last_on" (per episode, the last step at which one turns on:
        the close the episode's outcome followed) or "before_end" (per episode, its
        second-to-last transition, whatever its action: one TD backup from the outcome; any
        env, ``switch_dims`` unused); the last two marked when the episode ends
    :param image_shift: DrQ's random shift of the train batch's images, in pixels (0: none)
    :param n_quantiles: N: q2r outputs (default 100), q2f online τ samples (default 32)
    :param n_target_quantiles: N' of q2f (default 32)
    :param n_policy_quantiles: K, q2f's levels τ'' when acting and in the targets (default 8)
    :param policy_tau_sampling: q2f: "stratified" (default) or "uniform" τ''
    :param deterministic_seeding: "observation" (default) or "fixed": how deterministic CEM is
        seeded
    :param acting_critic: "average" (default: θ̄1, the Polyak average; docs/results.md 1f) or
        "online" (θ, as the paper's agents): the network the policy acts with
        (:class:`~sb3_q2opt.selector.CEMConfig`)
    :param kappa: Huber threshold κ: 1 (Dopamine's IQN); the paper's 0.002 barely learns at batch
        64 (docs/results.md). ``sb3_q2opt.presets.PAPER`` holds the paper's settings
    :param cem_iterations: CEM iterations (paper: 2)
    :param cem_samples: CEM samples per iteration (paper: 64)
    :param cem_elites: CEM elites (QT-Opt: 6); these six form :attr:`cem`, a
        :class:`~sb3_q2opt.selector.CEMConfig` that documents them
    :param exploration_steps: env steps acting with ``exploration_policy`` (paper: 5000)
    :param exploration_policy: a name the env offers ("scripted"), "random", an object with
        ``predict`` or a factory ``(env, seed)`` (:class:`~sb3_q2opt.exploration.Exploration`)
    :param epsilon: ε of the ε-greedy policy after exploration (paper: 0.2)
    :param random_binary_probs: probability that a binary action dimension is on in a random
        action (one number, or one per ``binary_action_dims``; 0.5: uniform)
    :param exploration_mix: share of the episodes after ``exploration_steps`` that
        ``exploration_policy`` still drives
    :param exploration_epsilon: probability that a step of ``exploration_policy`` is replaced by
        a random action
    :param action_alternatives: act with the env's ``action_alternatives`` rule
        (:mod:`sb3_q2opt.protocol`): an action it offers alternatives for, in training and in
        ``predict``, becomes the alternative the acting critic scores highest (BinGrasp: closes
        made in place; docs/results.md 1w). Saved as a flag; the rule comes from the env
    :param max_grad_norm: gradient-norm clip (None: no clipping)
    :param replay_buffer_class: replay buffer class (None: ReplayBuffer / DictReplayBuffer)
    :param replay_buffer_kwargs: its kwargs
    :param optimize_memory_usage: None: True for Box observations, False for Dict ones
    :param stats_window_size: episodes averaged in rollout logs
    :param tensorboard_log: tensorboard directory
    :param policy_kwargs: policy kwargs (net_arch, hidden_dim, norm, features_extractor_class,
        n_critics: K critics taking turns, acting on their mean ψ, :mod:`sb3_q2opt.ensemble`)
    :param verbose: verbosity
    :param seed: seed (also the seed of deterministic CEM)
    :param device: torch device
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": CnnPolicy,
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: Q2OptPolicy

    def __init__(
        self,
        policy: str | type[Q2OptPolicy],
        env: GymEnv | str,
        variant: str = "q2f",
        risk: Any = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 64,
        tau: float = 0.005,
        target_lag: int = 100,
        gamma: float = 0.9,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        n_steps: int = 1,
        n_steps_on: str = "all",
        switch_share: float = 0.0,
        switch_dims: tuple[int, ...] | None = None,
        switch_rows: str = "all",
        image_shift: int = 0,
        n_quantiles: int | None = None,
        n_target_quantiles: int = 32,
        n_policy_quantiles: int = 8,
        policy_tau_sampling: str = "stratified",
        deterministic_seeding: str = "observation",
        acting_critic: str = "average",
        kappa: float = 1.0,
        cem_iterations: int = 2,
        cem_samples: int = 64,
        cem_elites: int = 6,
        exploration_steps: int = 5000,
        exploration_policy: Any = "scripted",
        epsilon: float = 0.2,
        random_binary_probs: float | tuple[float, ...] = 0.5,
        exploration_mix: float = 0.0,
        exploration_epsilon: float = 0.0,
        action_alternatives: bool = False,
        max_grad_norm: float | None = 10.0,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        kind = get_variant(variant)
        kappa = check_kappa(kappa)
        kind.resolve_risk(risk, kind.n_quantiles(n_quantiles))  # a bad risk fails before set-up
        exploration = Exploration(
            exploration_steps,
            exploration_policy,
            epsilon,
            random_binary_probs,
            exploration_mix,
            exploration_epsilon,
        )
        self.cem = CEMConfig(
            iterations=cem_iterations,
            samples=cem_samples,
            elites=cem_elites,
            n_policy_quantiles=n_policy_quantiles,
            policy_tau_sampling=policy_tau_sampling,
            deterministic_seeding=deterministic_seeding,
            acting_critic=acting_critic,
        )
        _check_counts(target_lag=target_lag, n_target_quantiles=n_target_quantiles)
        if env is not None:
            env = maybe_make_env(env, verbose)
            _check_action_space(env.action_space)
            exploration.check_env(env)
        if not isinstance(action_alternatives, bool | np.bool_):
            raise ValueError(
                f"action_alternatives must be True or False, got {action_alternatives!r}"
            )
        n_steps_on = check_n_steps_on(n_steps_on)
        if n_steps_on != "all" and n_steps == 1:
            raise ValueError(f"n_steps_on={n_steps_on!r} needs n_steps > 1 (got n_steps=1)")
        if switch_share and optimize_memory_usage is None:
            optimize_memory_usage = False  # the switch-sampling buffers store s' per transition
        optimize_memory_usage, replay_buffer_kwargs = _replay_settings(
            env, optimize_memory_usage, replay_buffer_class, replay_buffer_kwargs, n_steps
        )
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            n_steps=int(n_steps),
            action_noise=None,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=dict(policy_kwargs or {}),
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        self.variant, self.risk = kind.name, risk
        self.n_quantiles = kind.n_quantiles(n_quantiles)
        self.n_target_quantiles = n_target_quantiles
        self.kappa = kappa
        self.target_lag = target_lag
        self.n_steps_on = n_steps_on
        self.binary_action_dims = binary_action_dims(self.env) if self.env is not None else ()
        dims = self.binary_action_dims if switch_dims is None else switch_dims
        # without an env (Q2Opt.load builds the model first): checked against no action space
        space = getattr(self, "action_space", None)
        n_actions = int(np.prod(space.shape)) if space is not None else 1 << 30
        self.switch_rows = check_switch_rows(switch_rows)
        self.switch_share, self.switch_dims = check_switch(
            switch_share, dims, n_actions, self.switch_rows
        )
        self.exploration_steps, self.epsilon = exploration.steps, exploration.epsilon
        self.exploration_policy = exploration.name
        self.random_binary_probs = tuple(float(p) for p in exploration.binary_probs)
        self.exploration_mix = exploration.mix
        self.exploration_epsilon = exploration.policy_epsilon
        self._exploration = exploration  # holds a custom policy object (not saved)
        self.action_alternatives = bool(action_alternatives)
        self.max_grad_norm = max_grad_norm
        if isinstance(image_shift, bool) or not isinstance(image_shift, int) or image_shift < 0:
            raise ValueError(f"image_shift must be an int >= 0 (pixels), got {image_shift!r}")
        self.image_shift = image_shift
        self._warned_reward_range = False
        if _init_setup_model:
            self._setup_model()

    def __getattr__(self, name: str) -> Any:
        # the CEM settings under their keyword names: model.cem_samples is model.cem.samples
        cem = self.__dict__.get("cem")
        if cem is not None and name in CEMConfig.KEYWORDS:
            return cem.keywords()[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _setup_model(self) -> None:
        _settle_policy_kwargs(self)
        n_steps = self.n_steps
        on = getattr(self, "n_steps_on", "all")  # models saved before the setting: "all"
        share = getattr(self, "switch_share", 0.0)
        if (n_steps > 1 or share) and self.replay_buffer_class is None:
            # SB3 sets up n-step returns for Box observations only: both chosen here
            if isinstance(self.observation_space, spaces.Dict):
                self.replay_buffer_class = NStepDictReplayBuffer
            elif on == "all" and not share:
                self.replay_buffer_class = NStepReplayBuffer
            else:
                self.replay_buffer_class = NStepBoxReplayBuffer
            self.replay_buffer_kwargs.update({"n_steps": n_steps, "gamma": self.gamma})
            if on != "all":
                self.replay_buffer_kwargs["n_steps_on"] = on
            if share:
                self.replay_buffer_kwargs.update(
                    {"switch_share": share, "switch_dims": tuple(self.switch_dims)}
                )
                rows = getattr(self, "switch_rows", "all")  # models saved before it: "all"
                if rows != "all":
                    self.replay_buffer_kwargs["switch_rows"] = rows
        if self.replay_buffer_class in (
            NStepDictReplayBuffer,
            NStepReplayBuffer,
            NStepBoxReplayBuffer,
        ):
            self.n_steps = 1  # the buffer holds n (SB3 would warn that n_steps is ignored)
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps
        self.bellman = BellmanUpdater(
            gamma=self.gamma,
            variant=self.variant,
            n_target_quantiles=self.n_target_quantiles,
            n_quantiles=self.n_quantiles,
            selector=self.policy.selector,
        )
        self._exploration = self.make_exploration()
        self.bind_alternatives()

    def bind_alternatives(self, env: Any = None) -> None:
        """Give the policy the ``action_alternatives`` rule of ``env`` (default: the model's env)
        where this model acts with one (``action_alternatives=True``; models saved before the
        setting act by CEM alone). A model loaded without an env acts by CEM alone (``predict``
        warns once) until this is called (``set_env`` and ``q2opt``'s evaluation call it).

        :raises ValueError: ``action_alternatives=True`` and an env that offers no rule
        """
        env = self.env if env is None else env
        wanted = bool(getattr(self, "action_alternatives", False))
        rule = None
        if wanted and env is not None:
            rule = _alternatives_rule(env)
        self.policy.alternatives = rule
        self.policy.alternatives_unbound = wanted and rule is None  # predict warns once

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        if getattr(self, "action_alternatives", False):
            _alternatives_rule(env)  # refused before the env is replaced: the model keeps its own
        super().set_env(env, force_reset=force_reset)
        self.bind_alternatives()

    def make_exploration(self) -> Exploration:
        """A new :class:`Exploration` from this model's settings (bound to its env on first
        use); a custom policy object is carried over from the current one."""
        return Exploration.restore(
            self.exploration_policy,
            self.__dict__.get("_exploration"),
            steps=self.exploration_steps,
            epsilon=self.epsilon,
            binary_probs=self.random_binary_probs,
            mix=self.exploration_mix,
            policy_epsilon=self.exploration_epsilon,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "bellman", "_exploration"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        # "policy" holds θ, θ̄1 and θ̄2 (critic, critic_target1, critic_target2)
        return ["policy", "policy.optimizer"], []

    # ------------------------------------------------------------------ acting

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        self._exploration.bind(self.env, self.seed)
        scaled = self._exploration.scaled_actions(
            self.num_timesteps, self._last_obs, n_envs, self.policy
        )
        self.logger.record("rollout/exploring", float(self.num_timesteps < self.exploration_steps))
        self.logger.record("rollout/epsilon", self.current_epsilon)
        if self.policy.alternatives is not None:  # actions the env's rule replaced, so far
            self.logger.record("rollout/alternatives_taken", self.policy.replaced)
        return self.policy.unscale_action(scaled), scaled

    @property
    def current_epsilon(self) -> float:
        """1.0 while the exploration policy acts, ``epsilon`` afterwards."""
        return self._exploration.epsilon_at(self.num_timesteps)

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos):
        if getattr(self, "n_steps_on", "all") == "teacher":
            # the exploration policy's steps are the teacher's (their n-step returns are taken)
            teacher = self._exploration.last_teacher
            infos = [{**info, "teacher": bool(t)} for info, t in zip(infos, teacher, strict=True)]
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self._exploration.episode_ended(dones)  # a stateful exploration policy restarts there

    # ------------------------------------------------------------------ training

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        stats: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            # the only access to the data: anything with SB3's sample() can stand in (batch RL)
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            target = self.bellman_targets(data)
            self.fit(data, target, stats)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in stats.items():
            if values:
                self.logger.record(f"train/{key}", float(np.mean(values)))

    def bellman_targets(self, data: Any, generator: th.Generator | None = None) -> th.Tensor:
        """
        The Bellman targets of a batch on this model's target networks:
        q̂ = r·1 + γ(1 − done)·q_θ̄1(s', π_θ̄2(s', τ''), τ') (paper, "Quantile QT-Opt"). What a
        Bellman-updater process computes (:mod:`sb3_q2opt.distributed`).

        :param data: a batch with SB3's replay fields (``rewards``, ``dones``,
            ``next_observations`` and optionally ``discounts``)
        :param generator: random source of τ', τ'' and CEM (None: torch's global RNG)
        :return: the targets (B, N')
        """
        if not self._warned_reward_range:  # once: rewards outside what the critic can hold
            self._warned_reward_range = get_variant(self.variant).warn_on_rewards(data.rewards)
        next_obs = data.next_observations
        if self.image_shift:  # DrQ: s' shifted here, s in fit(), independently
            next_obs = shift_observations(next_obs, self.observation_space, self.image_shift)
        k = self.training_member
        return self.bellman.targets(
            data.rewards,
            data.dones,
            next_obs,
            member(self.policy.critic_target1, k),
            member(self.policy.critic_target2, k),
            generator=generator,
            gamma=getattr(data, "discounts", None),
        )

    def fit(
        self, data: Any, target: th.Tensor, stats: dict[str, list[float]] | None = None
    ) -> float:
        """
        One gradient step of the online critic θ towards ``target``, then θ̄1's Polyak step and
        (every ``target_lag`` steps) θ̄2 ← θ̄1. What the learner process runs.

        :param data: the batch (``observations``, ``actions``)
        :param target: its Bellman targets (:meth:`bellman_targets`)
        :param stats: lists that collect the step's numbers for the ``train/`` logs
        :return: the loss
        """
        critic, kind = member(self.policy.critic, self.training_member), get_variant(self.variant)
        obs = data.observations
        if self.image_shift:
            obs = shift_observations(obs, self.observation_space, self.image_shift)
        # τ of the online quantiles: N ~ U[0, 1] (q2f), the N midpoints (q2r), none (qtopt)
        taus = kind.train_taus(target.shape[0], self.n_quantiles, self.device)
        actions = data.actions.float().unsqueeze(1)  # (B, 1, A), scaled as stored
        raw = critic.quantiles(critic.embed_state(obs), actions, taus).squeeze(1)  # (B, N)
        # Σ_i E_j ρ^κ_τi(q̂_j − q_i) (paper, eq. qh_loss), or QT-Opt's cross-entropy
        loss = kind.loss(raw, target, taus, self.kappa)
        self.policy.optimizer.zero_grad()  # to None: Adam leaves the other members alone
        loss.backward()
        if self.max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(critic.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()
        self._update_targets()
        if stats is not None:
            _record(stats, kind.values(raw.detach()), loss, target, self.bellman.last_cem_scores)
        return float(loss.detach())

    @property
    def training_member(self) -> int:
        """The critic the next gradient step trains: with ``n_critics = K`` the members take
        turns (step n trains member n mod K); 0 for the paper's single critic."""
        return self._n_updates % self.policy.n_critics

    def _update_targets(self) -> None:
        """θ̄1 ← τθ + (1 − τ)θ̄1 every gradient step; θ̄2 ← θ̄1 every ``target_lag`` steps: of
        the member just trained, counted in its own steps (``n_critics > 1``)."""
        k = self.training_member
        own_steps = self._n_updates // self.policy.n_critics + 1
        self._n_updates += 1
        online = member(self.policy.critic, k)
        target1 = member(self.policy.critic_target1, k)
        polyak_update(online.parameters(), target1.parameters(), self.tau)
        if own_steps % self.target_lag == 0:
            member(self.policy.critic_target2, k).load_state_dict(target1.state_dict())

    # ------------------------------------------------------------------ public API

    def learn(
        self: SelfQ2Opt,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "Q2Opt",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQ2Opt:
        return super().learn(
            total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )

    def save_replay_buffer(self, path: Any) -> None:
        """Pickle the replay buffer without its empty rows (:mod:`sb3_q2opt.replay_io`): the file
        grows with the transitions it holds, not with ``buffer_size``. SB3's
        ``CheckpointCallback(save_replay_buffer=True)`` calls this."""
        if self.replay_buffer is None:
            raise ValueError("this model has no replay buffer to save")
        save_to_pkl(path, compact(self.replay_buffer), self.verbose)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """Load a buffer saved by :meth:`save_replay_buffer` (padded back to its capacity) or by
        SB3 (a whole buffer)."""
        super().load_replay_buffer(path, truncate_last_traj)
        restore(self.replay_buffer)

    def learn_offline(
        self: SelfQ2Opt,
        dataset: Any,
        gradient_steps: int,
        callback: MaybeCallback = None,
        progress_bar: bool = False,
    ) -> SelfQ2Opt:
        """Batch RL from a dataset (a ``minari.MinariDataset`` or its id): the same targets and
        losses, no env step; see :func:`sb3_q2opt.offline.learn_offline`. Returns this model."""
        learn_offline(self, dataset, gradient_steps, callback=callback, progress_bar=progress_bar)
        return self

    def warm_start(self, dataset: Any, gradient_steps: int = 0, progress_bar: bool = False) -> int:
        """Start the replay with a dataset's episodes (as the teacher's) and take
        ``gradient_steps`` offline gradient steps on it, before ``learn()``: the paper's
        real-world recipe; see :func:`sb3_q2opt.offline.warm_start`. Returns the transitions
        added."""
        return warm_start(self, dataset, gradient_steps, progress_bar=progress_bar)
