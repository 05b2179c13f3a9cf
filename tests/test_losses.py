"""Exact values, gradients and shape checks of sb3_q2opt.losses."""

from __future__ import annotations

import math

import pytest
import torch

from sb3_q2opt.losses import DEFAULT_KAPPA, huber, qtopt_cross_entropy, quantile_huber_loss


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_default_kappa_is_papers():
    assert DEFAULT_KAPPA == 0.002


def test_huber_both_regimes_both_signs():
    k = 0.002
    x = _t([0.001, -0.001, 0.01, -0.01, 0.0, 0.5])
    expected = _t([0.5e-6, 0.5e-6, k * (0.01 - k / 2), k * (0.01 - k / 2), 0.0, k * (0.5 - k / 2)])
    torch.testing.assert_close(huber(x, k), expected, rtol=1e-12, atol=0)
    # continuous at the threshold: 0.5 * kappa^2 from both sides
    torch.testing.assert_close(huber(_t([k]), k), _t([0.5 * k * k]), rtol=1e-12, atol=0)
    torch.testing.assert_close(huber(_t([1.0, -3.0]), 1.0), _t([0.5, 2.5]))


def test_quantile_huber_hand_computed_kappa_half():
    # delta_ij = target_j - current_i; i=0: [0.2, -1, 2], i=1: [-0.8, -2, 1]; kappa = 0.5
    # i=0, tau=0.25: L = [0.02, 0.375, 0.875], |tau - 1{d<0}| = [.25, .75, .25] -> mean 0.505 / 3
    # i=1, tau=0.75: L = [0.275, 0.875, 0.375], weights [.25, .25, .75] -> mean 0.56875 / 3
    current = _t([[0.0, 1.0]])
    target = _t([[0.2, -1.0, 2.0]])
    loss = quantile_huber_loss(current, target, _t([0.25, 0.75]), kappa=0.5)
    assert float(loss) == pytest.approx((0.505 + 0.56875) / 3, abs=1e-15)


def test_quantile_huber_hand_computed_paper_kappa():
    # kappa = 0.002, small TD errors in both regimes
    # i=0 (c=0.5, tau=0.1): d = [0.0005, -0.001, 0.02]: rho = [.1*1.25e-7, .9*5e-7, .1*3.8e-5]
    # i=1 (c=0.501, tau=0.9): d = [-0.0005, -0.002, 0.019]: rho = [.1*1.25e-7, .1*2e-6, .9*3.6e-5]
    current = _t([[0.5, 0.501]])
    target = _t([[0.5005, 0.499, 0.52]])
    loss = quantile_huber_loss(current, target, _t([0.1, 0.9]))
    row0 = (0.1 * 1.25e-7 + 0.9 * 5e-7 + 0.1 * 3.8e-5) / 3
    row1 = (0.1 * 1.25e-7 + 0.1 * 2e-6 + 0.9 * 3.6e-5) / 3
    assert float(loss) == pytest.approx(row0 + row1, rel=1e-9)


def _reference(current, target, taus, kappa):
    """Explicit loops over the paper's equation."""
    batch, n = current.shape
    total = 0.0
    for b in range(batch):
        row = 0.0
        for i in range(n):
            tau = float(taus[b, i] if taus.dim() == 2 else taus[i])
            inner = 0.0
            for j in range(target.shape[1]):
                d = float(target[b, j] - current[b, i])
                lk = 0.5 * d * d if abs(d) <= kappa else kappa * (abs(d) - 0.5 * kappa)
                inner += abs(tau - (1.0 if d < 0 else 0.0)) * lk
            row += inner / target.shape[1]
        total += row
    return total / batch


def test_quantile_huber_matches_loops_batch_and_shared_taus():
    gen = torch.Generator().manual_seed(0)
    current = torch.rand(3, 4, generator=gen, dtype=torch.float64)
    target = torch.rand(3, 5, generator=gen, dtype=torch.float64)  # N' != N
    taus_shared = torch.rand(4, generator=gen, dtype=torch.float64)
    taus_batch = taus_shared.expand(3, 4).clone()
    for kappa in (0.002, 0.3):
        a = quantile_huber_loss(current, target, taus_shared, kappa)
        b = quantile_huber_loss(current, target, taus_batch, kappa)
        assert float(a) == pytest.approx(_reference(current, target, taus_shared, kappa), rel=1e-12)
        torch.testing.assert_close(a, b, rtol=1e-15, atol=0)
    taus_own = torch.rand(3, 4, generator=gen, dtype=torch.float64)
    loss = quantile_huber_loss(current, target, taus_own, 0.1)
    assert float(loss) == pytest.approx(_reference(current, target, taus_own, 0.1), rel=1e-12)


def test_quantile_huber_no_normalisation_by_default():
    gen = torch.Generator().manual_seed(1)
    current, target = torch.rand(2, 3, generator=gen), torch.rand(2, 6, generator=gen)
    taus = torch.rand(3, generator=gen)
    plain = quantile_huber_loss(current, target, taus, 0.25)
    scaled = quantile_huber_loss(current, target, taus, 0.25, normalize_by_kappa=True)
    torch.testing.assert_close(scaled, plain / 0.25)


def test_quantile_huber_gradient_matches_analytic_and_target_is_constant():
    kappa = 0.05
    current = _t([[0.1, 0.4, 0.9]]).requires_grad_(True)
    target = _t([[0.12, 0.5, -0.3, 0.95]]).requires_grad_(True)
    taus = _t([0.2, 0.5, 0.8])
    quantile_huber_loss(current, target, taus, kappa).backward()
    assert target.grad is None  # detached inside
    # d loss / d q_i = -(1/N') sum_j |tau_i - 1{d<0}| L'(d_ij), L'(d) = d or kappa * sign(d)
    d = target.detach()[0][None, :] - current.detach()[0][:, None]
    dl = torch.where(d.abs() <= kappa, d, kappa * d.sign())
    w = (taus[:, None] - (d < 0).double()).abs()
    expected = -(w * dl).mean(dim=1)
    torch.testing.assert_close(current.grad[0], expected, rtol=1e-12, atol=1e-15)
    # and autograd's numerical check away from the kinks
    assert torch.autograd.gradcheck(
        lambda c: quantile_huber_loss(c, target.detach(), taus, kappa),
        (current.detach().clone().requires_grad_(True),),
    )


def test_quantile_huber_zero_when_all_equal():
    x = torch.full((2, 3), 0.7)
    assert float(quantile_huber_loss(x, torch.full((2, 5), 0.7), torch.rand(3))) == 0.0


@pytest.mark.parametrize(
    "current_shape, target_shape, taus_shape",
    [
        ((4,), (2, 3), (4,)),  # current not 2-D
        ((2, 4), (6,), (4,)),  # target not 2-D
        ((2, 4), (3, 5), (4,)),  # batch mismatch
        ((2, 4), (2, 5), (5,)),  # taus length != N
        ((2, 4), (2, 5), (3, 4)),  # taus batch != B
        ((2, 4), (2, 5), (2, 4, 1)),
    ],
)
def test_quantile_huber_shape_errors(current_shape, target_shape, taus_shape):
    with pytest.raises(ValueError) as info:
        quantile_huber_loss(
            torch.zeros(current_shape), torch.zeros(target_shape), torch.zeros(taus_shape)
        )
    assert str(tuple(current_shape)) in str(info.value) or str(tuple(taus_shape)) in str(info.value)


@pytest.mark.parametrize("kappa", [0.0, -1.0, float("inf"), "0.1", True])
def test_bad_kappa(kappa):
    with pytest.raises(ValueError, match="kappa"):
        huber(torch.zeros(2), kappa)
    with pytest.raises(ValueError, match="kappa"):
        quantile_huber_loss(torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(2), kappa)


def _bce(z: float, y: float) -> float:
    p = 1.0 / (1.0 + math.exp(-z))
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_qtopt_cross_entropy_exact():
    logits = _t([0.0, 2.0, -1.0])
    target = _t([0.5, 1.0, 0.2])
    loss = qtopt_cross_entropy(logits, target)
    expected = (_bce(0.0, 0.5) + _bce(2.0, 1.0) + _bce(-1.0, 0.2)) / 3
    assert float(loss) == pytest.approx(expected, rel=1e-12)
    assert _bce(0.0, 0.5) == pytest.approx(math.log(2))  # sanity of the reference


def test_qtopt_cross_entropy_stable_and_gradient():
    loss = qtopt_cross_entropy(torch.tensor([100.0, -100.0]), torch.tensor([0.0, 1.0]))
    assert float(loss) == pytest.approx(100.0, rel=1e-6)
    logits = _t([0.3, -1.2]).requires_grad_(True)
    target = _t([0.9, 0.1]).requires_grad_(True)
    qtopt_cross_entropy(logits, target).backward()
    assert target.grad is None
    # d/dz mean BCE = (sigmoid(z) - y) / B
    torch.testing.assert_close(logits.grad, (torch.sigmoid(logits.detach()) - _t([0.9, 0.1])) / 2)


def test_qtopt_cross_entropy_bad_input():
    with pytest.raises(ValueError, match=r"\(3,\).*\(2,\)"):
        qtopt_cross_entropy(torch.zeros(3), torch.zeros(2))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        qtopt_cross_entropy(torch.zeros(2), torch.tensor([0.5, 1.2]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        qtopt_cross_entropy(torch.zeros(2), torch.tensor([-0.01, 0.5]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        qtopt_cross_entropy(torch.zeros(2), torch.tensor([float("nan"), 0.5]))
