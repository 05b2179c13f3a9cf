"""The Bellman target rule q̂ = r·1 + γ(1 − done)·q_θ̄1(s', π_θ̄2(s', τ''), τ') on hand-built nets."""

from __future__ import annotations

import pytest
import torch as th

from sb3_q2opt.bellman import BellmanUpdater, CEMActionSelector, quantile_midpoints
from sb3_q2opt.cem import CEM
from sb3_q2opt.selector import CEMConfig

CANDIDATES = th.tensor([[-1.0], [0.0], [1.0]])  # the actions the exact "CEM" below compares


class ExactArgmax:
    """A stand-in for CEM that scores a fixed candidate set and returns the exact argmax."""

    def __init__(self, candidates: th.Tensor = CANDIDATES) -> None:
        self.candidates = candidates
        self.calls = 0

    def optimize(self, score_fn, batch_size, device, generator=None):
        self.calls += 1
        actions = self.candidates.unsqueeze(0).expand(batch_size, -1, -1).to(device)
        scores = score_fn(actions)
        best = scores.argmax(dim=1)
        return actions[th.arange(batch_size), best], scores.max(dim=1).values


class TableCritic:
    """q(s, a, τ) = s·1 + table[a] + slope[a]·τ for the candidate actions a ∈ {−1, 0, 1}.

    For q2r the "τ" are the fixed midpoints; for qtopt the output is a logit (no τ).
    """

    def __init__(self, table, slope=(0.0, 0.0, 0.0), n_fixed: int | None = None) -> None:
        self.table = th.tensor(table)
        self.slope = th.tensor(slope)
        self.n_fixed = n_fixed
        self.embedded = 0
        self.seen_taus: th.Tensor | None = None

    def embed_state(self, obs: th.Tensor) -> th.Tensor:
        self.embedded += 1
        return obs.reshape(-1, 1).float()

    def quantiles(self, state_emb, actions, taus=None):
        idx = (actions[..., 0].round().long() + 1).clamp(0, 2)  # (B, S)
        base = state_emb + self.table[idx]  # (B, S)
        if self.n_fixed is not None:
            taus = quantile_midpoints(self.n_fixed).expand(state_emb.shape[0], -1)
        if taus is None:
            return base.unsqueeze(-1)
        self.seen_taus = taus
        return base.unsqueeze(-1) + self.slope[idx].unsqueeze(-1) * taus.unsqueeze(1)


REWARDS = th.tensor([[0.5], [-0.01], [1.0]])
DONES = th.tensor([[0.0], [0.0], [1.0]])
NEXT_OBS = th.tensor([[0.1], [0.2], [0.3]])


def test_q2f_target_uses_theta2_to_choose_and_theta1_to_evaluate():
    # θ̄2 prefers a = +1; θ̄1 prefers a = −1 but must evaluate θ̄2's choice
    target2 = TableCritic([0.0, 0.1, 0.9])
    target1 = TableCritic([2.0, 0.0, 0.3], slope=(0.0, 0.0, 1.0))
    cem = ExactArgmax()
    upd = BellmanUpdater(gamma=0.9, cem=cem, variant="q2f", n_target_quantiles=5)
    gen = th.Generator().manual_seed(0)
    out = upd.targets(REWARDS, DONES, NEXT_OBS, target1, target2, generator=gen)
    assert out.shape == (3, 5)
    taus = target1.seen_taus  # τ' given to θ̄1, (B, N')
    assert taus.shape == (3, 5)
    expected = REWARDS + 0.9 * (1 - DONES) * (NEXT_OBS + 0.3 + taus)
    th.testing.assert_close(out, expected)
    # the done row is exactly r, broadcast over the N' targets
    th.testing.assert_close(out[2], th.full((5,), 1.0))
    assert cem.calls == 1 and target1.embedded == 1 and target2.embedded == 1
    th.testing.assert_close(upd.last_cem_scores, NEXT_OBS.reshape(-1) + 0.9)


def test_q2f_risk_distortion_changes_the_argmax():
    # a = −1: a sure 0.5; a = +1: q(τ) = −0.4 + 2τ (mean 0.6, but poor in the lower tail)
    target2 = TableCritic([0.5, -5.0, -0.4], slope=(0.0, 0.0, 2.0))
    target1 = TableCritic([10.0, 20.0, 30.0])
    obs = th.zeros(4, 1)
    r, d = th.zeros(4, 1), th.zeros(4, 1)
    gen = th.Generator().manual_seed(1)
    neutral = BellmanUpdater(1.0, ExactArgmax(), "q2f", n_target_quantiles=2, n_policy_quantiles=64)
    averse = BellmanUpdater(
        1.0, ExactArgmax(), "q2f", n_target_quantiles=2, n_policy_quantiles=64, risk="cvar(0.25)"
    )
    th.testing.assert_close(
        neutral.targets(r, d, obs, target1, target2, gen), th.full((4, 2), 30.0)
    )
    th.testing.assert_close(averse.targets(r, d, obs, target1, target2, gen), th.full((4, 2), 10.0))


def test_q2r_fixed_midpoints_and_weighted_psi():
    n = 4
    mids = quantile_midpoints(n)
    th.testing.assert_close(mids, th.tensor([0.125, 0.375, 0.625, 0.875]))
    target2 = TableCritic([0.5, -5.0, -0.4], slope=(0.0, 0.0, 2.0), n_fixed=n)
    target1 = TableCritic([1.0, 2.0, 3.0], slope=(1.0, 1.0, 1.0), n_fixed=n)
    upd = BellmanUpdater(0.5, ExactArgmax(), "q2r", n_quantiles=n)
    out = upd.targets(REWARDS, DONES, NEXT_OBS, target1, target2)
    # neutral ψ: mean of −0.4 + 2τ_i = 0.6 > 0.5, so a* = +1, evaluated by θ̄1 at the midpoints
    th.testing.assert_close(out, REWARDS + 0.5 * (1 - DONES) * (NEXT_OBS + 3.0 + mids))
    # weights on the lowest quantile only: ψ(+1) = −0.4 + 0.25 < 0.5, so a* = −1
    weighted = BellmanUpdater(0.5, ExactArgmax(), "q2r", n_quantiles=n, risk=[4.0, 0, 0, 0])
    out = weighted.targets(REWARDS, DONES, NEXT_OBS, target1, target2)
    th.testing.assert_close(out, REWARDS + 0.5 * (1 - DONES) * (NEXT_OBS + 1.0 + mids))


def test_qtopt_target_is_sigmoid_of_theta1_and_clipped():
    target2 = TableCritic([0.0, 3.0, 1.0])  # chooses a = 0
    target1 = TableCritic([9.0, -1.0, 9.0])  # logit at a = 0: s − 1
    upd = BellmanUpdater(0.9, ExactArgmax(), "qtopt")
    out = upd.targets(REWARDS, DONES, NEXT_OBS, target1, target2)
    raw = REWARDS + 0.9 * (1 - DONES) * th.sigmoid(NEXT_OBS - 1.0)
    th.testing.assert_close(out, raw.clamp(0, 1))
    assert out.shape == (3, 1)
    assert float(out.max()) <= 1.0  # 0.5 + 0.9·σ(−0.9) > 0.5; 1.0 stays 1.0
    big = upd.targets(th.full((3, 1), 2.0), DONES, NEXT_OBS, target1, target2)
    th.testing.assert_close(big, th.ones(3, 1))


def test_per_sample_discounts_and_flat_shapes():
    target = TableCritic([0.0, 0.0, 1.0])
    upd = BellmanUpdater(0.9, ExactArgmax(), "q2f", n_target_quantiles=1)
    out = upd.targets(
        REWARDS.reshape(-1),
        DONES.reshape(-1),
        NEXT_OBS,
        target,
        target,
        gamma=th.tensor([0.5, 0, 1]),
    )
    expected = REWARDS + th.tensor([[0.5], [0.0], [1.0]]) * (1 - DONES) * (NEXT_OBS + 1.0)
    th.testing.assert_close(out, expected)


def test_with_real_cem_and_selector():
    cem = CEM(1, iterations=3, samples=128, elites=8)
    sel = CEMActionSelector("q2f", cem, n_policy_quantiles=4)
    upd = BellmanUpdater(0.9, variant="q2f", n_target_quantiles=3, selector=sel)

    class Smooth(TableCritic):
        def quantiles(self, state_emb, actions, taus=None):
            q = state_emb.unsqueeze(1) - (actions[..., :1] - 0.3) ** 2  # argmax 0.3, max s
            return q.expand(*q.shape[:2], taus.shape[-1])

    crit = Smooth([0, 0, 0])
    out = upd.targets(th.zeros(2, 1), th.zeros(2, 1), th.tensor([1.0, 2.0]), crit, crit)
    th.testing.assert_close(out, 0.9 * th.tensor([[1.0], [2.0]]).expand(2, 3), atol=1e-3, rtol=0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="variant"):
        BellmanUpdater(0.9, ExactArgmax(), "dqn")
    with pytest.raises(ValueError, match="gamma"):
        BellmanUpdater(1.5, ExactArgmax(), "q2f")
    with pytest.raises(ValueError, match="risk"):
        BellmanUpdater(0.9, ExactArgmax(), "qtopt", risk="cvar(0.4)")
    with pytest.raises(ValueError, match="weights"):
        BellmanUpdater(0.9, ExactArgmax(), "q2r", n_quantiles=4, risk=[1.0, 2.0])
    with pytest.raises(ValueError, match="bogus"):
        BellmanUpdater(0.9, ExactArgmax(), "q2f", risk="bogus(1)")
    with pytest.raises(ValueError, match="CEM"):
        BellmanUpdater(0.9, None, "q2f")


class StepCritic(TableCritic):
    """Action −1: a sure 0 (stop now, which costs nothing). Action +1: −0.05 below τ = 0.85, 0.5
    above (a 15% chance of a grasp worth 0.5): mean 0.0325, the better action, but a rare upper
    tail."""

    def quantiles(self, state_emb, actions, taus=None):
        risky = (actions[..., :1] > 0).float()  # (B, S, 1)
        tail = th.where(taus.unsqueeze(1) >= 0.85, 0.5, -0.05)  # (B, 1, K)
        return risky * tail + 0 * state_emb.unsqueeze(-1)  # the sure action: 0


def test_stratified_policy_taus_one_per_stratum_and_seeded():
    sel = CEMActionSelector("q2f", ExactArgmax(), n_policy_quantiles=8)
    assert sel.tau_sampling == "stratified"
    taus = sel.policy_taus(500, "cpu", th.Generator().manual_seed(3))
    assert taus.shape == (500, 8)
    strata = th.floor(taus * 8).long()
    assert th.equal(strata, th.arange(8).expand(500, -1))  # exactly one level per [k/8, (k+1)/8)
    again = sel.policy_taus(500, "cpu", th.Generator().manual_seed(3))
    assert th.equal(taus, again)
    # each level is U[0, 1] in distribution: pooled over a column's position, the mean is 1/2
    assert abs(float(taus.mean()) - 0.5) < 0.01
    # the distortion applies to the stratified levels: CVaR(0.5) halves them
    averse = CEMActionSelector.from_settings(
        "q2f", 1, config=CEMConfig(n_policy_quantiles=8), risk="cvar(0.5)"
    )
    th.testing.assert_close(
        averse.policy_taus(500, "cpu", th.Generator().manual_seed(3)), 0.5 * taus
    )
    uniform = CEMActionSelector("q2f", ExactArgmax(), n_policy_quantiles=8, tau_sampling="uniform")
    u = uniform.policy_taus(500, "cpu", th.Generator().manual_seed(3))
    assert not th.equal(th.floor(u * 8).long(), th.arange(8).expand(500, -1))


def test_stratified_taus_do_not_bias_the_argmax_towards_the_sure_action():
    # With K = 8 independent levels, no level lands in the 15% tail with probability
    # 0.85^8 = 0.27, and then the sure 0 wins although its mean is lower. One level per
    # stratum always puts one in [7/8, 1), inside the tail: ψ(+1) >= (0.5 − 7·0.05)/8 > 0.
    critic = StepCritic([0.0, 0.0, 0.0])
    states = th.zeros(2000, 1)
    picks = {}
    for sampling in ("stratified", "uniform"):
        sel = CEMActionSelector("q2f", ExactArgmax(), n_policy_quantiles=8, tau_sampling=sampling)
        actions, _ = sel.select(critic, states, th.Generator().manual_seed(0))
        picks[sampling] = float((actions[:, 0] > 0).float().mean())
    assert picks["stratified"] == 1.0
    assert 0.65 < picks["uniform"] < 0.8  # 1 − 0.85^8 = 0.728


def test_bad_tau_sampling():
    with pytest.raises(ValueError, match="tau_sampling 'sobol'"):
        CEMActionSelector("q2f", ExactArgmax(), tau_sampling="sobol")
    with pytest.raises(ValueError, match="tau_sampling"):
        BellmanUpdater(0.9, ExactArgmax(), "q2f", tau_sampling="midpoints")
