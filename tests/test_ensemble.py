"""``policy_kwargs={"n_critics": K}``: K whole critics that take turns in training, each towards
its own targets, and act on the mean of their scores ψ."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_q2opt import Q2Opt
from sb3_q2opt.ensemble import CriticEnsemble, checkpoint_files, ensemble_of, member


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
        policy.set_acting_critic(member(single, k))
        alone.append(policy.score_actions(obs, actions))
        policy.set_acting_critic(single)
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


def _saved(env, tmp_path, name, **kwargs):
    """A model with θ, θ̄1 and θ̄2 apart (a few gradient steps), saved as ``name``."""
    model = _model(env, **{"variant": "q2f", "n_critics": 1, "target_lag": 2, **kwargs})
    _fill(model, env)
    model.train(3, batch_size=8)
    model.save(tmp_path / name)
    return model, tmp_path / name


@pytest.mark.parametrize("variant", ["qtopt", "q2f"])
def test_saved_models_become_one_ensemble_that_acts_on_their_mean_score_and_saves(
    reach_env, tmp_path, variant
):
    env = reach_env(max_steps=2)
    one, first = _saved(env, tmp_path, "a.zip", variant=variant, seed=0)
    two, second = _saved(env, tmp_path, "b.zip", variant=variant, seed=1, n_critics=2)
    model = ensemble_of([first, second], device="cpu")
    policy = model.policy
    assert policy.n_critics == 3 and model.policy_kwargs["n_critics"] == 3  # two's 2 members
    sources = [one.policy, *(two.policy for _ in range(2))]
    for k, source in enumerate(sources):  # each member is a saved critic, θ, θ̄1 and θ̄2 alike
        for name in ("critic", "critic_target1", "critic_target2"):
            theirs = member(getattr(source, name), k - 1 if k else 0)
            assert _same(_params(member(getattr(policy, name), k)), _params(theirs)), (k, name)
    assert not _same(_params(member(policy.critic, 0)), _params(member(policy.critic_target2, 0)))
    assert model.num_timesteps == two.num_timesteps and model.seed == two.seed  # the last's

    obs, _ = env.reset(seed=2)
    actions = np.random.default_rng(1).uniform(-1, 1, (6, env.action_space.shape[0]))
    one.policy.cem_seed = model.policy.cem_seed  # q2f: the same levels τ'' as the ensemble's
    alone = [m.policy.score_actions(obs, actions) for m in (one, two)]
    weights = np.array([1, 2])[:, None] / 3  # every critic counts once: two's ψ is 2 members'
    np.testing.assert_allclose(
        policy.score_actions(obs, actions), (weights * alone).sum(0), rtol=1e-5, atol=1e-6
    )

    model.save(tmp_path / "ensemble.zip")  # a model as any other: Q2Opt.load takes it
    loaded = Q2Opt.load(tmp_path / "ensemble.zip", device="cpu")
    assert loaded.policy.n_critics == 3
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(
            loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
        )
    # two copies of one critic act as that critic does, action for action
    twins, alone = ensemble_of([first, first], device="cpu"), Q2Opt.load(first, device="cpu")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(
            twins.predict(obs, deterministic=True)[0],
            alone.predict(obs, deterministic=True)[0],
            atol=1e-6,
        )


def test_models_that_cannot_join_one_ensemble_are_refused_in_one_line(reach_env, tmp_path):
    env = reach_env(max_steps=2)
    _, q2f = _saved(env, tmp_path, "q2f.zip")
    _, qtopt = _saved(env, tmp_path, "qtopt.zip", variant="qtopt")
    _, online = _saved(env, tmp_path, "online.zip", acting_critic="online")
    wide = tmp_path / "wide.zip"
    _model(reach_env(max_steps=2, image=8), n_critics=1).save(wide)
    _, big = _saved(env, tmp_path, "big.zip", policy_kwargs={"net_arch": [32]})
    junk = tmp_path / "junk.zip"
    junk.write_text("not a model")
    cases = [
        ([q2f], "at least two saved models, got 1"),
        ([junk, q2f], "cannot load .*junk.zip: the file .*junk.zip wasn't a zip-file"),
        ([q2f, tmp_path / "none.zip"], "cannot load .*none.zip: "),
        ([qtopt, q2f], "cannot join an ensemble with one another"),
        ([online, q2f], "acts with acting_critic='online', q2f.zip with 'average'"),
        ([wide, q2f], "wide.zip has another observation space than q2f.zip"),
        ([big, q2f], "big.zip has another network than q2f.zip"),
    ]
    for paths, message in cases:
        with pytest.raises(ValueError, match=message) as err:
            ensemble_of(paths, device="cpu")
        assert "\n" not in str(err.value)


def test_checkpoint_files_are_sb3_checkpoints_in_env_step_order(tmp_path):
    for name in (
        "rl_model_10000_steps.zip",
        "rl_model_5000_steps.zip",  # before 10000 though after it as a string
        "rl_model_2500_steps.zip",
        "rl_model_replay_buffer_10000_steps.pkl",  # not a model
        "other_7_steps.zip",  # another prefix
        "rl_model_x_steps.zip",  # not SB3's name
    ):
        (tmp_path / name).write_text("")
    assert checkpoint_files(tmp_path, start=5000, prefix="rl_model") == [
        (5000, tmp_path / "rl_model_5000_steps.zip"),
        (10000, tmp_path / "rl_model_10000_steps.zip"),
    ]
    with pytest.raises(ValueError, match="several runs \\(prefixes other, rl_model\\)"):
        checkpoint_files(tmp_path)  # which run's? say so
    assert [n for n, _ in checkpoint_files(tmp_path, prefix="rl_model")] == [2500, 5000, 10000]
    assert [n for n, _ in checkpoint_files(tmp_path, prefix="other")] == [7]
    (tmp_path / "other_7_steps.zip").unlink()
    assert [n for n, _ in checkpoint_files(tmp_path)] == [2500, 5000, 10000]  # the one run's
    assert checkpoint_files(tmp_path / "missing") == []


def test_the_ensemble_command_saves_a_model_that_eval_takes(reach_env, tmp_path, capsys):
    from q2opt import cli

    env = reach_env(max_steps=2)
    run = tmp_path / "checkpoints"
    run.mkdir()
    for steps in (5, 7, 9):
        _saved(env, run, f"rl_model_{steps}_steps.zip", seed=steps)
    out = tmp_path / "ensemble"
    assert cli.main(["ensemble", str(run), "--from", "6", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"saved {out}.zip: 2 critics from 2 models" in printed
    assert Q2Opt.load(f"{out}.zip", device="cpu").policy.n_critics == 2
    argv = ["eval", f"{out}.zip", "--env", "sb3_q2opt/Reach-v0", "--episodes", "2"]
    assert cli.main(argv) == 0
    assert "success rate" in capsys.readouterr().out

    first = run / "rl_model_5_steps.zip"
    bad = [
        ([str(run), "--from", "10"], "holds no checkpoint (<prefix>_<steps>_steps.zip) from 10"),
        ([str(run), "--prefix", "q2opt"], "holds no checkpoint (q2opt_<steps>_steps.zip) from 0"),
        ([str(tmp_path / "none.zip"), str(first)], "no such model file or checkpoint folder"),
        ([str(run), "--out", str(first)], "is one of the models it is built from"),
        ([str(first)], "at least two saved models, got 1"),
        ([str(run), "--from", "-1"], "--from must be >= 0 env steps, got -1"),
    ]
    before = first.read_bytes()
    for args, message in bad:
        out_args = [] if "--out" in args else ["--out", str(tmp_path / "x.zip")]
        assert cli.main(["ensemble", *args, *out_args]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (args, err)
    assert first.read_bytes() == before and not (tmp_path / "x.zip").exists()
