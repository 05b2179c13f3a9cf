"""Acting: π(s, τ'') = argmax_a ψ(q(s, a, β(τ''))) by CEM on a critic.

The paper's policy (section "Quantile QT-Opt", and "Risk-Sensitive Policies" for β): the same
selector acts in the env (on the online critic θ) and picks the target's action (on θ̄2, see
:class:`~sb3_q2opt.bellman.BellmanUpdater`). A critic here is any object with

- ``embed_state(obs) -> Tensor (B, ...)``: the action-independent part, run once per state;
- ``quantiles(state_emb, actions (B, S, A), taus (B, K) | None) -> Tensor (B, S, K)``: raw
  outputs (see :mod:`sb3_q2opt.variants`),

e.g. :class:`sb3_q2opt.policies.QuantileCritic`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch as th

from sb3_q2opt.cem import CEM
from sb3_q2opt.variants import Variant, check_tau_sampling, get_variant

__all__ = [
    "Critic",
    "CEMConfig",
    "CEMActionSelector",
    "SEEDINGS",
    "ACTING_CRITICS",
    "observation_seed",
]

#: Ways ``predict(deterministic=True)`` seeds its generator (:class:`CEMConfig`).
SEEDINGS = ("observation", "fixed")

#: The networks the policy can act with (:class:`CEMConfig`): θ, or its Polyak average θ̄1.
ACTING_CRITICS = ("online", "average")


def observation_seed(obs: th.Tensor | Mapping[str, th.Tensor], seed: int) -> int:
    """A 63-bit seed from ``seed`` and the bytes of a batch of observations (Dict keys sorted).

    :param obs: a tensor, or a mapping of tensors
    :param seed: the policy's seed
    """
    digest = hashlib.blake2b(int(seed).to_bytes(8, "little", signed=True), digest_size=8)
    parts = [obs[k] for k in sorted(obs)] if isinstance(obs, Mapping) else [obs]
    for part in parts:
        digest.update(part.detach().cpu().contiguous().numpy().tobytes())
    return int.from_bytes(digest.digest(), "little") >> 1


class Critic(Protocol):
    """What the action selector and the Bellman updater need from a critic."""

    def embed_state(self, obs: Any) -> th.Tensor: ...

    def quantiles(
        self, state_emb: th.Tensor, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor: ...


@dataclass(frozen=True)
class CEMConfig:
    """How actions are chosen: CEM's budget and Q2F-Opt's policy levels. Held once, by the
    policy; :class:`~sb3_q2opt.Q2Opt` takes the same settings under their ``cem_*`` names.

    :param iterations: CEM iterations (paper: 2)
    :param samples: CEM samples per iteration (paper: 64)
    :param elites: samples the distribution is refit to (QT-Opt: 6)
    :param n_policy_quantiles: K, q2f's levels τ'' per state. Default 8, a CPU choice (the cost of
        CEM grows with B·S·K; the paper does not fix K, IQN acts with 32)
    :param policy_tau_sampling: q2f: "stratified" (one τ'' per stratum [k/K, (k+1)/K): each still
        U[0, 1], an unbiased ψ with far less variance) or "uniform" (K independent draws, the
        paper's literal τ'' ~ U[0, 1]); with few independent levels the argmax is biased
        towards low-variance actions (docs/algorithm.md)
    :param deterministic_seeding: how ``predict(deterministic=True)`` seeds CEM and τ'':
        "observation" (default: from the policy's seed and the bytes of the observations, so the
        same state always gets the same action and different states get different first
        candidates) or "fixed" (the policy's seed alone: every call starts from the same
        candidates; models saved before this setting existed act this way)
    :param acting_critic: the network CEM maximises when the policy acts (``predict``, the
        ε-greedy steps of training, a distributed collector): "average" (default: θ̄1, the
        Polyak average of θ that the Bellman targets use, steadier from one gradient step to the
        next; it grasped more unseen objects with the same weights, docs/results.md 1f) or
        "online" (θ, the one trained every gradient step; the paper's agents pull θ from the
        parameter server). Models saved before this setting existed act with θ
    """

    iterations: int = 2
    samples: int = 64
    elites: int = 6
    n_policy_quantiles: int = 8
    policy_tau_sampling: str = "stratified"
    deterministic_seeding: str = "observation"
    acting_critic: str = "average"

    def __post_init__(self) -> None:
        check_tau_sampling(self.policy_tau_sampling)
        if self.deterministic_seeding not in SEEDINGS:
            raise ValueError(
                f"unknown deterministic_seeding {self.deterministic_seeding!r}; expected one of "
                f"{SEEDINGS}"
            )
        if self.acting_critic not in ACTING_CRITICS:
            raise ValueError(
                f"unknown acting_critic {self.acting_critic!r}; expected one of {ACTING_CRITICS}"
            )
        k = self.n_policy_quantiles
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"n_policy_quantiles must be an int >= 1, got {k!r}")

    #: the ``Q2Opt`` / policy keyword of each field
    KEYWORDS = {
        "cem_iterations": "iterations",
        "cem_samples": "samples",
        "cem_elites": "elites",
        "n_policy_quantiles": "n_policy_quantiles",
        "policy_tau_sampling": "policy_tau_sampling",
        "deterministic_seeding": "deterministic_seeding",
        "acting_critic": "acting_critic",
    }

    @classmethod
    def from_keywords(cls, settings: Mapping[str, Any]) -> CEMConfig:
        """Build from the keyword names (``cem_iterations=...``, ...); others are ignored."""
        return cls(**{f: settings[k] for k, f in cls.KEYWORDS.items() if k in settings})

    def keywords(self) -> dict[str, Any]:
        """The settings under their keyword names."""
        values = asdict(self)
        return {k: values[f] for k, f in self.KEYWORDS.items()}

    def cem(self, action_dim: int, binary_dims: Sequence[int] = ()) -> CEM:
        """A :class:`~sb3_q2opt.cem.CEM` with this budget (it validates the counts)."""
        return CEM(
            action_dim,
            binary_dims,
            iterations=self.iterations,
            samples=self.samples,
            elites=self.elites,
        )


class CEMActionSelector:
    """
    π_θ(s, τ) = argmax_a ψ(q_θ(s, a, β(τ))) by CEM, batched over states.

    ψ is the variant's score (:meth:`sb3_q2opt.variants.Variant.psi`): the sigmoid of QT-Opt's
    logit, the (risk-weighted) mean of Q2R-Opt's quantiles, or the mean of Q2F-Opt's quantiles at
    K levels β(τ'') drawn per state and shared by all CEM samples of that state.

    :param variant: "qtopt", "q2r", "q2f" or a :class:`~sb3_q2opt.variants.Variant`
    :param cem: a :class:`sb3_q2opt.cem.CEM`
    :param n_policy_quantiles: K for q2f
    :param distortion: β for q2f (None: neutral)
    :param weights: (N,) ψ weights for q2r (None: the mean)
    :param tau_sampling: q2f: "stratified" (one τ'' per stratum) or "uniform" (K independent)
    """

    def __init__(
        self,
        variant: str | Variant,
        cem: CEM,
        n_policy_quantiles: int = 32,
        distortion: Any = None,
        weights: th.Tensor | None = None,
        tau_sampling: str = "stratified",
    ) -> None:
        self.variant = get_variant(variant)
        self.cem = cem
        self.n_policy_quantiles = int(n_policy_quantiles)
        self.distortion = distortion
        self.weights = weights
        self.tau_sampling = check_tau_sampling(tau_sampling)

    @classmethod
    def from_settings(
        cls,
        variant: str | Variant,
        action_dim: int,
        binary_dims: Sequence[int] = (),
        config: CEMConfig | None = None,
        n_quantiles: int = 100,
        risk: Any = None,
    ) -> CEMActionSelector:
        """
        Build the CEM and resolve ``risk`` (see :class:`sb3_q2opt.Q2Opt`).

        :param variant: "qtopt", "q2r", "q2f" or a variant object
        :param action_dim: A
        :param binary_dims: Bernoulli dimensions
        :param config: CEM budget and policy levels (default: :class:`CEMConfig`'s defaults)
        :param n_quantiles: N of q2r (length of the weights)
        :param risk: spec, callable, or (q2r) weights
        """
        variant = get_variant(variant)
        config = CEMConfig() if config is None else config
        beta, weights = variant.resolve_risk(risk, n_quantiles)
        return cls(
            variant,
            config.cem(action_dim, binary_dims),
            config.n_policy_quantiles,
            distortion=beta,
            weights=weights,
            tau_sampling=config.policy_tau_sampling,
        )

    def policy_taus(
        self, batch_size: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """β(τ'') with τ'' ~ U[0, 1], shape (B, K), for q2f; None for the other variants."""
        k, sampling = self.n_policy_quantiles, self.tau_sampling
        return self.variant.policy_taus(batch_size, k, sampling, self.distortion, device, generator)

    def psi(self, raw: th.Tensor) -> th.Tensor:
        """Score ψ of raw critic outputs (..., K) -> (...)."""
        return self.variant.psi(raw, self.weights)

    def scorer(
        self, critic: Critic, state_emb: th.Tensor, generator: th.Generator | None = None
    ) -> Callable[[th.Tensor], th.Tensor]:
        """
        The score CEM maximises, with this batch's levels β(τ'') drawn once from ``generator``:
        scaled actions (B, S, A) -> ψ(q(s, a, β(τ''))) (B, S).

        :param critic: critic to score with
        :param state_emb: its ``embed_state`` of the batch, (B, ...)
        :param generator: random source for τ'' (None: torch's global RNG)
        """
        taus = self.policy_taus(state_emb.shape[0], state_emb.device, generator)

        def score(actions: th.Tensor) -> th.Tensor:
            return self.psi(critic.quantiles(state_emb, actions, taus))

        return score

    @th.no_grad()
    def select(
        self, critic: Critic, state_emb: th.Tensor, generator: th.Generator | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        :param critic: critic whose ψ is maximised
        :param state_emb: its ``embed_state`` of the batch, (B, ...)
        :param generator: random source for τ'' and CEM (None: torch's global RNG)
        :return: best scaled actions (B, A) and their scores ψ (B,)
        """
        score = self.scorer(critic, state_emb, generator)
        return self.cem.optimize(score, state_emb.shape[0], state_emb.device, generator=generator)
