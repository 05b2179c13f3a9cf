"""Q2Opt: QT-Opt, Q2R-Opt and Q2F-Opt (Bodnar et al.) on Stable-Baselines3's OffPolicyAlgorithm."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv

from sb3_q2opt.bellman import VARIANTS, BellmanUpdater, check_tau_sampling, quantile_midpoints
from sb3_q2opt.losses import qtopt_cross_entropy, quantile_huber_loss
from sb3_q2opt.policies import (
    DEFAULT_N_QUANTILES,
    CnnPolicy,
    MlpPolicy,
    MultiInputPolicy,
    Q2OptPolicy,
)

SelfQ2Opt = TypeVar("SelfQ2Opt", bound="Q2Opt")

EXPLORATION_POLICIES = ("scripted", "random")


def _binary_dims_of(env: GymEnv) -> tuple[int, ...]:
    """``binary_action_dims`` of the (first) unwrapped env; () when it has none."""
    try:
        if isinstance(env, VecEnv):
            dims = env.get_attr("binary_action_dims", indices=[0])[0]
        else:
            dims = env.get_wrapper_attr("binary_action_dims")
    except AttributeError:
        return ()
    return tuple(int(d) for d in dims)


class Q2Opt(OffPolicyAlgorithm):
    """
    Quantile QT-Opt (Bodnar et al., "Quantile QT-Opt for Risk-Aware Vision-Based Robotic
    Grasping") and QT-Opt (Kalashnikov et al. 2018): actor-free Q-learning for continuous
    (and mixed binary) Box actions, acting by CEM on the critic.

    - ``variant="qtopt"``: scalar Q = sigmoid(logit), cross-entropy against the Bellman target
      clipped to [0, 1]. The sigmoid assumes returns in [0, 1] (QT-Opt's grasping MDP); a warning
      is issued once when sampled rewards fall outside [0, 1] (e.g. BinGrasp's −0.01 step penalty:
      negative targets are then clipped to 0).
    - ``variant="q2r"``: N = 100 quantiles at fixed midpoints, Huber quantile loss (κ = 0.002);
      ψ = mean, or a weighted mean for ``risk``.
    - ``variant="q2f"`` (default): IQN-style quantile function, N = N' = 32 sampled τ; acting and
      the target's argmax by ψ(q(s, a, β(τ))) with β = ``risk``.

    Targets (:class:`sb3_q2opt.bellman.BellmanUpdater`):
    q̂ = r·1 + γ(1 − done)·q_θ̄1(s', π_θ̄2(s', τ''), τ'). θ̄1 is a Polyak average of θ, updated
    after every gradient step with ``tau`` (θ̄1 ← τθ + (1 − τ)θ̄1); θ̄2 is a lagged copy of θ̄1,
    set to θ̄1 every ``target_lag`` gradient steps (QT-Opt: θ̄2 lags θ̄1 by thousands of steps).

    Exploration: the first ``exploration_steps`` environment steps act with
    ``exploration_policy`` ("scripted": ``grasp_gym.ScriptedGraspPolicy``, falling back to
    "random" with a warning when the env is no BinGrasp env; "random"; or any object with SB3's
    ``predict``), afterwards ε-greedy around CEM with ``epsilon``.

    Replay: SB3's ReplayBuffer with ``optimize_memory_usage=True`` (each uint8 frame stored once;
    the next observation is the following slot) and ``handle_timeout_termination=False``: every
    done counts as a termination, which is exact for BinGrasp (its 20-step limit ends the episode
    with the lift-and-check). For envs with time-limit truncations pass
    ``optimize_memory_usage=False`` to get SB3's timeout handling. Dict observations use SB3's
    DictReplayBuffer (no memory optimisation there).

    :param policy: "CnnPolicy", "MlpPolicy", "MultiInputPolicy" or a Q2OptPolicy class
    :param env: the environment (or its registered id)
    :param variant: "qtopt", "q2r" or "q2f"
    :param risk: q2f: a distortion spec ("cpw(0.71)", "wang(-0.75)", "cvar(0.4)", "norm(3)",
        "pow(-2)", "neutral") or callable β(τ); q2r: a spec turned into quantile weights, or N
        explicit weights; qtopt: must be None
    :param learning_rate: Adam learning rate (paper: 1e-4)
    :param buffer_size: replay capacity in transitions (about 0.67 MB each at 472×472,
        12 kB at 64×64)
    :param learning_starts: env steps before the first gradient step
    :param batch_size: minibatch size. Default 64 for a CPU; the paper uses 4096 (256 per chip on a
        4×4 TPU)
    :param tau: Polyak coefficient of θ̄1
    :param target_lag: gradient steps between copies θ̄2 ← θ̄1
    :param gamma: discount (paper: 0.9)
    :param train_freq: update every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: gradient steps per update (−1: as many as env steps)
    :param n_quantiles: N: q2r outputs (default 100), q2f online τ samples (default 32)
    :param n_target_quantiles: N' of q2f (default 32)
    :param n_policy_quantiles: K of q2f's τ'' scored by CEM when acting and in the targets'
        argmax. Default 8, a CPU choice: the cost of CEM grows with B·S·K and the paper does not
        fix K (IQN acts with 32); use 32 for IQN's setting
    :param policy_tau_sampling: q2f: how those K levels are drawn. "stratified" (default): one
        level uniformly in each stratum [k/K, (k+1)/K), still U[0, 1] each and an unbiased ψ, with
        far less variance; "uniform": K independent U[0, 1] draws (the paper's literal τ''). With
        few independent levels the argmax is biased towards low-variance actions (docs/algorithm.md)
    :param kappa: Huber threshold κ (paper: 0.002)
    :param cem_iterations: CEM iterations (paper: 2)
    :param cem_samples: CEM samples per iteration (paper: 64)
    :param cem_elites: CEM elites (QT-Opt: 6)
    :param exploration_steps: env steps acting with ``exploration_policy`` (paper: 5000)
    :param exploration_policy: "scripted", "random" or an object with ``predict``
    :param epsilon: ε of the ε-greedy policy after exploration (paper: 0.2)
    :param max_grad_norm: gradient-norm clip (None: no clipping)
    :param replay_buffer_class: replay buffer class (None: ReplayBuffer / DictReplayBuffer)
    :param replay_buffer_kwargs: its kwargs
    :param optimize_memory_usage: None: True for Box observations, False for Dict ones
    :param stats_window_size: episodes averaged in rollout logs
    :param tensorboard_log: tensorboard directory
    :param policy_kwargs: policy kwargs (net_arch, hidden_dim, norm, features_extractor_class, ...)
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
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 64,
        tau: float = 0.005,
        target_lag: int = 1000,
        gamma: float = 0.9,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        n_quantiles: int | None = None,
        n_target_quantiles: int = 32,
        n_policy_quantiles: int = 8,
        policy_tau_sampling: str = "stratified",
        kappa: float = 0.002,
        cem_iterations: int = 2,
        cem_samples: int = 64,
        cem_elites: int = 6,
        exploration_steps: int = 5000,
        exploration_policy: Any = "scripted",
        epsilon: float = 0.2,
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
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
        if risk is not None and variant == "qtopt":
            raise ValueError(
                "the qtopt variant has a scalar critic and takes no risk; use variant='q2f' "
                f"(distortion) or 'q2r' (quantile weights), got risk={risk!r}"
            )
        if not (isinstance(exploration_policy, str) or hasattr(exploration_policy, "predict")):
            raise ValueError(
                f"exploration_policy must be one of {EXPLORATION_POLICIES} or an object with "
                f"predict(), got {exploration_policy!r}"
            )
        if isinstance(exploration_policy, str) and exploration_policy not in EXPLORATION_POLICIES:
            raise ValueError(
                f"unknown exploration_policy {exploration_policy!r}; expected one of "
                f"{EXPLORATION_POLICIES} or an object with predict()"
            )
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if not kappa > 0:
            raise ValueError(f"kappa must be > 0, got {kappa}")
        if target_lag < 1 or exploration_steps < 0:
            raise ValueError(
                f"target_lag must be >= 1 and exploration_steps >= 0, got {target_lag} and "
                f"{exploration_steps}"
            )
        if n_target_quantiles < 1 or (n_quantiles is not None and n_quantiles < 1):
            raise ValueError(
                f"n_quantiles and n_target_quantiles must be >= 1, got {n_quantiles} and "
                f"{n_target_quantiles}"
            )
        if env is not None:
            env = maybe_make_env(env, verbose)
            action_space = env.action_space
            if not isinstance(action_space, spaces.Box):
                raise ValueError(f"Q2Opt needs a Box action space, got {action_space}")
            if not (
                np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))
            ):
                raise ValueError(
                    f"Q2Opt needs a bounded Box action space for CEM, got {action_space}"
                )
        if optimize_memory_usage is None:
            optimize_memory_usage = env is not None and not isinstance(
                env.observation_space, spaces.Dict
            )
        replay_buffer_kwargs = dict(replay_buffer_kwargs or {})
        if optimize_memory_usage and replay_buffer_class is None:
            # SB3 cannot combine both; every BinGrasp episode end is a termination anyway
            replay_buffer_kwargs.setdefault("handle_timeout_termination", False)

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
        self.variant = variant
        self.risk = risk
        self.n_quantiles = DEFAULT_N_QUANTILES[variant] if n_quantiles is None else n_quantiles
        self.n_target_quantiles = n_target_quantiles
        self.n_policy_quantiles = n_policy_quantiles
        self.policy_tau_sampling = check_tau_sampling(policy_tau_sampling)
        self.kappa = kappa
        self.cem_iterations = cem_iterations
        self.cem_samples = cem_samples
        self.cem_elites = cem_elites
        self.target_lag = target_lag
        self.exploration_steps = exploration_steps
        if isinstance(exploration_policy, str):
            self.exploration_policy = exploration_policy
            self._custom_exploration = None
        else:
            self.exploration_policy = "custom"
            self._custom_exploration = exploration_policy
        self.epsilon = epsilon
        self.max_grad_norm = max_grad_norm
        self.binary_action_dims = _binary_dims_of(self.env) if self.env is not None else ()
        self._warned_reward_range = False
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up and persistence

    def _setup_model(self) -> None:
        self.policy_kwargs.update(
            dict(
                variant=self.variant,
                n_quantiles=self.n_quantiles,
                n_policy_quantiles=self.n_policy_quantiles,
                policy_tau_sampling=self.policy_tau_sampling,
                risk=self.risk,
                binary_action_dims=self.binary_action_dims,
                cem_iterations=self.cem_iterations,
                cem_samples=self.cem_samples,
                cem_elites=self.cem_elites,
                cem_seed=0 if self.seed is None else int(self.seed),
            )
        )
        super()._setup_model()
        self.bellman = BellmanUpdater(
            gamma=self.gamma,
            variant=self.variant,
            n_target_quantiles=self.n_target_quantiles,
            n_quantiles=self.n_quantiles,
            selector=self.policy.selector,
        )
        self._exploration_impl: Any = None
        self._exploration_state: Any = None
        self._last_cem_scores: np.ndarray | None = None

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "bellman",
            "_exploration_impl",
            "_exploration_state",
            "_custom_exploration",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        # "policy" holds θ, θ̄1 and θ̄2 (critic, critic_target1, critic_target2)
        return ["policy", "policy.optimizer"], []

    # ------------------------------------------------------------------ exploration

    def _resolve_exploration(self) -> Any:
        """The exploration policy object, or None for uniform random actions."""
        if self._exploration_impl is not None:
            return self._exploration_impl
        choice = self.exploration_policy
        impl: Any = None
        if choice == "custom":
            impl = self._custom_exploration
            if impl is None:
                warnings.warn(
                    "the custom exploration policy is not saved with the model; exploring with "
                    "uniform random actions",
                    stacklevel=3,
                )
        elif choice == "scripted":
            try:
                from grasp_gym import ScriptedGraspPolicy

                impl = ScriptedGraspPolicy(self.env, seed=self.seed)
            except (ValueError, ImportError, AttributeError) as exc:
                warnings.warn(
                    f"exploration_policy='scripted' is not available for this env ({exc}); "
                    "exploring with uniform random actions instead",
                    stacklevel=3,
                )
        self._exploration_impl = impl if impl is not None else "random"
        return self._exploration_impl

    def _canonical(self, scaled: np.ndarray) -> np.ndarray:
        """Binary dimensions as exactly −1 / +1 (CEM's encoding), continuous ones clipped."""
        return self.policy.canonical(scaled)

    def _random_scaled(self, n: int) -> np.ndarray:
        action_dim = int(np.prod(self.action_space.shape))
        return self._canonical(np.random.uniform(-1.0, 1.0, size=(n, action_dim)))

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._last_obs is not None
        if self.num_timesteps < self.exploration_steps:
            explorer = self._resolve_exploration()
            if isinstance(explorer, str):
                scaled = self._random_scaled(n_envs)
            else:
                starts = getattr(self, "_last_episode_starts", None)
                if starts is None or self._exploration_state is None:
                    starts = np.ones(n_envs, dtype=bool)
                actions, self._exploration_state = explorer.predict(
                    self._last_obs,
                    state=self._exploration_state,
                    episode_start=starts,
                    deterministic=False,
                )
                actions = np.asarray(actions).reshape(n_envs, -1)
                scaled = self._canonical(self.policy.scale_action(actions))
            self.logger.record("rollout/exploring", 1.0)
        else:
            # ε-greedy around CEM: each env independently takes a uniform random action with
            # probability ε
            actions, _ = self.predict(self._last_obs, deterministic=False)
            scaled = self._canonical(
                self.policy.scale_action(np.asarray(actions).reshape(n_envs, -1))
            )
            explore = np.random.rand(n_envs) < self.epsilon
            if explore.any():
                scaled[explore] = self._random_scaled(int(explore.sum()))
            self.logger.record("rollout/exploring", 0.0)
        self.logger.record("rollout/epsilon", self.current_epsilon)
        return self.policy.unscale_action(scaled), scaled

    @property
    def current_epsilon(self) -> float:
        """1.0 while the exploration policy acts, ``epsilon`` afterwards."""
        return 1.0 if self.num_timesteps < self.exploration_steps else self.epsilon

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # the scripted exploration policy is stateful: the next step starts an episode where done
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    # ------------------------------------------------------------------ training

    def _check_rewards(self, rewards: th.Tensor) -> None:
        if self.variant != "qtopt" or self._warned_reward_range:
            return
        lo, hi = float(rewards.min()), float(rewards.max())
        if lo < 0.0 or hi > 1.0:
            self._warned_reward_range = True
            warnings.warn(
                f"qtopt's sigmoid critic assumes returns in [0, 1], but rewards in "
                f"[{lo:g}, {hi:g}] were sampled; its Bellman targets are clipped to [0, 1]",
                stacklevel=3,
            )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        critic = self.policy.critic
        losses, q_means, q_spreads, target_means, cem_scores = [], [], [], [], []
        for _ in range(gradient_steps):
            # the only access to the data: anything with SB3's sample() can stand in (batch RL)
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            self._check_rewards(data.rewards)
            discounts = getattr(data, "discounts", None)
            # q̂ = r·1 + γ(1 − done)·q_θ̄1(s', π_θ̄2(s', τ''), τ')  (paper, Quantile QT-Opt)
            target = self.bellman.targets(
                data.rewards,
                data.dones,
                data.next_observations,
                self.policy.critic_target1,
                self.policy.critic_target2,
                gamma=discounts,
            )
            batch = target.shape[0]
            state_emb = critic.embed_state(data.observations)
            actions = data.actions.float().unsqueeze(1)  # (B, 1, A), scaled as stored
            if self.variant == "q2f":
                # τ_i ~ U[0, 1], N per sample (paper, Q2F-Opt)
                taus = th.rand(batch, self.n_quantiles, device=self.device)
                current = critic.quantiles(state_emb, actions, taus).squeeze(1)  # (B, N)
                # Σ_i E_j ρ^κ_τi(q̂_j − q_i)  (paper, eq. qh_loss)
                loss = quantile_huber_loss(current, target, taus, kappa=self.kappa)
                values = current
            elif self.variant == "q2r":
                taus = quantile_midpoints(self.n_quantiles, device=self.device)
                current = critic.quantiles(state_emb, actions).squeeze(1)  # (B, N)
                loss = quantile_huber_loss(current, target, taus, kappa=self.kappa)
                values = current
            else:
                logits = critic.quantiles(state_emb, actions).reshape(-1)  # (B,)
                # cross-entropy between sigmoid(Q logit) and the clipped target (QT-Opt)
                loss = qtopt_cross_entropy(logits, target.reshape(-1))
                values = th.sigmoid(logits).unsqueeze(1)
            self.policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(critic.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            self._update_targets()

            losses.append(loss.item())
            with th.no_grad():
                q_means.append(values.mean().item())
                q_spreads.append(
                    (values.max(dim=1).values - values.min(dim=1).values).mean().item()
                )
                target_means.append(target.mean().item())
                if self.bellman.last_cem_scores is not None:
                    cem_scores.append(self.bellman.last_cem_scores.mean().item())

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
        self.logger.record("train/q_mean", float(np.mean(q_means)))
        self.logger.record("train/quantile_spread", float(np.mean(q_spreads)))
        self.logger.record("train/target_mean", float(np.mean(target_means)))
        if cem_scores:
            self.logger.record("train/cem_score", float(np.mean(cem_scores)))

    def _update_targets(self) -> None:
        """θ̄1 ← τθ + (1 − τ)θ̄1 every gradient step; θ̄2 ← θ̄1 every ``target_lag`` steps."""
        self._n_updates += 1
        polyak_update(
            self.policy.critic.parameters(), self.policy.critic_target1.parameters(), self.tau
        )
        if self._n_updates % self.target_lag == 0:
            self.policy.critic_target2.load_state_dict(self.policy.critic_target1.state_dict())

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
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def learn_offline(
        self: SelfQ2Opt,
        dataset: Any,
        gradient_steps: int,
        callback: MaybeCallback = None,
        progress_bar: bool = False,
    ) -> SelfQ2Opt:
        """
        Batch RL from a stored dataset: the same targets and losses, no env step
        (``sb3_q2opt.data.learn_offline``).

        :param dataset: a ``minari.MinariDataset`` or a dataset id
        :param gradient_steps: number of gradient steps
        :param callback: SB3 callback(s), e.g. EvalCallback
        :param progress_bar: show a progress bar
        :return: this model
        """
        from sb3_q2opt.data import learn_offline

        learn_offline(self, dataset, gradient_steps, callback=callback, progress_bar=progress_bar)
        return self
