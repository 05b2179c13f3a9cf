"""``policy_kwargs={"n_critics": K}``: K whole critics that take turns in training, each towards
its own targets, and act on the mean of their scores ψ."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_q2opt import Q2Opt
from sb3_q2opt.ensemble import CriticEnsemble, member


def _params(net) -> list[th.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def _same(a, b) -> bool:
    return all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def _model(env, variant="q2f", n_critics=3, **kwargs):
    settings = dict(
        buffer_size=500,
        learning_starts=0,
        exploration_steps=0,
        batch_size=8,
        seed=0,
        policy_kwargs={"n_critics": n_critics},
    )
    return Q2Opt("MlpPolicy", env, variant=variant, **{**settings, **kwargs})


def _fill(model, env, n=64):
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, []))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(n):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, reward, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
        model.replay_buffer.add(obs[None], nxt[None], action[None], [reward], [done], [{}])
        obs = env.reset()[0] if done else nxt


@pytest.mark.parametrize("variant", ["qtopt", "q2r", "q2f"])
def test_members_are_whole_critics_that_start_apart_and_act_on_their_mean_score(reach_env, variant):
    env = reach_env(max_steps=2)
    model = _model(env, variant)
    policy = model.policy
    for net in (policy.critic, policy.critic_target1, policy.critic_target2):
        assert isinstance(net, CriticEnsemble) and len(net) == 3
    first, second = (member(policy.critic, k) for k in (0, 1))
    assert first.features_extractor is not second.features_extractor
    assert not _same(_params(first), _params(second))  # their own initialisations
    assert _same(_params(policy.critic), _params(policy.critic_target1))  # targets start as θ

    obs, _ = env.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (5, env.action_space.shape[0]))
    together = policy.score_actions(obs, actions)
    alone = []
    for k in range(3):
        single = policy.acting_critic
        policy.critic_target1 = member(single, k)
        alone.append(policy.score_actions(obs, actions))
        policy.critic_target1 = single
    assert not np.allclose(alone[0], alone[1])
    np.testing.assert_allclose(together, np.mean(alone, axis=0), rtol=1e-5, atol=1e-6)


def test_members_take_turns_each_with_its_own_targets_and_lag(reach_env):
    env = reach_env(max_steps=2)
    model = _model(env, "q2r", n_critics=2, target_lag=2)
    _fill(model, env)
    policy = model.policy
    before = [
        _params(member(net, k)) for net in (policy.critic, policy.critic_target1) for k in (0, 1)
    ]
    assert model.training_member == 0
    model.train(1, batch_size=8)
    after = [
        _params(member(net, k)) for net in (policy.critic, policy.critic_target1) for k in (0, 1)
    ]
    # step 0 trained member 0 (θ and its Polyak θ̄1) and left member 1 alone
    assert not _same(before[0], after[0]) and _same(before[1], after[1])
    assert not _same(before[2], after[2]) and _same(before[3], after[3])
    assert model.training_member == 1
    model.train(1, batch_size=8)
    assert not _same(after[1], _params(member(policy.critic, 1)))
    # θ̄2 ← θ̄1 after each member's own second step (target_lag=2), i.e. gradient steps 3 and 4
    target2 = [_params(member(policy.critic_target2, k)) for k in (0, 1)]
    model.train(1, batch_size=8)
    assert _same(
        _params(member(policy.critic_target2, 0)), _params(member(policy.critic_target1, 0))
    )
    assert _same(_params(member(policy.critic_target2, 1)), target2[1])
    model.train(1, batch_size=8)
    assert _same(
        _params(member(policy.critic_target2, 1)), _params(member(policy.critic_target1, 1))
    )
    assert model._n_updates == 4


def test_an_ensemble_model_saves_and_loads_whole_and_one_critic_models_keep_their_layout(
    reach_env, tmp_path
):
    env = reach_env(max_steps=2)
    model = _model(env, "q2f", n_critics=2)
    _fill(model, env)
    model.train(3, batch_size=8)
    model.save(tmp_path / "ensemble.zip")
    loaded = Q2Opt.load(tmp_path / "ensemble.zip", env=env)
    assert loaded.policy.n_critics == 2 and isinstance(loaded.policy.critic, CriticEnsemble)
    for a, b in zip(
        model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True
    ):
        assert th.equal(a, b)
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )

    single = _model(env, "q2f", n_critics=1)
    assert not any("members" in key for key in single.policy.state_dict())
    assert "n_critics" not in single.policy._get_constructor_parameters()


@pytest.mark.parametrize("bad", [0, -1, 2.0, "3", True])
def test_a_bad_number_of_critics_is_one_line(reach_env, bad):
    with pytest.raises(ValueError, match="n_critics must be an int >= 1") as err:
        _model(reach_env(max_steps=2), n_critics=bad)
    assert "\n" not in str(err.value)


def test_members_of_another_variant_cannot_form_an_ensemble(reach_env):
    env = reach_env(max_steps=2)
    critics = [_model(env, v, n_critics=1).policy.critic for v in ("q2f", "qtopt")]
    with pytest.raises(ValueError, match="differ in"):
        CriticEnsemble(critics)
    with pytest.raises(ValueError, match="at least one critic"):
        CriticEnsemble([])
    with pytest.raises(IndexError, match="only member 0"):
        member(critics[0], 1)


def test_the_distributed_run_refuses_an_ensemble_in_one_line():
    from sb3_q2opt.distributed import DistributedQ2Opt

    with pytest.raises(ValueError, match="n_critics=3: the distributed run trains one critic"):
        DistributedQ2Opt("MlpPolicy", "Pendulum-v1", inline=True, policy_kwargs={"n_critics": 3})
