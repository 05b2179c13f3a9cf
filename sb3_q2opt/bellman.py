"""The Bellman updater of QT-Opt / Q2-Opt: targets from a batch and the two target networks.

Standalone (no algorithm object, no optimizer), so that separate workers can compute targets
from a batch and the two target networks, as QT-Opt's "Bellman Updater" processes do:

.. math::

    \\hat q(s, a, s', \\tau', \\tau'') = r\\,\\mathbf{1}
        + \\gamma (1 - d)\\, q_{\\bar\\theta_1}(s', \\pi_{\\bar\\theta_2}(s', \\tau''), \\tau'),
    \\qquad \\pi_{\\bar\\theta_2}(s', \\tau'')
        = \\arg\\max_a \\psi(q_{\\bar\\theta_2}(s', a, \\beta(\\tau'')))

(paper, section "Quantile QT-Opt", generalised clipped double Q-learning). θ̄2 picks the action
by CEM (:class:`~sb3_q2opt.selector.CEMActionSelector`), θ̄1 evaluates it.
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_q2opt.cem import CEM
from sb3_q2opt.selector import CEMActionSelector, Critic
from sb3_q2opt.variants import (
    VARIANTS,
    Variant,
    check_tau_sampling,
    get_variant,
    quantile_midpoints,
)

# old import paths (sb3_q2opt.bellman.CEMActionSelector, ...) keep working
__all__ = [
    "BellmanUpdater",
    "CEMActionSelector",
    "Critic",
    "VARIANTS",
    "check_tau_sampling",
    "quantile_midpoints",
]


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
    :param cem: a :class:`sb3_q2opt.cem.CEM` (not needed with ``selector``)
    :param variant: "qtopt", "q2r", "q2f" or a :class:`~sb3_q2opt.variants.Variant`
    :param n_target_quantiles: N' of q2f (paper: 32)
    :param n_policy_quantiles: K of q2f's τ'' (paper: 32)
    :param risk: as for :class:`sb3_q2opt.Q2Opt` (q2f distortion / q2r weights)
    :param n_quantiles: N of q2r (paper: 100)
    :param selector: a ready :class:`CEMActionSelector` (overrides cem, risk, n_policy_quantiles,
        tau_sampling), e.g. the policy's
    :param tau_sampling: q2f: "stratified" (default) or "uniform" τ'' (:class:`CEMActionSelector`)
    """

    def __init__(
        self,
        gamma: float = 0.9,
        cem: CEM | None = None,
        variant: str | Variant = "q2f",
        n_target_quantiles: int = 32,
        n_policy_quantiles: int = 32,
        risk: Any = None,
        n_quantiles: int = 100,
        selector: CEMActionSelector | None = None,
        tau_sampling: str = "stratified",
    ) -> None:
        self.variant = get_variant(variant)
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
            beta, weights = self.variant.resolve_risk(risk, n_quantiles)
            selector = CEMActionSelector(
                self.variant, cem, n_policy_quantiles, beta, weights, tau_sampling=tau_sampling
            )
        elif selector.variant is not self.variant:
            raise ValueError(f"selector variant {selector.variant.name!r} != {self.variant.name!r}")
        self.selector = selector
        self.last_cem_scores: th.Tensor | None = None

    def target_taus(
        self, batch_size: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """τ' for θ̄1's evaluation: (B, N') ~ U[0, 1] for q2f, None otherwise (fixed/scalar)."""
        return self.variant.target_taus(batch_size, self.n_target_quantiles, device, generator)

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
        discount = self.gamma if gamma is None else th.as_tensor(gamma).reshape(-1, 1)
        # π_θ̄2(s', β(τ'')): CEM on the second target network (trunk once per state)
        emb2 = target2.embed_state(next_obs)
        actions, scores = self.selector.select(target2, emb2, generator)
        self.last_cem_scores = scores
        # v = q_θ̄1(s', a*, τ'): the first target network evaluates that action
        emb1 = target1.embed_state(next_obs)
        taus = self.target_taus(rewards.shape[0], emb1.device, generator)
        raw = target1.quantiles(emb1, actions.unsqueeze(1), taus).squeeze(1)  # (B, N')
        # q̂ = r·1 + γ(1 − done)·v
        return self.variant.target(rewards, discount, dones, raw)
