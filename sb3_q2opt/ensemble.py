"""K critics that act as one: ``Q2Opt(..., policy_kwargs={"n_critics": K})``.

Each member is a whole :class:`~sb3_q2opt.policies.QuantileCritic` (its own image trunk, its own
initialisation) with its own targets θ̄1, θ̄2; :class:`~sb3_q2opt.Q2Opt` trains them in turn,
one member per gradient step, each towards its own Bellman targets, so that a K-critic run costs
the gradient steps of a one-critic run. The policy acts by CEM on the mean of the members'
scores ψ, as a deep ensemble averages its members' predictions (Lakshminarayanan et al. 2017,
"Simple and Scalable Predictive Uncertainty Estimation using Deep Ensembles"); docs/results.md
1z measured why: five Q2F-Opt critics of five seeds act better together than any one alone.
The paper's agent has one critic (``n_critics=1``, the default).
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

__all__ = ["CriticEnsemble", "embed_dim", "member"]


class CriticEnsemble(nn.Module):
    """
    The critic protocol of :mod:`sb3_q2opt.selector` over K critics of one variant: the state
    embedding is the members' side by side, and the raw output is the one whose score ψ is the
    mean of theirs. Distributional variants: the mean of the members' quantiles at the same τ
    (ψ is linear in them, risk weights and distorted τ included); QT-Opt: the logit of the mean
    success probability.

    :param critics: the members (at least one), all of one variant, output size and action shape
    :raises ValueError: no members, or members that differ in any of those
    """

    def __init__(self, critics: list[nn.Module]) -> None:
        super().__init__()
        if not critics:
            raise ValueError("a CriticEnsemble needs at least one critic")
        kinds = {(c.variant, c.n_quantiles, tuple(c.action_space.shape)) for c in critics}
        if len(kinds) > 1:
            raise ValueError(
                f"the critics of an ensemble differ in (variant, outputs, action shape): {kinds}"
            )
        self.members = nn.ModuleList(critics)
        self.sizes = [embed_dim(c) for c in critics]

    @property
    def variant(self) -> str:
        return self.members[0].variant

    @property
    def n_quantiles(self) -> int:
        return self.members[0].n_quantiles

    def __len__(self) -> int:
        return len(self.members)

    def embed_state(self, obs: Any) -> th.Tensor:
        """Every member's z(s) side by side, (B, Σ hidden_dim)."""
        return th.cat([m.embed_state(obs) for m in self.members], dim=-1)

    def quantiles(
        self, state_emb: th.Tensor, actions: th.Tensor, taus: th.Tensor | None = None
    ) -> th.Tensor:
        """Raw outputs (B, S, K) whose ψ is the mean of the members' ψ (see the class)."""
        parts = state_emb.split(self.sizes, dim=-1)
        pairs = zip(self.members, parts, strict=True)
        raw = th.stack([m.quantiles(z, actions, taus) for m, z in pairs])
        if self.variant == "qtopt":
            return th.logit(th.sigmoid(raw).mean(dim=0), eps=1e-6)
        return raw.mean(dim=0)

    def set_training_mode(self, mode: bool) -> None:
        """SB3's name for ``train(mode)`` (which reaches every member)."""
        self.train(mode)


def embed_dim(critic: nn.Module) -> int:
    """The width of ``critic.embed_state``'s output (an ensemble's: its members' summed)."""
    if isinstance(critic, CriticEnsemble):
        return sum(critic.sizes)
    return int(critic.state_proj.out_features)


def member(critic: nn.Module, k: int) -> nn.Module:
    """Member ``k`` of an ensemble; a single critic is its own member 0."""
    if isinstance(critic, CriticEnsemble):
        return critic.members[k]
    if k != 0:
        raise IndexError(f"a single critic has only member 0, not {k}")
    return critic
