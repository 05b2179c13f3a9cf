r"""Losses of QT-Opt, Q2R-Opt and Q2F-Opt.

- :func:`qtopt_cross_entropy`: QT-Opt's loss, the binary cross-entropy between the sigmoid of the
  critic's logit and a Bellman target in [0, 1] (Kalashnikov et al. 2018).
- :func:`quantile_huber_loss`: the Huber quantile regression loss of Bodnar et al., *Quantile QT-Opt
  for Risk-Aware Vision-Based Robotic Grasping*, section "Quantile Regression QT-Opt", used by both
  Q2R-Opt (fixed midpoints) and Q2F-Opt (sampled :math:`\tau`), with the paper's
  :math:`\kappa = 0.002`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["DEFAULT_KAPPA", "check_kappa", "huber", "quantile_huber_loss", "qtopt_cross_entropy"]

#: The paper's threshold between the quadratic and linear regimes of the Huber loss.
DEFAULT_KAPPA = 0.002


def check_kappa(kappa: float) -> float:
    """``kappa`` as a float, or ValueError unless it is a finite number > 0."""
    if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not kappa > 0:
        raise ValueError(f"kappa must be a positive number, got {kappa!r}")
    if kappa == float("inf"):
        raise ValueError("kappa must be finite, got inf")
    return float(kappa)


def huber(x: torch.Tensor, kappa: float = DEFAULT_KAPPA) -> torch.Tensor:
    r"""Element-wise Huber loss :math:`\mathcal{L}_\kappa` (paper, "Quantile Regression QT-Opt"):
    :math:`\frac{1}{2}x^2` if :math:`|x| \le \kappa`, else :math:`\kappa(|x| - \frac{1}{2}\kappa)`.

    No division by :math:`\kappa` (unlike e.g. Dopamine's IQN).

    :param x: any tensor
    :param kappa: threshold :math:`\kappa > 0`
    :return: tensor of the same shape
    """
    kappa = check_kappa(kappa)
    abs_x = x.abs()
    return torch.where(abs_x <= kappa, 0.5 * x.pow(2), kappa * (abs_x - 0.5 * kappa))


def quantile_huber_loss(
    current: torch.Tensor,
    target: torch.Tensor,
    taus: torch.Tensor,
    kappa: float = DEFAULT_KAPPA,
    normalize_by_kappa: bool = False,
) -> torch.Tensor:
    r"""The paper's Huber quantile regression loss (eq. "qh_loss"), for one batch:

    .. math::

        \delta_{ij} = \hat q_j - q_i, \qquad
        \rho^\kappa_{\tau_i}(\delta_{ij}) = |\tau_i - \mathbb{I}\{\delta_{ij} < 0\}|\,
        \mathcal{L}_\kappa(\delta_{ij}), \qquad
        \mathcal{E} = \frac{1}{B}\sum_b \sum_{i=1}^{N} \frac{1}{N'}\sum_{j=1}^{N'}
        \rho^\kappa_{\tau_i}(\delta_{b,ij}).

    The sum over the predicted quantiles ``i`` and the mean over target samples ``j`` are exactly as
    written in the paper; by default there is no extra normalisation. The target (and ``taus``) are
    treated as constants: both are detached inside, so no gradient reaches the target networks.

    :param current: predicted quantiles :math:`q_i(s, a, \tau_i)`, shape (B, N)
    :param target: Bellman target quantiles :math:`\hat q_j`, shape (B, N')
    :param taus: quantile levels :math:`\tau_i` of ``current``, shape (B, N) or (N,) (shared by
        the batch, e.g. Q2R-Opt's fixed midpoints)
    :param kappa: Huber threshold :math:`\kappa > 0` (paper: 0.002)
    :param normalize_by_kappa: divide the Huber term by :math:`\kappa` (as Dopamine's IQN does);
        off by default, which is the paper's equation
    :return: scalar loss
    :raises ValueError: on wrong dimensions, mismatched shapes or a bad ``kappa``, naming the shapes
    """
    kappa = check_kappa(kappa)
    if current.dim() != 2 or target.dim() != 2:
        raise ValueError(
            "quantile_huber_loss expects current (B, N) and target (B, N'), got current "
            f"{tuple(current.shape)} and target {tuple(target.shape)}"
        )
    if current.shape[0] != target.shape[0]:
        raise ValueError(
            "quantile_huber_loss: batch sizes differ, current "
            f"{tuple(current.shape)} vs target {tuple(target.shape)}"
        )
    if taus.shape not in (current.shape, current.shape[1:]):
        raise ValueError(
            f"quantile_huber_loss: taus must have shape {tuple(current.shape)} or "
            f"{tuple(current.shape[1:])} to match current, got {tuple(taus.shape)}"
        )
    target = target.detach()
    taus = taus.detach().to(current.dtype)
    if taus.dim() == 1:
        taus = taus.unsqueeze(0)  # (1, N): shared by every state of the batch
    # delta_ij = q_hat_j - q_i: (B, N, N'), i over predicted quantiles, j over target samples
    delta = target.unsqueeze(1) - current.unsqueeze(2)
    # L_kappa(delta_ij) (optionally / kappa)
    loss = huber(delta, kappa)
    if normalize_by_kappa:
        loss = loss / kappa
    # rho_tau_i(delta_ij) = |tau_i - 1{delta_ij < 0}| * L_kappa(delta_ij)
    weight = (taus.unsqueeze(2) - (delta < 0).to(current.dtype)).abs()
    rho = weight * loss
    # batch mean of sum_i mean_j rho_tau_i(delta_ij)
    return rho.mean(dim=2).sum(dim=1).mean(dim=0)


def qtopt_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    r"""QT-Opt's loss: binary cross-entropy between :math:`\sigma(\text{logits})` and a target in
    [0, 1], :math:`-\frac{1}{B}\sum_b [y_b \log\sigma(z_b) + (1 - y_b)\log(1 - \sigma(z_b))]`.

    Computed from the logits with torch's numerically stable
    :func:`~torch.nn.functional.binary_cross_entropy_with_logits`; the target is detached.

    :param logits: critic logits :math:`z`, shape (B,)
    :param target: Bellman targets :math:`y \in [0, 1]`, same shape as ``logits``
    :return: scalar batch mean
    :raises ValueError: on mismatched shapes or targets outside [0, 1]
    """
    if logits.shape != target.shape:
        raise ValueError(
            "qtopt_cross_entropy: logits and target must have the same shape, got logits "
            f"{tuple(logits.shape)} and target {tuple(target.shape)}"
        )
    target = target.detach().to(logits.dtype)
    if target.numel() > 0:
        low, high = (float(v) for v in torch.aminmax(target))
        if not (0.0 <= low and high <= 1.0):  # also rejects NaN
            raise ValueError(
                f"qtopt_cross_entropy: targets must lie in [0, 1], got min {low} and max {high} "
                "(clip the Bellman target, as QT-Opt does)"
            )
    return F.binary_cross_entropy_with_logits(logits, target, reduction="mean")
