"""The Bellman updater of QT-Opt / Q2-Opt: CEM action selection and the targets of the paper.

Standalone (no algorithm object, no optimizer), so that separate workers can compute targets
from a batch and the two target networks, as QT-Opt's "Bellman Updater" processes do:

.. math::

    \\hat q(s, a, s', \\tau', \\tau'') = r\\,\\mathbf{1}
        + \\gamma (1 - d)\\, q_{\\bar\\theta_1}(s', \\pi_{\\bar\\theta_2}(s', \\tau''), \\tau'),
    \\qquad \\pi_{\\bar\\theta_2}(s', \\tau'')
        = \\arg\\max_a \\psi(q_{\\bar\\theta_2}(s', a, \\beta(\\tau'')))

(paper, section "Quantile QT-Opt", generalised clipped double Q-learning). θ̄2 picks the action
by CEM, θ̄1 evaluates it. A critic here is any object with

- ``embed_state(obs) -> Tensor (B, ...)``: the action-independent part, run once per state;
- ``quantiles(state_emb, actions (B, S, A), taus (B, K) | None) -> Tensor (B, S, K)``: raw
  outputs (QT-Opt: logits, K = 1; Q2R-Opt: the N fixed midpoints; Q2F-Opt: K quantiles at
  ``taus``),

e.g. :class:`sb3_q2opt.policies.QuantileCritic`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch as th

VARIANTS = ("qtopt", "q2r", "q2f")


class Critic(Protocol):
    """What the Bellman updater and the action selector need from a critic."""

    def embed_state(self, obs: Any) -> th.Tensor: ...

    def quantiles(
        self, state_emb: th.Tensor, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor: ...


def quantile_midpoints(n: int, device: th.device | str = "cpu") -> th.Tensor:
    """Q2R-Opt's fixed levels τ_i = (τ̄_{i−1} + τ̄_i) / 2 with τ̄_i = i / N, i.e. (2i − 1) / (2N).

    :param n: N
    :param device: device
    :return: (N,) float32
    """
    return (2 * th.arange(n, device=device, dtype=th.float32) + 1) / (2 * n)


def _check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
    return variant


TAU_SAMPLINGS = ("stratified", "uniform")


def check_tau_sampling(tau_sampling: Any) -> str:
    """Validate a ``tau_sampling`` setting ("stratified" or "uniform")."""
    if tau_sampling not in TAU_SAMPLINGS:
        raise ValueError(f"unknown tau_sampling {tau_sampling!r}; expected one of {TAU_SAMPLINGS}")
    return str(tau_sampling)


def _resolve_risk(variant: str, risk: Any, n_quantiles: int) -> tuple[Any, th.Tensor | None]:
    """(distortion for q2f or None, ψ weights for q2r or None)."""
    if risk is None:
        return None, None
    if variant == "qtopt":
        raise ValueError(
            "the qtopt variant has a scalar critic and takes no risk; use variant='q2f' "
            f"(distortion) or 'q2r' (quantile weights), got risk={risk!r}"
        )
    from sb3_q2opt import risk as risk_module

    if variant == "q2r":
        if isinstance(risk, (str, risk_module.Distortion)) or callable(risk):
            weights = risk_module.quantile_weights(risk, n_quantiles)
        else:
            try:
                weights = th.as_tensor(np.asarray(risk, dtype=np.float32))
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"risk for q2r must be a distortion spec or {n_quantiles} weights, got {risk!r}"
                ) from exc
            if weights.shape != (n_quantiles,) or not bool(th.isfinite(weights).all()):
                raise ValueError(
                    f"risk weights for q2r must be {n_quantiles} finite numbers, got shape "
                    f"{tuple(weights.shape)}"
                )
        return None, weights.float()
    beta = risk_module.distortion(risk)
    return (None if beta.is_neutral else beta), None


class CEMActionSelector:
    """
    π_θ(s, τ) = argmax_a ψ(q_θ(s, a, β(τ))) by CEM, batched over states (paper, eq. for π in
    "Quantile QT-Opt" and "Risk-Sensitive Policies").

    - qtopt: ψ(q) = sigmoid(logit) (QT-Opt's Q in [0, 1]).
    - q2r: ψ(q) = (1/N) Σ_i w_i q_i over the fixed midpoints, w = 1 (neutral) or risk weights.
    - q2f: K levels τ'' ~ U[0, 1] per state (shared by all CEM samples of that state), distorted
      by β, ψ = mean over them. ``tau_sampling="stratified"`` (default) draws one level in each of
      the K strata [k/K, (k+1)/K): each level is still U[0, 1]-distributed and ψ stays an unbiased
      estimate of the (distorted) mean, but its variance is far lower than with K independent
      levels (``"uniform"``, the paper's literal τ'' ~ U[0, 1]; see docs/algorithm.md for why that
      matters for the argmax).

    :param variant: "qtopt", "q2r" or "q2f"
    :param cem: a :class:`sb3_q2opt.cem.CEM`
    :param n_policy_quantiles: K for q2f
    :param distortion: β for q2f (None: neutral)
    :param weights: (N,) ψ weights for q2r (None: the mean)
    :param tau_sampling: q2f: "stratified" (one τ'' per stratum) or "uniform" (K independent)
    """

    def __init__(
        self,
        variant: str,
        cem: Any,
        n_policy_quantiles: int = 32,
        distortion: Any = None,
        weights: th.Tensor | None = None,
        tau_sampling: str = "stratified",
    ) -> None:
        self.variant = _check_variant(variant)
        self.cem = cem
        self.n_policy_quantiles = int(n_policy_quantiles)
        self.distortion = distortion
        self.weights = weights
        self.tau_sampling = check_tau_sampling(tau_sampling)

    @classmethod
    def from_settings(
        cls,
        variant: str,
        action_dim: int,
        binary_dims: Sequence[int] = (),
        iterations: int = 2,
        samples: int = 64,
        elites: int = 6,
        n_quantiles: int = 100,
        n_policy_quantiles: int = 32,
        risk: Any = None,
        tau_sampling: str = "stratified",
    ) -> CEMActionSelector:
        """
        Build the CEM and resolve ``risk`` (see :class:`sb3_q2opt.Q2Opt`).

        :param variant: "qtopt", "q2r" or "q2f"
        :param action_dim: A
        :param binary_dims: Bernoulli dimensions
        :param iterations: CEM iterations
        :param samples: CEM samples per iteration
        :param elites: CEM elites
        :param n_quantiles: N of q2r (length of the weights)
        :param n_policy_quantiles: K of q2f
        :param risk: spec, callable, or (q2r) weights
        :param tau_sampling: q2f: "stratified" or "uniform" τ''
        """
        from sb3_q2opt.cem import CEM

        _check_variant(variant)
        beta, weights = _resolve_risk(variant, risk, n_quantiles)
        cem = CEM(action_dim, binary_dims, iterations=iterations, samples=samples, elites=elites)
        return cls(
            variant,
            cem,
            n_policy_quantiles,
            distortion=beta,
            weights=weights,
            tau_sampling=tau_sampling,
        )

    def policy_taus(
        self, batch_size: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """β(τ'') with τ'' ~ U[0, 1], shape (B, K), for q2f; None for the other variants.

        Stratified: τ''_k = (k + u_k) / K with u_k ~ U[0, 1], k = 0 … K − 1, per state.
        """
        if self.variant != "q2f":
            return None
        k = self.n_policy_quantiles
        taus = th.rand(batch_size, k, device=device, generator=generator)
        if self.tau_sampling == "stratified":
            taus = (th.arange(k, device=device, dtype=taus.dtype) + taus) / k
        if self.distortion is not None:
            taus = self.distortion(taus, generator=generator)
        return taus

    def psi(self, raw: th.Tensor) -> th.Tensor:
        """Score ψ of raw critic outputs (..., K) -> (...)."""
        if self.variant == "qtopt":
            return th.sigmoid(raw[..., 0])
        if self.variant == "q2r" and self.weights is not None:
            return (raw * self.weights.to(raw.device)).mean(dim=-1)
        return raw.mean(dim=-1)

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


class BellmanUpdater:
    """
    Bellman targets of QT-Opt, Q2R-Opt and Q2F-Opt from a batch and the two target networks.

    ``targets`` computes, under ``torch.no_grad``:

    1. a* = π_θ̄2(s', β(τ'')) by CEM on θ̄2 (the risk-distorted argmax, paper's π);
    2. v = q_θ̄1(s', a*, τ'): τ' are the N' = ``n_target_quantiles`` levels ~ U[0, 1] (q2f), the
       N fixed midpoints (q2r), or the sigmoid of θ̄1's logit (qtopt);
    3. q̂ = r·1 + γ (1 − done) v; for qtopt clipped to [0, 1] as in QT-Opt (its sigmoid critic
       assumes returns in [0, 1]).

    :param gamma: discount γ (paper: 0.9)
    :param cem: a :class:`sb3_q2opt.cem.CEM`
    :param variant: "qtopt", "q2r" or "q2f"
    :param n_target_quantiles: N' of q2f (paper: 32)
    :param n_policy_quantiles: K of q2f's τ'' (paper: 32)
    :param risk: as for :class:`sb3_q2opt.Q2Opt` (q2f distortion / q2r weights)
    :param n_quantiles: N of q2r (paper: 100)
    :param selector: a ready :class:`CEMActionSelector` (overrides cem, risk, n_policy_quantiles,
        tau_sampling)
    :param tau_sampling: q2f: "stratified" (default) or "uniform" τ'' (:class:`CEMActionSelector`)
    """

    def __init__(
        self,
        gamma: float = 0.9,
        cem: Any = None,
        variant: str = "q2f",
        n_target_quantiles: int = 32,
        n_policy_quantiles: int = 32,
        risk: Any = None,
        n_quantiles: int = 100,
        selector: CEMActionSelector | None = None,
        tau_sampling: str = "stratified",
    ) -> None:
        self.variant = _check_variant(variant)
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if n_target_quantiles < 1:
            raise ValueError(f"n_target_quantiles must be >= 1, got {n_target_quantiles}")
        self.gamma = float(gamma)
        self.n_target_quantiles = int(n_target_quantiles)
        self.n_quantiles = int(n_quantiles)
        if selector is None:
            if cem is None:
                raise ValueError("BellmanUpdater needs a CEM (cem=...) or a selector")
            beta, weights = _resolve_risk(variant, risk, n_quantiles)
            selector = CEMActionSelector(
                variant, cem, n_policy_quantiles, beta, weights, tau_sampling=tau_sampling
            )
        elif selector.variant != variant:
            raise ValueError(f"selector variant {selector.variant!r} != {variant!r}")
        self.selector = selector
        self.last_cem_scores: th.Tensor | None = None

    def target_taus(
        self, batch_size: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """τ' for θ̄1's evaluation: (B, N') ~ U[0, 1] for q2f, None otherwise (fixed/scalar)."""
        if self.variant != "q2f":
            return None
        return th.rand(batch_size, self.n_target_quantiles, device=device, generator=generator)

    @th.no_grad()
    def targets(
        self,
        rewards: th.Tensor,
        dones: th.Tensor,
        next_obs: Any,
        target1: Critic,
        target2: Critic,
        generator: th.Generator | None = None,
        gamma: th.Tensor | float | None = None,
    ) -> th.Tensor:
        """
        :param rewards: (B,) or (B, 1)
        :param dones: (B,) or (B, 1), 1.0 where s' is terminal (its value is masked out)
        :param next_obs: batch of next observations s'
        :param target1: θ̄1, evaluates the chosen action
        :param target2: θ̄2, chooses the action by CEM
        :param generator: random source for τ', τ'' and CEM (None: torch's global RNG)
        :param gamma: per-sample discounts (B,)/(B, 1) overriding γ (e.g. n-step buffers)
        :return: targets q̂ (B, N'): N' = 1 (qtopt), N (q2r), n_target_quantiles (q2f)
        """
        rewards = rewards.reshape(-1, 1).float()
        dones = dones.reshape(-1, 1).float()
        batch = rewards.shape[0]
        discount = self.gamma if gamma is None else th.as_tensor(gamma).reshape(-1, 1)
        # π_θ̄2(s', β(τ'')): CEM on the second target network (trunk once per state)
        emb2 = target2.embed_state(next_obs)
        actions, scores = self.selector.select(target2, emb2, generator)
        self.last_cem_scores = scores
        # v = q_θ̄1(s', a*, τ'): the first target network evaluates that action
        emb1 = target1.embed_state(next_obs)
        taus = self.target_taus(batch, emb1.device, generator)
        raw = target1.quantiles(emb1, actions.unsqueeze(1), taus).squeeze(1)  # (B, N')
        if self.variant == "qtopt":
            value = th.sigmoid(raw)
        else:
            value = raw
        # q̂ = r·1 + γ(1 − done)·v
        target = rewards + discount * (1.0 - dones) * value
        if self.variant == "qtopt":
            target = target.clamp(0.0, 1.0)
        return target
