"""sb3_q2opt.cem: CEM finds the argmax of a known Q, batched, reproducible, validated."""

from __future__ import annotations

import pickle

import pytest
import torch

from sb3_q2opt.cem import CEM, random_actions

BINARY = (4, 5)
BONUS = 0.5


def _problem(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-state optimum: continuous a* in [-0.8, 0.8]^4, binary b* in {-1, +1}^2."""
    gen = torch.Generator().manual_seed(seed)
    a_star = torch.rand(batch, 4, generator=gen) * 1.6 - 0.8
    b_star = torch.where(torch.rand(batch, 2, generator=gen) < 0.5, -1.0, 1.0)
    return a_star, b_star


def _score_fn(a_star: torch.Tensor, b_star: torch.Tensor, calls: list | None = None):
    """Q(s_b, a) = -||a_cont - a*_b||^2 + BONUS * [a_bin == b*_b]: maximum 0.5 at (a*, b*)."""

    def score(actions: torch.Tensor) -> torch.Tensor:
        if calls is not None:
            calls.append(tuple(actions.shape))
        cont = actions[..., :4]
        dist = (cont - a_star.unsqueeze(1)).pow(2).sum(-1)
        match = (actions[..., 4:] == b_star.unsqueeze(1)).all(-1)
        return -dist + BONUS * match.to(actions.dtype)

    return score


def test_finds_argmax_mixed_dims():
    batch = 64
    a_star, b_star = _problem(batch)
    cem = CEM(6, BINARY, iterations=3, samples=256, elites=6)
    actions, scores = cem.optimize(
        _score_fn(a_star, b_star), batch, "cpu", torch.Generator().manual_seed(0)
    )
    assert actions.shape == (batch, 6) and scores.shape == (batch,)
    assert torch.equal(actions[:, 4:], b_star)  # every binary optimum found
    err = (actions[:, :4] - a_star).norm(dim=1)
    assert float(err.mean()) < 0.06
    assert float(err.max()) < 0.15
    # the returned score is the score of the returned action
    torch.testing.assert_close(scores, _score_fn(a_star, b_star)(actions.unsqueeze(1))[:, 0])


def test_default_two_iterations_beat_one():
    batch = 256
    a_star, b_star = _problem(batch, seed=1)
    score = _score_fn(a_star, b_star)
    one, _ = CEM(6, BINARY, iterations=1).optimize(
        score, batch, "cpu", torch.Generator().manual_seed(2)
    )
    two, _ = CEM(6, BINARY).optimize(score, batch, "cpu", torch.Generator().manual_seed(2))
    q_one = score(one.unsqueeze(1))[:, 0].mean()
    q_two = score(two.unsqueeze(1))[:, 0].mean()
    assert float(q_two) > float(q_one) + 0.2
    err_one = (one[:, :4] - a_star).norm(dim=1).mean()
    err_two = (two[:, :4] - a_star).norm(dim=1).mean()
    assert float(err_two) < float(err_one)


def test_best_seen_over_all_iterations():
    # the score rewards only the very first sample drawn; later iterations must not replace it
    calls = []

    def score(actions):
        calls.append(actions.clone())
        out = torch.full(actions.shape[:2], -1.0)
        if len(calls) == 1:
            out[:, 0] = 1.0
        return out

    actions, scores = CEM(3, iterations=3, samples=8, elites=2).optimize(score, 5, "cpu")
    assert torch.equal(actions, calls[0][:, 0])
    assert torch.equal(scores, torch.ones(5))


def test_one_batched_call_per_iteration():
    calls: list = []
    a_star, b_star = _problem(7)
    CEM(6, BINARY, iterations=4, samples=32, elites=4).optimize(
        _score_fn(a_star, b_star, calls), 7, "cpu"
    )
    assert calls == [(7, 32, 6)] * 4


def test_actions_in_box_binary_exact():
    a_star, b_star = _problem(16)
    # optimum outside the box for dims 0-1: clipping must keep actions in [-1, 1]
    a_star[:, :2] = 3.0
    cem = CEM(6, BINARY, iterations=3, samples=64, init_std=1.0)
    seen = []

    def score(actions):
        seen.append(actions)
        return _score_fn(a_star, b_star)(actions)

    actions, _ = cem.optimize(score, 16, "cpu", torch.Generator().manual_seed(0))
    for acts in [*seen, actions.unsqueeze(1)]:
        assert ((acts >= -1) & (acts <= 1)).all()
        assert ((acts[..., 4:] == 1.0) | (acts[..., 4:] == -1.0)).all()
    assert float(actions[:, :2].min()) > 0.9  # pushed to the boundary


def test_reproducible_with_seeded_generator():
    a_star, b_star = _problem(10)
    score = _score_fn(a_star, b_star)
    cem = CEM(6, BINARY)
    a1, s1 = cem.optimize(score, 10, "cpu", torch.Generator().manual_seed(42))
    a2, s2 = cem.optimize(score, 10, "cpu", torch.Generator().manual_seed(42))
    a3, _ = cem.optimize(score, 10, "cpu", torch.Generator().manual_seed(43))
    assert torch.equal(a1, a2) and torch.equal(s1, s2)
    assert not torch.equal(a1, a3)
    torch.manual_seed(5)
    g1, _ = cem.optimize(score, 10, "cpu")
    torch.manual_seed(5)
    g2, _ = cem.optimize(score, 10, "cpu")
    assert torch.equal(g1, g2)


def test_all_continuous_and_all_binary():
    target = torch.tensor([[0.5, -0.25]])
    actions, _ = CEM(2, iterations=3, samples=256).optimize(
        lambda a: -(a - target.unsqueeze(1)).pow(2).sum(-1),
        1,
        "cpu",
        torch.Generator().manual_seed(0),
    )
    assert float((actions - target).norm()) < 0.05
    b_star = torch.tensor([[1.0, -1.0, 1.0]])
    actions, scores = CEM(3, (0, 1, 2), iterations=2, samples=64).optimize(
        lambda a: (a == b_star.unsqueeze(1)).to(a.dtype).sum(-1),
        1,
        "cpu",
        torch.Generator().manual_seed(0),
    )
    assert torch.equal(actions, b_star) and float(scores[0]) == 3.0


def test_nan_scores_rank_last():
    def score(actions):
        out = -actions[..., 0].abs()
        out[:, ::2] = float("nan")
        return out

    actions, scores = CEM(1, samples=16).optimize(score, 3, "cpu", torch.Generator().manual_seed(0))
    assert torch.isfinite(scores).all()


def test_float64_and_pickle():
    cem = CEM(6, BINARY)
    clone = pickle.loads(pickle.dumps(cem))
    assert repr(clone) == repr(cem)
    a_star, b_star = _problem(4)
    actions, _ = clone.optimize(
        lambda a: _score_fn(a_star.double(), b_star.double())(a), 4, "cpu", dtype=torch.float64
    )
    assert actions.dtype == torch.float64


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(action_dim=0), "action_dim"),
        (dict(action_dim=6, elites=65), "elites"),
        (dict(action_dim=6, elites=0), "elites"),
        (dict(action_dim=6, iterations=0), "iterations"),
        (dict(action_dim=6, samples=0), "samples"),
        (dict(action_dim=6, binary_dims=(6,)), "out of range"),
        (dict(action_dim=6, binary_dims=(-1,)), "out of range"),
        (dict(action_dim=6, binary_dims=(4, 4)), "duplicates"),
        (dict(action_dim=6, binary_dims=(4.0,)), "integers"),
        (dict(action_dim=6, binary_dims=5), "iterable"),
        (dict(action_dim=6, init_std=0.0), "init_std"),
        (dict(action_dim=6, min_std=-0.1), "min_std"),
        (dict(action_dim=6, iterations=2.0), "iterations"),
    ],
)
def test_bad_constructor_args(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CEM(**kwargs)


def test_bad_optimize_args():
    cem = CEM(6, BINARY, samples=8, elites=2)
    with pytest.raises(ValueError, match="batch_size"):
        cem.optimize(lambda a: a.sum(-1), 0, "cpu")
    with pytest.raises(ValueError, match=r"\(3, 8\)"):
        cem.optimize(lambda a: a.sum(), 3, "cpu")
    with pytest.raises(ValueError, match="callable"):
        cem.optimize(None, 3, "cpu")
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="generator"):
            cem.optimize(lambda a: a.sum(-1), 3, "cuda", torch.Generator())


def test_random_actions():
    gen = torch.Generator().manual_seed(0)
    acts = random_actions(4000, 6, BINARY, gen)
    assert acts.shape == (4000, 6) and acts.dtype == torch.float32
    assert ((acts >= -1) & (acts <= 1)).all()
    assert ((acts[:, 4:] == 1) | (acts[:, 4:] == -1)).all()
    assert float((acts[:, 4:] > 0).float().mean()) == pytest.approx(0.5, abs=0.03)
    assert float(acts[:, :4].mean()) == pytest.approx(0.0, abs=0.03)
    assert float(acts[:, :4].abs().mean()) == pytest.approx(0.5, abs=0.03)  # uniform on [-1, 1]
    again = random_actions(4000, 6, BINARY, torch.Generator().manual_seed(0))
    assert torch.equal(acts, again)
    with pytest.raises(ValueError, match="out of range"):
        random_actions(2, 3, (3,))


def test_binary_dims_in_the_middle_keep_their_columns():
    # layout [c, b, c, b, c]: sampling reorders internally, actions must come back in this layout
    c_star = torch.tensor([[0.6, -0.4, 0.2]])
    b_star = torch.tensor([[-1.0, 1.0]])
    seen = []

    def score(actions):
        seen.append(actions)
        cont = actions[..., [0, 2, 4]]
        match = (actions[..., [1, 3]] == b_star.unsqueeze(1)).all(-1)
        return -(cont - c_star.unsqueeze(1)).pow(2).sum(-1) + BONUS * match.to(actions.dtype)

    cem = CEM(5, [3, 1], iterations=3, samples=256)
    assert cem.binary_dims == (1, 3) and cem.continuous_dims == (0, 2, 4)
    actions, scores = cem.optimize(score, 1, "cpu", torch.Generator().manual_seed(0))
    for acts in seen:
        assert ((acts[..., [1, 3]] == 1) | (acts[..., [1, 3]] == -1)).all()
        assert not ((acts[..., [0, 2, 4]] == 1) | (acts[..., [0, 2, 4]] == -1)).all()
    assert torch.equal(actions[:, [1, 3]], b_star)
    assert float((actions[:, [0, 2, 4]] - c_star).norm()) < 0.1
    torch.testing.assert_close(scores, score(actions.unsqueeze(1))[:, 0])
