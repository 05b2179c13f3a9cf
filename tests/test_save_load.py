"""save / load of every variant (online + both targets, CEM and risk settings), replay buffers."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from test_q2opt import FAST, ReachEnv

from sb3_q2opt import Q2Opt

CASES = [
    ("qtopt", None),
    ("q2r", None),
    ("q2r", "cvar(0.4)"),
    ("q2f", None),
    ("q2f", "wang(-0.75)"),
    ("q2f", "norm(3)"),
]


def _state(net: th.nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


@pytest.mark.parametrize(("variant", "risk"), CASES, ids=[f"{v}-{r}" for v, r in CASES])
def test_save_load_gives_identical_deterministic_actions(variant, risk, tmp_path):
    model = Q2Opt(
        "MlpPolicy",
        ReachEnv(),
        variant=variant,
        risk=risk,
        **{**FAST, "target_lag": 7, "tau": 0.3, "cem_iterations": 3},
    )
    model.learn(30)  # 20 updates: θ, θ̄1 and θ̄2 all differ
    p = model.policy
    assert not th.equal(
        th.nn.utils.parameters_to_vector(p.critic_target1.parameters()),
        th.nn.utils.parameters_to_vector(p.critic_target2.parameters()),
    )
    obs = np.random.default_rng(0).uniform(-1, 1, (6, 3)).astype(np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "m.zip")

    loaded = Q2Opt.load(tmp_path / "m.zip", env=ReachEnv())
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    q = loaded.policy
    for name in ("critic", "critic_target1", "critic_target2"):
        a, b = _state(getattr(p, name)), _state(getattr(q, name))
        assert a.keys() == b.keys()
        for k in a:
            th.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert (loaded.variant, loaded.risk) == (variant, risk)
    assert (q.cem_iterations, q.cem_samples, q.cem_elites) == (3, 8, 2)
    assert (loaded.target_lag, loaded.tau, loaded.n_quantiles) == (7, 0.3, model.n_quantiles)
    assert q.binary_action_dims == (2,)
    if variant == "q2f" and risk is not None:
        assert q.selector.distortion.spec == risk
    if variant == "q2r" and risk is not None:
        th.testing.assert_close(q.selector.weights, p.selector.weights)
    # the optimizer state survives too, and training continues
    assert q.optimizer.state_dict()["state"].keys() == p.optimizer.state_dict()["state"].keys()
    loaded.learn(5, reset_num_timesteps=False)
    # loading without an env still predicts
    alone = Q2Opt.load(tmp_path / "m.zip")
    np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], before)


def test_policy_tau_sampling_survives_save_load(tmp_path):
    model = Q2Opt("MlpPolicy", ReachEnv(), policy_tau_sampling="uniform", **FAST)
    assert model.policy.selector.tau_sampling == "uniform"
    obs = np.zeros((2, 3), np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "u.zip")
    loaded = Q2Opt.load(tmp_path / "u.zip")
    assert loaded.policy_tau_sampling == "uniform"
    assert loaded.policy.selector.tau_sampling == "uniform"
    assert loaded.bellman.selector is loaded.policy.selector  # the targets' argmax too
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    assert Q2Opt("MlpPolicy", ReachEnv(), **FAST).policy.selector.tau_sampling == "stratified"


def test_callable_risk_survives_save_load(tmp_path):
    model = Q2Opt("MlpPolicy", ReachEnv(), risk=lambda t: t**2, **FAST)
    obs = np.zeros((2, 3), np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "c.zip")
    loaded = Q2Opt.load(tmp_path / "c.zip")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    taus = th.tensor([[0.5, 0.2]])
    th.testing.assert_close(loaded.policy.selector.distortion(taus), taus**2)


def test_replay_buffer_round_trip(tmp_path):
    model = Q2Opt("CnnPolicy", ReachEnv(image=40), **FAST)
    model.learn(25)
    model.save_replay_buffer(tmp_path / "buf.pkl")
    other = Q2Opt("CnnPolicy", ReachEnv(image=40), **FAST)
    other.load_replay_buffer(tmp_path / "buf.pkl")
    a, b = model.replay_buffer, other.replay_buffer
    assert b.pos == a.pos == 25 and b.optimize_memory_usage
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.dones, b.dones)
    assert b.observations.dtype == np.uint8
    other.learning_starts = 0
    other.learn(5, reset_num_timesteps=False)
    assert other._n_updates > 0
