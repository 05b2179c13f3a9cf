r"""QT-Opt, Q2R-Opt and Q2F-Opt: the one place where the three variants differ.

Each variant is an object with the same methods; the critic, the action selector, the Bellman
updater and :class:`~sb3_q2opt.Q2Opt` call them and never compare variant names.

============  ===========================  ==========================  ============================
variant       critic head                  :math:`\psi` (acting)        loss
============  ===========================  ==========================  ============================
``qtopt``     1 logit, Q = sigmoid(logit)  Q                            cross-entropy to the target
                                                                        clipped to [0, 1]
``q2r``       N quantiles at the fixed     (weighted) mean of the N     Huber quantile loss
              midpoints (2i − 1) / 2N
``q2f``       q(τ) for any τ (IQN cosine   mean over K levels           Huber quantile loss at
              embedding)                   β(τ''), τ'' ~ U[0, 1]        N sampled τ
============  ===========================  ==========================  ============================

(Bodnar et al., *Quantile QT-Opt*, sections "Quantile Regression QT-Opt", "Quantile Function
QT-Opt" and "Risk-Sensitive Policies"; Kalashnikov et al. 2018 for QT-Opt.)
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np
import torch as th

from sb3_q2opt import risk as risk_module
from sb3_q2opt.losses import qtopt_cross_entropy, quantile_huber_loss

__all__ = [
    "Variant",
    "QTOpt",
    "Q2ROpt",
    "Q2FOpt",
    "VARIANTS",
    "TAU_SAMPLINGS",
    "get_variant",
    "check_tau_sampling",
    "quantile_midpoints",
]

#: How Q2F-Opt draws its K policy levels τ'': one per stratum, or K independent U[0, 1] draws.
TAU_SAMPLINGS = ("stratified", "uniform")


def check_tau_sampling(tau_sampling: Any) -> str:
    """Validate a ``policy_tau_sampling`` setting ("stratified" or "uniform")."""
    if tau_sampling not in TAU_SAMPLINGS:
        raise ValueError(f"unknown tau_sampling {tau_sampling!r}; expected one of {TAU_SAMPLINGS}")
    return str(tau_sampling)


def quantile_midpoints(n: int, device: th.device | str = "cpu") -> th.Tensor:
    """Q2R-Opt's fixed levels τ_i = (τ̄_{i−1} + τ̄_i) / 2 with τ̄_i = i / N, i.e. (2i − 1) / (2N).

    :param n: N
    :param device: device
    :return: (N,) float32
    """
    return (2 * th.arange(n, device=device, dtype=th.float32) + 1) / (2 * n)


class Variant:
    """What differs between QT-Opt, Q2R-Opt and Q2F-Opt. Stateless: one instance per variant.

    Raw critic outputs are (..., K): K = 1 logit (qtopt), the N midpoint quantiles (q2r) or one
    quantile per requested level τ (q2f).
    """

    name: ClassVar[str]
    #: N when the user gives none: q2r's fixed midpoints, q2f's sampled τ per training sample
    default_n_quantiles: ClassVar[int]
    #: the critic embeds τ (IQN) and needs levels with every call
    takes_taus: ClassVar[bool] = False
    #: returns the critic can represent (None: any)
    return_range: ClassVar[tuple[float, float] | None] = None

    def __repr__(self) -> str:
        return f"<variant {self.name}>"

    def __reduce__(self) -> str | tuple[Any, ...]:
        return (get_variant, (self.name,))

    def warn_on_rewards(self, rewards: th.Tensor) -> bool:
        """Warn when sampled rewards fall outside :attr:`return_range`; True if it warned."""
        lo, hi = float(rewards.min()), float(rewards.max())
        if self.return_range is None or self.return_range[0] <= lo <= hi <= self.return_range[1]:
            return False
        warnings.warn(
            f"{self.name}'s critic assumes returns in [{self.return_range[0]:g}, "
            f"{self.return_range[1]:g}], but rewards in [{lo:g}, {hi:g}] were sampled; its "
            "Bellman targets are clipped to that range (variant='q2r' or 'q2f' takes any "
            "returns; or rescale the reward, e.g. gymnasium.wrappers.TransformReward)",
            stacklevel=4,
        )
        return True

    def n_quantiles(self, n_quantiles: int | None) -> int:
        """N for this variant (qtopt: always 1)."""
        n = self.default_n_quantiles if n_quantiles is None else int(n_quantiles)
        if n < 1:
            raise ValueError(f"n_quantiles must be >= 1, got {n}")
        return n

    def head_size(self, n_quantiles: int) -> int:
        """Outputs of the critic's last layer."""
        return 1

    def resolve_risk(self, risk: Any, n_quantiles: int) -> tuple[Any, th.Tensor | None]:
        """``risk`` as (distortion β for q2f, ψ weights for q2r); (None, None) when neutral."""
        if risk is None:
            return None, None
        raise ValueError(
            "the qtopt variant has a scalar critic and takes no risk; use variant='q2f' "
            f"(distortion) or 'q2r' (quantile weights), got risk={risk!r}"
        )

    def policy_taus(
        self,
        batch: int,
        k: int,
        sampling: str,
        distortion: Any,
        device: th.device | str,
        generator: th.Generator | None = None,
    ) -> th.Tensor | None:
        """β(τ'') scored by CEM, (B, K); None for variants without levels."""
        return None

    def train_taus(
        self, batch: int, n: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """Levels of the online quantiles in the loss; None for qtopt."""
        return None

    def target_taus(
        self, batch: int, n: int, device: th.device | str, generator: th.Generator | None = None
    ) -> th.Tensor | None:
        """Levels τ' at which θ̄1 evaluates the chosen action, (B, N'); None when fixed."""
        return None

    def psi(self, raw: th.Tensor, weights: th.Tensor | None = None) -> th.Tensor:
        """The score ψ that acting maximises, raw (..., K) -> (...)."""
        return raw.mean(dim=-1)

    def values(self, raw: th.Tensor) -> th.Tensor:
        """Raw outputs as returns (qtopt: the sigmoid of the logit)."""
        return raw

    def target(
        self,
        rewards: th.Tensor,
        discount: th.Tensor | float,
        dones: th.Tensor,
        raw_next: th.Tensor,
    ) -> th.Tensor:
        """q̂ = r·1 + γ(1 − done)·v, v = θ̄1's values at (s', a*); (B, 1) inputs, (B, K) raw."""
        return rewards + discount * (1.0 - dones) * self.values(raw_next)

    def loss(
        self, raw: th.Tensor, target: th.Tensor, taus: th.Tensor | None, kappa: float
    ) -> th.Tensor:
        """Σ_i E_j ρ^κ_τi(q̂_j − q_i) (paper, eq. qh_loss), averaged over the batch."""
        return quantile_huber_loss(raw, target, taus, kappa=kappa)


class QTOpt(Variant):
    """QT-Opt: a scalar Q = sigmoid(logit), cross-entropy to targets clipped to [0, 1]."""

    name = "qtopt"
    default_n_quantiles = 1
    return_range = (0.0, 1.0)

    def n_quantiles(self, n_quantiles: int | None) -> int:
        return 1

    def psi(self, raw: th.Tensor, weights: th.Tensor | None = None) -> th.Tensor:
        return th.sigmoid(raw[..., 0])

    def values(self, raw: th.Tensor) -> th.Tensor:
        return th.sigmoid(raw)

    def target(self, rewards, discount, dones, raw_next) -> th.Tensor:
        # QT-Opt's sigmoid critic assumes returns in [0, 1]: the target is clipped to that range
        return super().target(rewards, discount, dones, raw_next).clamp(0.0, 1.0)

    def loss(self, raw, target, taus, kappa) -> th.Tensor:
        # cross-entropy between sigmoid(Q logit) and the clipped target (QT-Opt)
        return qtopt_cross_entropy(raw.reshape(-1), target.reshape(-1))


class Q2ROpt(Variant):
    """Q2R-Opt: N quantiles at fixed midpoints (QR-DQN style), ψ a (risk-weighted) mean."""

    name = "q2r"
    default_n_quantiles = 100

    def head_size(self, n_quantiles: int) -> int:
        return n_quantiles

    def resolve_risk(self, risk: Any, n_quantiles: int) -> tuple[Any, th.Tensor | None]:
        if risk is None:
            return None, None
        if isinstance(risk, str | risk_module.Distortion) or callable(risk):
            return None, risk_module.quantile_weights(risk, n_quantiles).float()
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

    def train_taus(self, batch, n, device, generator=None) -> th.Tensor:
        return quantile_midpoints(n, device=device)

    def psi(self, raw: th.Tensor, weights: th.Tensor | None = None) -> th.Tensor:
        if weights is None:
            return raw.mean(dim=-1)
        # ψ = (1/N) Σ_i w_i q_i (paper, "Risk-Sensitive Policies" for Q2R-Opt)
        return (raw * weights.to(raw.device)).mean(dim=-1)


class Q2FOpt(Variant):
    """Q2F-Opt: an implicit quantile function q(s, a, τ) (IQN), τ sampled."""

    name = "q2f"
    default_n_quantiles = 32
    takes_taus = True

    def resolve_risk(self, risk: Any, n_quantiles: int) -> tuple[Any, th.Tensor | None]:
        if risk is None:
            return None, None
        beta = risk_module.distortion(risk)
        return (None if beta.is_neutral else beta), None

    def policy_taus(self, batch, k, sampling, distortion, device, generator=None) -> th.Tensor:
        taus = th.rand(batch, k, device=device, generator=generator)
        if sampling == "stratified":
            # τ''_k = (k + u_k) / K, u_k ~ U[0, 1]: each level still U[0, 1], ψ unbiased
            taus = (th.arange(k, device=device, dtype=taus.dtype) + taus) / k
        if distortion is not None:
            taus = distortion(taus, generator=generator)
        return taus

    def train_taus(self, batch, n, device, generator=None) -> th.Tensor:
        # τ_i ~ U[0, 1], N per sample (paper, Q2F-Opt)
        return th.rand(batch, n, device=device, generator=generator)

    def target_taus(self, batch, n, device, generator=None) -> th.Tensor:
        # τ'_j ~ U[0, 1], N' per sample
        return th.rand(batch, n, device=device, generator=generator)


_VARIANTS: dict[str, Variant] = {v.name: v for v in (QTOpt(), Q2ROpt(), Q2FOpt())}
#: The variant names, in the paper's order.
VARIANTS: tuple[str, ...] = tuple(_VARIANTS)


def get_variant(variant: str | Variant) -> Variant:
    """The variant object for a name ("qtopt", "q2r", "q2f") or a variant object.

    :raises ValueError: an unknown name
    """
    if isinstance(variant, Variant):
        return variant
    try:
        return _VARIANTS[variant]
    except (KeyError, TypeError):
        raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}") from None
