"""save / load of every variant (online + both targets, CEM and risk settings), replay buffers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch as th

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
def test_save_load_gives_identical_deterministic_actions(variant, risk, tmp_path, reach_env, fast):
    model = Q2Opt(
        "MlpPolicy",
        reach_env(),
        variant=variant,
        risk=risk,
        **{**fast, "target_lag": 7, "tau": 0.3, "cem_iterations": 3},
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

    loaded = Q2Opt.load(tmp_path / "m.zip", env=reach_env())
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    q = loaded.policy
    for name in ("critic", "critic_target1", "critic_target2"):
        a, b = _state(getattr(p, name)), _state(getattr(q, name))
        assert a.keys() == b.keys()
        for k in a:
            th.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert (loaded.variant, loaded.risk) == (variant, risk)
    assert (q.cem_config.iterations, q.cem_config.samples, q.cem_config.elites) == (3, 8, 2)
    assert (loaded.cem_iterations, loaded.cem_samples, loaded.cem_elites) == (3, 8, 2)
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


def test_policy_tau_sampling_survives_save_load(tmp_path, reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), policy_tau_sampling="uniform", **fast)
    assert model.policy.selector.tau_sampling == "uniform"
    obs = np.zeros((2, 3), np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "u.zip")
    loaded = Q2Opt.load(tmp_path / "u.zip")
    assert loaded.policy_tau_sampling == "uniform"
    assert loaded.policy.selector.tau_sampling == "uniform"
    assert loaded.bellman.selector is loaded.policy.selector  # the targets' argmax too
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    assert Q2Opt("MlpPolicy", reach_env(), **fast).policy.selector.tau_sampling == "stratified"


def test_callable_risk_survives_save_load(tmp_path, reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), risk=lambda t: t**2, **fast)
    obs = np.zeros((2, 3), np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "c.zip")
    loaded = Q2Opt.load(tmp_path / "c.zip")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    taus = th.tensor([[0.5, 0.2]])
    th.testing.assert_close(loaded.policy.selector.distortion(taus), taus**2)


def test_replay_buffer_round_trip(tmp_path, reach_env, fast):
    model = Q2Opt("CnnPolicy", reach_env(image=40), **fast)
    model.learn(25)
    model.save_replay_buffer(tmp_path / "buf.pkl")
    other = Q2Opt("CnnPolicy", reach_env(image=40), **fast)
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


FIXTURES = Path(__file__).resolve().parent / "fixtures" / "models_v0_1"
OLD_MODELS = sorted(p.stem for p in FIXTURES.glob("*.zip"))


def test_the_old_fixture_models_are_there():
    assert OLD_MODELS == ["q2f_mlp_wang", "q2f_multiinput", "q2r_cnn", "q2r_mlp_cvar", "qtopt_mlp"]


@pytest.mark.parametrize("name", OLD_MODELS)
def test_models_saved_before_the_restructuring_load_and_act_the_same(name):
    # saved by tests/fixtures/models_v0_1/make_fixtures.py with the code of commit d23b816
    expected = np.load(FIXTURES / "expected_actions.npz")
    keys = [k for k in expected.files if k.startswith(f"{name}/obs")]
    if keys == [f"{name}/obs"]:
        obs = expected[f"{name}/obs"]
    else:
        obs = {k.rsplit("/", 1)[1]: expected[k] for k in keys}
    model = Q2Opt.load(FIXTURES / f"{name}.zip", device="cpu")
    actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, expected[f"{name}/actions"])
    # their CEM settings come back from the old attribute layout
    assert (model.cem.samples, model.cem.elites) == (16, 3)
    assert model.policy.cem_config == model.cem


def test_exploration_settings_survive_save_load(tmp_path, reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), **fast, random_binary_probs=0.05, exploration_mix=0.25)
    model.save(tmp_path / "m.zip")
    loaded = Q2Opt.load(tmp_path / "m.zip", env=reach_env())
    assert tuple(loaded.random_binary_probs) == (0.05,) and loaded.exploration_mix == 0.25
    assert loaded._exploration.mix == 0.25 and loaded._exploration.binary_probs.tolist() == [0.05]


def test_acting_critic_survives_save_load_and_older_models_act_with_theta(
    tmp_path, reach_env, fast
):
    from sb3_q2opt.q2opt import _settle_policy_kwargs

    model = Q2Opt("MlpPolicy", reach_env(), acting_critic="average", **fast)
    model.learn(40)  # θ̄1 moves away from θ
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 3)).astype(np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "a.zip")
    loaded = Q2Opt.load(tmp_path / "a.zip")
    assert loaded.acting_critic == "average" and loaded.policy.acting_critic is not None
    assert loaded.policy.acting_critic is loaded.policy.critic_target1
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    # chosen at load time, the rest of the CEM settings as saved
    theta = Q2Opt.load(tmp_path / "a.zip", acting_critic="online")
    assert theta.policy.acting_critic is theta.policy.critic
    assert theta.cem == replace(loaded.cem, acting_critic="online")
    # a model whose CEM settings were saved before the field existed acted with θ, and still does
    object.__delattr__(loaded.cem, "acting_critic")
    _settle_policy_kwargs(loaded)
    assert loaded.cem.acting_critic == "online"
    for name in OLD_MODELS[:1]:
        assert Q2Opt.load(FIXTURES / f"{name}.zip", device="cpu").cem.acting_critic == "online"


def _buffer_rows(buf) -> dict[str, np.ndarray]:
    """The filled rows of every per-transition array of a replay buffer, by name."""
    from sb3_q2opt.replay_io import filled_rows

    n = filled_rows(buf)
    out = {}
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        value = getattr(buf, name, None)
        if isinstance(value, dict):
            out.update({f"{name}.{k}": v[:n] for k, v in value.items()})
        elif value is not None:
            out[name] = value[:n]
    return out


@pytest.mark.parametrize(
    ("policy", "env_kwargs", "steps", "capacity"),
    [
        ("CnnPolicy", {"image": 40}, 25, 200),  # optimize_memory_usage: s' of the last at pos
        ("MultiInputPolicy", {"image": 40, "dict_obs": True}, 25, 200),
        ("MultiInputPolicy", {"image": 40, "dict_obs": True}, 70, 60),  # wrapped around: full
    ],
    ids=["box", "dict", "dict-full"],
)
def test_saved_replay_holds_only_its_filled_rows(
    policy, env_kwargs, steps, capacity, tmp_path, reach_env, fast
):
    from stable_baselines3.common.save_util import save_to_pkl

    settings = {**fast, "buffer_size": capacity}
    model = Q2Opt(policy, reach_env(**env_kwargs), **settings)
    model.learn(steps)
    model.save_replay_buffer(tmp_path / "compact.pkl")
    save_to_pkl(tmp_path / "whole.pkl", model.replay_buffer)  # SB3's own format
    compact_size = (tmp_path / "compact.pkl").stat().st_size
    whole_size = (tmp_path / "whole.pkl").stat().st_size
    if steps < capacity:
        assert compact_size < 0.3 * whole_size
    a = model.replay_buffer
    for name in ("compact.pkl", "whole.pkl"):  # both formats load into a model of that shape
        other = Q2Opt(policy, reach_env(**env_kwargs), **settings)
        other.load_replay_buffer(tmp_path / name)
        b = other.replay_buffer
        assert (
            (b.pos, b.full, b.buffer_size)
            == (a.pos, a.full, a.buffer_size)
            == (steps % capacity, steps >= capacity, capacity)
        )
        assert not hasattr(b, "_q2opt_saved_rows")
        rows_a, rows_b = _buffer_rows(a), _buffer_rows(b)
        assert rows_a.keys() == rows_b.keys()
        for key, value in rows_a.items():
            np.testing.assert_array_equal(rows_b[key], value, err_msg=key)
            assert rows_b[key].dtype == value.dtype
        for value in (b.observations, b.actions):  # padded back to the capacity
            for v in value.values() if isinstance(value, dict) else [value]:
                assert len(v) == capacity
        other.learn(5, reset_num_timesteps=False)  # and it keeps filling and learning
        assert b.pos == (steps + 5) % capacity
    # saving did not touch the model's own buffer
    assert len(a.actions) == capacity and not hasattr(a, "_q2opt_saved_rows")


def test_a_damaged_compact_replay_file_says_so(tmp_path, reach_env, fast):
    from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

    model = Q2Opt("MlpPolicy", reach_env(), **fast)
    model.learn(20)
    model.save_replay_buffer(tmp_path / "buf.pkl")
    saved = load_from_pkl(tmp_path / "buf.pkl")
    saved.pos += 10  # rows and counters disagree
    save_to_pkl(tmp_path / "bad.pkl", saved)
    with pytest.raises(ValueError, match=r"replay buffer is inconsistent: an array holds \d+ rows"):
        model.load_replay_buffer(tmp_path / "bad.pkl")


def test_a_film_critic_survives_save_load(tmp_path, reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), policy_kwargs={"action_merge": "film"}, **fast)
    model.learn(30)
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 3)).astype(np.float32)
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "film.zip")
    loaded = Q2Opt.load(tmp_path / "film.zip")
    assert loaded.policy.critic.net_args["action_merge"] == "film"
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    for name in ("critic", "critic_target1", "critic_target2"):
        a, b = getattr(model.policy, name), getattr(loaded.policy, name)
        for (k, v), (k2, v2) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
            assert k == k2 and th.equal(v, v2)
