"""Critics and the CEM policy of QT-Opt, Q2R-Opt and Q2F-Opt (Bodnar et al., "Model Architecture").

The layout follows SB3's DQN / contrib TQC: a critic network (:class:`QuantileCritic`) sits on a
features extractor (:mod:`sb3_q2opt.torch_layers`); the policy (:class:`Q2OptPolicy`) builds the
online critic, the two delayed target critics θ̄1, θ̄2 and the optimizer in ``_build`` and acts by
CEM (:class:`~sb3_q2opt.selector.CEMActionSelector`) in ``_predict``.

The image trunk runs once per state (:meth:`QuantileCritic.embed_state`); only the
action-dependent part (:meth:`QuantileCritic.quantiles`) runs for each CEM sample, as in QT-Opt,
where the action is merged into the convolutional features.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_q2opt.ensemble import CriticEnsemble
from sb3_q2opt.selector import CEMActionSelector, CEMConfig, observation_seed
from sb3_q2opt.torch_layers import (  # noqa: F401  (old import paths: sb3_q2opt.policies.X)
    LARGE_IMAGE_SIZE,
    AutoCNN,
    BoxScaler,
    CosineEmbedding,
    Q2OptCombinedExtractor,
    QTOptCNN,
    image_trunk_class,
    mlp,
)
from sb3_q2opt.variants import get_variant

__all__ = ["QuantileCritic", "Q2OptPolicy", "CnnPolicy", "MlpPolicy", "MultiInputPolicy"]


class QuantileCritic(BaseModel):
    """
    State-action critic of one of the three variants, on a features extractor.

    Architecture (per state ``s`` and action ``a``, ``d = hidden_dim``)::

        z(s)       = Linear(features(s))                     # once per state (embed_state)
        x(s, a)    = ReLU(z(s) + Linear(a))                   # action merged into the features
                   # action_merge="film": ReLU(z(s) ⊙ (1 + Γ φ(a)) + B φ(a)), see below
        h(s, a)    = FC(x)                                    # net_arch[:-1], per CEM sample
        qtopt:  logit  = Linear_1(FC_last(h))                 # sigmoid(logit) = Q in [0, 1]
        q2r:    q_1..N = Linear_N(FC_last(h))                 # N fixed quantile midpoints
        q2f:    q(τ_k) = Linear_1(FC_last(h ⊙ φ(τ_k)))        # IQN: Hadamard with cos-embedding

    Each FC layer is Linear → LayerNorm (``norm="layer"``) → activation; ``net_arch`` gives their
    widths (default (64, 64); the last one is ``FC_last``). All three variants have the same depth;
    in Q2F-Opt only the last layer runs per (sample, τ) pair, which keeps CEM cheap. Q2F-Opt's
    paper network puts LayerNorm in the final layers (in place of QT-Opt's BatchNorm); this
    implementation uses LayerNorm for all three variants (BatchNorm's batch statistics would
    differ between a training batch and a CEM population).

    :param observation_space: observation space
    :param action_space: Box action space (actions are seen in the scaled [−1, 1] space)
    :param features_extractor: the trunk (not shared with other critics)
    :param features_dim: its output size
    :param variant: "qtopt", "q2r" or "q2f"
    :param n_quantiles: N for q2r (number of outputs); ignored otherwise
    :param hidden_dim: d, size of the merged state-action features
    :param net_arch: widths of the fully connected layers after the merge
    :param n_cos: cosine basis size n of the τ embedding (q2f)
    :param norm: "layer" or "none"
    :param activation_fn: activation
    :param normalize_images: divide uint8 images by 255
    :param action_merge: "add" (default: the action's linear embedding added to z(s)) or "film":
        the action's Fourier features φ(a) = [a, sin(2^k π a), cos(2^k π a)], k < 3, scale and
        shift z(s) (FiLM, Perez et al. 2018). An additive merge makes ψ nearly a plane in the
        action over a few centimetres (``benchmarks/close_map.py``: R² 0.7–0.8 of a plane fit
        over a ±2 cm grid of closes, against 0.1–0.3 for the true outcomes); a product lets the
        image decide *where* in the action space ψ peaks.
    """

    #: Fourier frequencies 2^k π of ``action_merge="film"``
    FILM_OCTAVES = 3

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        variant: str = "q2f",
        n_quantiles: int = 32,
        hidden_dim: int = 64,
        net_arch: Sequence[int] = (64, 64),
        n_cos: int = 64,
        norm: str = "layer",
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        action_merge: str = "add",
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        if norm not in ("layer", "none"):
            raise ValueError(f"unknown norm {norm!r}; expected 'layer' or 'none'")
        if action_merge not in ("add", "film"):
            raise ValueError(f"unknown action_merge {action_merge!r}; expected 'add' or 'film'")
        if not net_arch:
            raise ValueError("net_arch needs at least one layer")
        self._variant = get_variant(variant)
        self.features_dim = features_dim
        self.net_args = dict(
            variant=self._variant.name,
            n_quantiles=int(n_quantiles),
            hidden_dim=hidden_dim,
            net_arch=list(net_arch),
            n_cos=n_cos,
            norm=norm,
            activation_fn=activation_fn,
        )
        if action_merge != "add":  # so that models saved before the option load unchanged
            self.net_args["action_merge"] = action_merge
        arch = self.net_args["net_arch"]
        action_dim = int(np.prod(action_space.shape))
        self.state_proj = nn.Linear(features_dim, hidden_dim)
        if action_merge == "film":
            octaves = th.pi * 2.0 ** th.arange(self.FILM_OCTAVES, dtype=th.float32)
            self.register_buffer("film_freqs", octaves, persistent=False)
            n_features = action_dim * (1 + 2 * self.FILM_OCTAVES)
            self.action_proj = nn.Linear(n_features, hidden_dim)  # B φ(a)
            self.action_scale = nn.Linear(n_features, hidden_dim)  # Γ φ(a)
        else:
            self.action_proj = nn.Linear(action_dim, hidden_dim)
        self.mlp = mlp(hidden_dim, arch[:-1], norm, activation_fn)
        dim = arch[-2] if len(arch) > 1 else hidden_dim
        self.tau_embedding = CosineEmbedding(dim, n_cos) if self._variant.takes_taus else None
        self.last = mlp(dim, arch[-1:], norm, activation_fn)
        self.out = nn.Linear(arch[-1], self._variant.head_size(int(n_quantiles)))

    @property
    def variant(self) -> str:
        """The variant's name."""
        return self._variant.name

    @property
    def n_quantiles(self) -> int:
        """N of the variant (the head size of q2r)."""
        return self.net_args["n_quantiles"]

    def embed_state(self, obs: PyTorchObs) -> th.Tensor:
        """
        The action-independent part, run once per state: z(s), shape (B, hidden_dim).

        :param obs: a batch of (unpreprocessed) observations
        """
        return self.state_proj(self.extract_features(obs, self.features_extractor))

    def quantiles(
        self, state_emb: th.Tensor, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor:
        """
        The action-dependent part, for S actions per state at once.

        :param state_emb: (B, hidden_dim) from :meth:`embed_state`
        :param actions: (B, S, A) scaled actions in [−1, 1]
        :param taus: (B, K) quantile levels (q2f only; the same K levels for every action of
            a state); ignored by qtopt and q2r
        :return: raw outputs (B, S, K): qtopt K = 1 logits, q2r K = N quantiles at the fixed
            midpoints, q2f K quantiles at ``taus``
        """
        z = state_emb.unsqueeze(1)
        if self.net_args.get("action_merge") == "film":
            angles = actions.unsqueeze(-1) * self.film_freqs  # (B, S, A, octaves)
            phi = th.cat([actions, th.sin(angles).flatten(2), th.cos(angles).flatten(2)], dim=-1)
            x = th.relu(z * (1.0 + self.action_scale(phi)) + self.action_proj(phi))
        else:
            x = th.relu(z + self.action_proj(actions))  # (B, S, d)
        x = self.mlp(x)  # (B, S, d')
        if self._variant.takes_taus:
            if taus is None or taus.dim() != 2 or taus.shape[0] != state_emb.shape[0]:
                shape = None if taus is None else tuple(taus.shape)
                raise ValueError(
                    f"q2f needs taus of shape (B, K) with B = {len(state_emb)}: {shape}"
                )
            phi = self.tau_embedding(taus)  # (B, K, d')
            x = x.unsqueeze(2) * phi.unsqueeze(1)  # Hadamard product, (B, S, K, d')
            return self.out(self.last(x)).squeeze(-1)  # (B, S, K)
        return self.out(self.last(x))  # (B, S, 1) or (B, S, N)

    def forward(
        self, obs: PyTorchObs, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor:
        """
        :param obs: a batch of observations
        :param actions: (B, A) scaled actions
        :param taus: (B, K) for q2f
        :return: raw outputs (B, K), see :meth:`quantiles`
        """
        return self.quantiles(self.embed_state(obs), actions.unsqueeze(1), taus).squeeze(1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                features_extractor=self.features_extractor,
                features_dim=self.features_dim,
                **self.net_args,
            )
        )
        return data


class Q2OptPolicy(BasePolicy):
    """
    Actor-free policy of QT-Opt / Q2R-Opt / Q2F-Opt: an online critic θ, two delayed target
    critics θ̄1 and θ̄2 (updated by :class:`sb3_q2opt.Q2Opt`), and CEM over the critic's score
    π(s) = argmax_a ψ(q(s, a, β(τ))) for acting.

    ``deterministic=True`` re-seeds a private generator with ``cem_seed`` on every call, so the
    same observation always gives the same action; ``deterministic=False`` samples CEM and τ from
    torch's global RNG (seeded by SB3's ``seed``). Actions are optimised in the scaled [−1, 1]
    space and unscaled to the Box bounds by ``predict`` (``squash_output=True``).

    Settings are held once: the critic's in :attr:`net_args`, acting's in :attr:`cem_config`.

    :param observation_space: observation space
    :param action_space: bounded Box action space
    :param lr_schedule: learning-rate schedule
    :param variant: "qtopt", "q2r" or "q2f"
    :param n_quantiles: q2r: N fixed midpoints (default 100); q2f: N sampled τ for the online
        quantiles in training (default 32); qtopt: 1
    :param risk: distortion spec β for q2f (``sb3_q2opt.risk.distortion``); for q2r a spec that
        becomes quantile weights (``sb3_q2opt.risk.quantile_weights``) or a sequence of N weights
    :param binary_action_dims: action dimensions that CEM treats as Bernoulli (±1)
    :param cem: a :class:`~sb3_q2opt.selector.CEMConfig` (CEM budget, q2f's policy levels)
    :param cem_seed: seed of the deterministic CEM generator
    :param hidden_dim: d of :class:`QuantileCritic`
    :param net_arch: widths of the critic's final fully connected layers (default (64, 64))
    :param n_cos: n of the cosine τ embedding
    :param action_merge: how the critic merges the action: "add" or "film" (:class:`QuantileCritic`)
    :param n_critics: K critics (each with θ̄1, θ̄2) acting on the mean of their ψ
        (:mod:`sb3_q2opt.ensemble`); 1: the paper's single critic
    :param norm: "layer" or "none"
    :param activation_fn: activation
    :param features_extractor_class: trunk class (default: by policy and image size, see
        :class:`AutoCNN`, :class:`Q2OptCombinedExtractor`)
    :param features_extractor_kwargs: its kwargs
    :param normalize_images: divide images by 255
    :param optimizer_class: optimizer (paper: Adam)
    :param optimizer_kwargs: its kwargs, without the learning rate
    :param cem_keywords: the fields of ``cem`` under their ``Q2Opt`` names (``cem_iterations``,
        ``cem_samples``, ``cem_elites``, ``n_policy_quantiles``, ``policy_tau_sampling``); they
        override ``cem``
    """

    critic: QuantileCritic | CriticEnsemble
    critic_target1: QuantileCritic | CriticEnsemble
    critic_target2: QuantileCritic | CriticEnsemble
    default_features_extractor_class: type[BaseFeaturesExtractor] = AutoCNN

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        variant: str = "q2f",
        n_quantiles: int | None = None,
        risk: Any = None,
        binary_action_dims: Sequence[int] = (),
        cem: CEMConfig | None = None,
        cem_seed: int = 0,
        hidden_dim: int = 64,
        net_arch: Sequence[int] | None = None,
        n_cos: int = 64,
        norm: str = "layer",
        activation_fn: type[nn.Module] = nn.ReLU,
        action_merge: str = "add",
        n_critics: int = 1,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **cem_keywords: Any,
    ) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"Q2Opt needs a Box action space, got {action_space}")
        unknown = set(cem_keywords) - set(CEMConfig.KEYWORDS)
        if unknown:
            raise TypeError(f"Q2OptPolicy got unexpected keyword arguments {sorted(unknown)}")
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class=features_extractor_class
            or self.default_features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,
        )
        kind = get_variant(variant)
        self.net_args: dict[str, Any] = dict(
            variant=kind.name,
            n_quantiles=kind.n_quantiles(n_quantiles),
            hidden_dim=hidden_dim,
            net_arch=[64, 64] if net_arch is None else list(net_arch),
            n_cos=n_cos,
            norm=norm,
            activation_fn=activation_fn,
        )
        if action_merge != "add":  # absent from older models' saved parameters
            self.net_args["action_merge"] = action_merge
        if (
            isinstance(n_critics, bool)
            or not isinstance(n_critics, int | np.integer)
            or n_critics < 1
        ):
            raise ValueError(f"n_critics must be an int >= 1, got {n_critics!r}")
        self.n_critics = int(n_critics)
        self.cem_config = CEMConfig.from_keywords(
            {**(cem or CEMConfig()).keywords(), **cem_keywords}
        )
        self.risk = risk
        self.binary_action_dims = tuple(int(d) for d in binary_action_dims)
        self.cem_seed = int(cem_seed)
        #: the env's ``action_alternatives`` rule, set by ``Q2Opt(action_alternatives=True)``
        #: (not saved: the model asks its env again); None acts by CEM alone
        self.alternatives: Any = None
        self.replaced = 0  # actions the rule replaced
        self.alternatives_unbound = False  # a rule is wanted but no env gave it (warn once)
        self.selector = CEMActionSelector.from_settings(
            kind,
            action_dim=int(np.prod(action_space.shape)),
            binary_dims=self.binary_action_dims,
            config=self.cem_config,
            n_quantiles=self.net_args["n_quantiles"],
            risk=risk,
        )
        self._build(lr_schedule)

    @property
    def variant(self) -> str:
        """The variant's name."""
        return self.net_args["variant"]

    @property
    def n_quantiles(self) -> int:
        """N: q2r's midpoints, q2f's sampled τ in training, 1 for qtopt."""
        return self.net_args["n_quantiles"]

    def make_critic(self) -> QuantileCritic | CriticEnsemble:
        """A fresh critic with its own features extractor; with ``n_critics > 1`` an ensemble of
        that many, each with its own features extractor and initialisation."""
        if self.n_critics > 1:
            return CriticEnsemble([self.make_member() for _ in range(self.n_critics)])
        return self.make_member()

    def make_member(self) -> QuantileCritic:
        """One critic with its own features extractor."""
        features_extractor = self.make_features_extractor()
        return QuantileCritic(
            self.observation_space,
            self.action_space,
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            normalize_images=self.normalize_images,
            **self.net_args,
        ).to(self.device)

    def _build(self, lr_schedule: Schedule) -> None:
        self.critic = self.make_critic()
        # θ̄1 and θ̄2 start as copies of θ; they never get gradients (the algorithm moves them)
        self.critic_target1 = self.make_critic()
        self.critic_target2 = self.make_critic()
        for target in (self.critic_target1, self.critic_target2):
            target.load_state_dict(self.critic.state_dict())
            target.set_training_mode(False)
            target.requires_grad_(False)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def select_actions(
        self, critic: QuantileCritic, obs: PyTorchObs, generator: th.Generator | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        CEM argmax of ψ(q_critic(s, ·, β(τ''))) for a batch of observations.

        :param critic: the online critic or a target critic
        :param obs: preprocessed-or-raw observation batch (as in ``extract_features``)
        :param generator: torch generator for CEM and τ sampling (None: global RNG)
        :return: scaled actions (B, A) and their scores (B,)
        """
        return self.selector.select(critic, critic.embed_state(obs), generator)

    def _deterministic_generator(self, obs: PyTorchObs) -> th.Generator:
        """The generator of ``deterministic=True``: seeded by ``cem_seed`` (and, with
        ``deterministic_seeding="observation"``, by the observations' bytes)."""
        seed = self.cem_seed
        if self.cem_config.deterministic_seeding == "observation":
            seed = observation_seed(obs, seed)
        generator = th.Generator(device=self.device)
        generator.manual_seed(seed)
        return generator

    @property
    def acting_critic(self) -> QuantileCritic:
        """The network the policy acts with: θ, or θ̄1 with ``acting_critic="average"``."""
        return self.critic_target1 if self.cem_config.acting_critic == "average" else self.critic

    def set_acting_critic(self, critic: th.nn.Module) -> None:
        """Put ``critic`` where the policy acts from (:attr:`acting_critic`): θ̄1 with
        ``acting_critic="average"``, else θ. A method, not a property setter: ``nn.Module``
        registers a module assigned to an attribute under that name instead of calling a setter."""
        if self.cem_config.acting_critic == "average":
            self.critic_target1 = critic
        else:
            self.critic = critic

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        generator = self._deterministic_generator(observation) if deterministic else None
        with th.no_grad():
            actions, _ = self.select_actions(self.acting_critic, observation, generator)
        return actions

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` (CEM, in ``_predict``), then the env's ``action_alternatives`` rule
        where :attr:`alternatives` holds one (``Q2Opt(action_alternatives=True)``): an action it
        offers alternatives for becomes the alternative the acting critic scores highest
        (:meth:`score_actions`). :attr:`replaced` counts those actions."""
        actions, state = super().predict(observation, state, episode_start, deterministic)
        rule = self.alternatives
        if rule is None:
            if self.alternatives_unbound:
                self.alternatives_unbound = False
                warnings.warn(
                    "this model acts with its env's action_alternatives but has no env: acting "
                    "by CEM alone until model.set_env(env) or model.bind_alternatives(env)",
                    stacklevel=3,  # the caller of model.predict
                )
            return actions, state
        batch = actions.reshape(-1, actions.shape[-1])
        # SB3's predict returned (A,) for one observation, (n, A) for a batch of n
        if actions.ndim == 1:
            rows = [observation]
        elif isinstance(observation, dict):
            rows = [
                {k: np.asarray(v)[i] for k, v in observation.items()} for i in range(len(batch))
            ]
        else:
            rows = list(np.asarray(observation))
        for i, obs in enumerate(rows):
            options = rule(obs, batch[i].copy())
            if options is None:
                continue
            options = np.asarray(options, dtype=np.float32)
            if options.ndim != 2 or options.shape[1] != batch.shape[-1] or not len(options):
                raise ValueError(
                    f"the env's action_alternatives returned shape {options.shape}; it must "
                    f"return None or (K, {batch.shape[-1]}) actions with K >= 1"
                )
            scores = self.score_actions(obs, options)
            batch[i] = options[int(np.argmax(scores))]
            self.replaced += 1
        return batch.reshape(actions.shape), state

    def canonical(self, scaled: np.ndarray) -> np.ndarray:
        """Scaled actions as CEM encodes them: clipped to [−1, 1], binary dimensions exactly ±1
        (on when above 0, the middle of their bounds)."""
        scaled = np.clip(np.asarray(scaled, dtype=np.float32), -1.0, 1.0)
        for d in self.binary_action_dims:
            scaled[..., d] = np.where(scaled[..., d] > 0, 1.0, -1.0)
        return scaled

    def score_actions(self, observation: Any, actions: Any) -> np.ndarray:
        """
        The acting critic's score ψ(q(s, a, β(τ''))) of given actions (θ, or θ̄1 with
        ``acting_critic="average"``): the quantity CEM maximises, for looking into a policy's
        choices ("how much better than terminating now does it think this move is?"). q2f scores
        with the levels τ'' of ``predict(deterministic=True)``, so the action that call returns
        gets the score CEM found for it. Binary dimensions count as on when above the middle of
        their bounds (the env's ``> 0`` for [−1, 1]).

        :param observation: one observation or a batch of B, as for ``predict``
        :param actions: actions in the env's action space: (A,) one for every state, (S, A)
            the same S for every state, or (B, S, A) per state
        :return: scores, (S,) for one observation, else (B, S) (a single (A,) action gives
            (B, 1) / (1,))
        :raises ValueError: actions whose last axis is not the action size, or whose batch
            axis does not match the observations', or non-finite actions
        """
        self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        arr = np.asarray(actions, dtype=np.float32)
        action_dim = int(np.prod(self.action_space.shape))
        if arr.ndim == 0 or arr.shape[-1] != action_dim or arr.ndim > 3:
            raise ValueError(
                f"score_actions: actions must have shape (A,), (S, A) or (B, S, A) with "
                f"A = {action_dim}, got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError("score_actions: actions must be finite")
        critic = self.acting_critic
        with th.no_grad():
            emb = critic.embed_state(obs_tensor)
            batch = emb.shape[0]
            if arr.ndim < 3:
                arr = arr.reshape(1, -1, action_dim).repeat(batch, axis=0)
            elif arr.shape[0] != batch:
                raise ValueError(
                    f"score_actions: {arr.shape[0]} action sets for {batch} observations"
                )
            scaled = th.as_tensor(self.canonical(self.scale_action(arr)), device=emb.device)
            generator = self._deterministic_generator(obs_tensor)
            score = self.selector.scorer(critic, emb, generator)
            scores = score(scaled).cpu().numpy()
        return scores if vectorized else scores[0]

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def set_training_mode(self, mode: bool) -> None:
        """Only the online critic trains; the targets stay in eval mode."""
        self.critic.set_training_mode(mode)
        self.training = mode

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                **self.net_args,
                risk=self.risk,
                binary_action_dims=self.binary_action_dims,
                cem=self.cem_config,
                cem_seed=self.cem_seed,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        if self.n_critics > 1:  # absent from one-critic models, as before the setting
            data["n_critics"] = self.n_critics
        return data


CnnPolicy = Q2OptPolicy


class MlpPolicy(Q2OptPolicy):
    """:class:`Q2OptPolicy` on flat (Box) observations: ``FlattenExtractor`` by default."""

    default_features_extractor_class = FlattenExtractor


class MultiInputPolicy(Q2OptPolicy):
    """:class:`Q2OptPolicy` on Dict observations: :class:`Q2OptCombinedExtractor` by default."""

    default_features_extractor_class = Q2OptCombinedExtractor
