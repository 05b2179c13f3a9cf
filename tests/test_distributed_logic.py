"""The distributed roles without Ray: the rate limiter, the replay, the roles, the inline driver."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch as th
from conftest import FAST, REACH_ID
from gymnasium import spaces

from sb3_q2opt import Q2Opt
from sb3_q2opt.distributed import (
    Collector,
    DistributedQ2Opt,
    EnvSpec,
    EpisodeRecord,
    EpisodeReplay,
    Learner,
    SampleToInsertRatio,
    Updater,
)
from sb3_q2opt.distributed.progress import RunProgress
from sb3_q2opt.distributed.replay import to_samples
from sb3_q2opt.distributed.wire import small

SETTINGS = {k: v for k, v in FAST.items() if k != "seed"}


# ------------------------------------------------------------------ rate limiter


@pytest.mark.parametrize("spi,batch,episode", [(64.0, 64, 20), (8.0, 32, 5), (0.5, 4, 3)])
def test_rate_limiter_holds_its_bounds_and_never_blocks_both_ways(spi, batch, episode):
    rng = np.random.default_rng(0)
    lim = SampleToInsertRatio(spi, min_size_to_sample=50, max_insert=episode, max_sample=batch)
    low = lim.centre - lim.error_buffer
    high = lim.centre + lim.error_buffer + (episode - 1) * spi  # an admitted episode may overshoot
    for _ in range(5000):
        can_insert, can_sample = lim.can_insert(), lim.can_sample(batch)
        assert can_insert or can_sample, "deadlock"
        # a random interleaving of whatever is allowed
        if can_insert and (not can_sample or rng.random() < 0.5):
            lim.insert(int(rng.integers(1, episode + 1)))
        else:
            lim.sample(batch)
        if lim.inserted >= lim.min_size_to_sample:
            assert low - batch < lim.diff <= high
    assert lim.sampled / lim.inserted == pytest.approx(spi, rel=0.2)


def test_rate_limiter_refuses_settings_that_can_deadlock_or_make_no_sense():
    with pytest.raises(ValueError, match="can deadlock"):
        SampleToInsertRatio(64.0, min_size_to_sample=10, error_buffer=10.0, max_sample=64)
    for bad in (0, -1.0, float("inf"), "2", True):
        with pytest.raises(ValueError, match="samples_per_insert"):
            SampleToInsertRatio(bad)
    with pytest.raises(ValueError, match="min_size_to_sample"):
        SampleToInsertRatio(1.0, min_size_to_sample=0)


def test_rate_limiter_lets_nothing_sample_before_min_size():
    lim = SampleToInsertRatio(4.0, min_size_to_sample=10, max_sample=2)
    for _ in range(9):
        assert lim.can_insert() and not lim.can_sample(1)
        lim.insert(1)
    lim.insert(1)
    assert lim.can_sample(2)


# ------------------------------------------------------------------ replay


def _episode(eid, n, dict_obs=False, value=0.0):
    frames = np.full((n + 1, 3, 4, 4), value, np.float32) + np.arange(n + 1)[:, None, None, None]
    obs = {"image": frames, "state": frames[:, 0, 0, :2]} if dict_obs else frames
    dones = np.zeros(n, np.float32)
    dones[-1] = 1.0
    return EpisodeRecord(
        eid,
        obs,
        np.zeros((n, 2), np.float32),
        np.arange(n, dtype=np.float32),
        dones,
        np.zeros(n, np.float32),
    )


def test_replay_adds_each_episode_id_once_and_drops_the_oldest():
    replay = EpisodeReplay(capacity=10)
    assert replay.add_episode(_episode((0, 0, 0), 4))
    assert not replay.add_episode(_episode((0, 0, 0), 4))  # a re-send counts once
    assert replay.add_episode(_episode((1, 0, 0), 4))
    assert replay.add_episode(_episode((0, 1, 0), 4))  # a new incarnation is a new episode
    assert replay.size == 8 and replay.inserted == 12  # the first was dropped
    assert not replay.add_episode(_episode((0, 0, 0), 4))  # dropped ids stay seen
    with pytest.raises(ValueError, match="need T \\+ 1"):
        bad = _episode((5, 0, 0), 3)
        bad.observations = bad.observations[:3]
        replay.add_episode(bad)


@pytest.mark.parametrize("dict_obs", [False, True])
def test_replay_transitions_pair_frame_t_with_frame_t_plus_1(dict_obs):
    replay = EpisodeReplay(capacity=100)
    for i in range(5):
        replay.add_episode(_episode((i, 0, 0), 3 + i, dict_obs, value=100.0 * i))
    batch = replay.sample(256, np.random.default_rng(0))
    obs, nxt = batch["observations"], batch["next_observations"]
    img, nimg = (obs["image"], nxt["image"]) if dict_obs else (obs, nxt)
    np.testing.assert_array_equal(nimg - img, np.ones_like(img))
    t = img[:, 0, 0, 0] % 100  # frame index = reward index of the transition
    np.testing.assert_array_equal(batch["rewards"].ravel(), t)
    samples = to_samples(batch)
    assert samples.rewards.shape == (256, 1) and samples.dones.shape == (256, 1)


# ------------------------------------------------------------------ roles


def test_updater_targets_equal_the_bellman_updater_bit_for_bit():
    spec = EnvSpec(REACH_ID, {"max_steps": 3}).probe()
    settings = {**SETTINGS, "variant": "q2f"}
    learner = Learner(spec, "MlpPolicy", settings, seed=0)
    updater = Updater(spec, "MlpPolicy", settings, seed=5)
    collector = Collector(spec, "MlpPolicy", settings, seed=0)
    weights = learner.initial_weights()
    updater.set_weights(weights)
    replay = EpisodeReplay(100)
    while replay.size < 32:
        for ep in collector.run_episodes(2, 0):
            replay.add_episode(ep)
    batch = replay.sample(16, np.random.default_rng(0))
    labelled = updater.label(batch)
    samples = to_samples(batch)
    policy = learner.model.policy
    expected = learner.model.bellman.targets(
        samples.rewards,
        samples.dones,
        samples.next_observations,
        policy.critic_target1,
        policy.critic_target2,
        generator=th.Generator().manual_seed(5),
    )
    assert th.equal(th.as_tensor(labelled["targets"]), expected)
    loss = learner.fit(labelled)
    assert np.isfinite(loss) and learner.gradient_steps == 1


def test_collector_episodes_have_unique_ids_and_scaled_binary_actions():
    spec = EnvSpec(REACH_ID, {"max_steps": 3}).probe()
    collector = Collector(spec, "MlpPolicy", SETTINGS, index=2, incarnation=1, seed=0)
    episodes = collector.run_episodes(5, 0) + collector.run_episodes(3, 10_000)
    ids = [e.episode_id for e in episodes]
    assert ids == [(2, 1, n) for n in range(8)]
    for e in episodes:
        assert 1 <= len(e) <= 3 and e.dones[-1] == 1.0
        assert set(np.unique(e.actions[:, 2])) <= {-1.0, 1.0}  # the terminate dim as stored
        assert len(e.observations) == len(e) + 1


def test_env_spec_and_replay_settings_pickle_small_at_472_px():
    # Ray puts constructor arguments above 100 kB into the object store, where a restarting
    # actor can lose them (ray-project/ray#53727): the spaces travel as descriptions
    image = spaces.Box(0, 255, (472, 472, 3), np.uint8)
    obs = spaces.Dict(image=image, state=spaces.Box(0.0, np.array([1, 1, 0.3, 20], np.float32)))
    spec = EnvSpec("BinGrasp-v1", {"image_size": 472}, obs, spaces.Box(-1, 1, (6,)), (4, 5), 20)
    assert len(pickle.dumps(image)) > 1_000_000  # what a space costs as it is
    back = pickle.loads(pickle.dumps(spec))
    assert len(pickle.dumps(spec)) < 10_000 and back == spec and back.observation_space == obs
    transposed = spaces.Box(0, 255, (3, 472, 472), np.uint8)
    replay_args = (100, {"database": {"spaces": [obs, transposed]}}, None)
    again = pickle.loads(pickle.dumps(small(replay_args)))
    assert len(pickle.dumps(small(replay_args))) < 10_000
    assert again[2] is None and again[1]["database"]["spaces"] == [obs, transposed]
    assert spec.observation_space is obs  # pickling changed nothing here


def test_the_rate_limiter_slack_is_one_episode_of_the_envs_own_step_limit():
    # Reach (like BinGrasp) registers no TimeLimit and ends its episodes itself at max_steps
    spec = EnvSpec(REACH_ID, {"max_steps": 3}).probe()
    assert spec.max_episode_steps is None and spec.episode_limit == 3
    kwargs = {"max_steps": 3}
    run = DistributedQ2Opt("MlpPolicy", REACH_ID, env_kwargs=kwargs, inline=True, **SETTINGS)
    assert run.limiter.max_insert == 3
    limited = EnvSpec(REACH_ID, {"max_steps": 30, "max_episode_steps": 5}).probe()
    assert limited.max_episode_steps == 5 and limited.episode_limit == 5


def test_env_spec_refuses_an_unknown_id_at_the_start():
    with pytest.raises(ValueError, match="NoSuchEnv-v0"):
        EnvSpec("NoSuchEnv-v0").probe()


def test_bad_counts_get_one_clear_error():
    for key in ("collectors", "bellman_updaters", "weight_sync_steps"):
        for bad in (0, -2, 1.5):
            with pytest.raises(ValueError, match=key):
                DistributedQ2Opt("MlpPolicy", REACH_ID, inline=True, **{key: bad}, **SETTINGS)
    with pytest.raises(ValueError, match="inline runs one collector"):
        DistributedQ2Opt("MlpPolicy", REACH_ID, inline=True, collectors=2, **SETTINGS)
    with pytest.raises(ValueError, match="registered env id"):
        DistributedQ2Opt("MlpPolicy", object(), inline=True, **SETTINGS)
    with pytest.raises(ValueError, match="sb3_q2opt/NoSuch-v0"):
        DistributedQ2Opt("MlpPolicy", "sb3_q2opt/NoSuch-v0", inline=True, **SETTINGS)


# ------------------------------------------------------------------ inline driver


#: env steps of an inline run: enough for hundreds of gradient steps and several weight syncs
INLINE_STEPS = 150


def _inline(seed, **learn_kwargs):
    run = DistributedQ2Opt(
        "MlpPolicy",
        REACH_ID,
        env_kwargs={"max_steps": 2},
        inline=True,
        variant="q2r",
        weight_sync_steps=5,
        seed=seed,
        **SETTINGS,
    )
    return run, run.learn(INLINE_STEPS, log_interval=1e9, **learn_kwargs)


def test_inline_run_is_reproducible_and_returns_an_ordinary_model(tmp_path):
    run, model = _inline(3)
    _, again = _inline(3)
    a_state, b_state = model.policy.state_dict(), again.policy.state_dict()
    for a, b in zip(a_state.values(), b_state.values(), strict=True):
        assert th.equal(a, b)
    assert run.num_timesteps >= INLINE_STEPS and model.num_timesteps == run.num_timesteps
    spi = run.limiter.sampled / run.limiter.inserted
    assert model._n_updates > 0 and spi <= run.limiter.samples_per_insert * 1.5
    model.save(tmp_path / "m")
    loaded = Q2Opt.load(tmp_path / "m")
    obs = np.zeros((4, 3), np.float32)
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    assert loaded.buffer_size == SETTINGS["buffer_size"]


# ------------------------------------------------------------------ live progress

#: what every progress line names (the issue's live numbers)
LINE_FIELDS = ("env steps/s", "gradient steps/s", "samples/insert", "weights lag", "restarts")
VALUES = {
    "env_steps_per_s": 12.3,
    "gradient_steps_per_s": 9.8,
    "samples_per_insert": 63.2,
    "collector_weights_lag": 1,
    "updater_weights_lag": 0.5,
    "restarts": 2,
    "episodes": 25,
    "success_rate": 0.24,
}


def test_progress_lines_come_at_the_interval_and_at_the_end():
    now = [0.0]
    lines: list[str] = []
    progress = RunProgress(
        3000, "env steps", write=lines.append, every_s=30.0, clock=lambda: now[0]
    )
    assert not progress.due()
    progress.update(100, VALUES)
    assert lines == []  # not due yet
    now[0] = 41.0
    assert progress.due()
    progress.update(500, VALUES)
    assert lines == [
        "DistributedQ2Opt: 500/3000 env steps (17%), 12.3 env steps/s, 9.8 gradient steps/s, "
        "samples/insert 63.2, weights lag collectors 1 updaters 0.5, restarts 2, 25 episodes, "
        "success 0.24, 41 s"
    ]
    progress.close({**VALUES, "restarts": 3})  # a last line at the end, whenever it comes
    assert len(lines) == 2 and "restarts 3" in lines[1]


def test_progress_bar_is_tqdm_rich_with_the_runs_numbers(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # rich's width off a terminal
    progress = RunProgress(100, "env steps", bar=True)
    progress.update(40, VALUES)
    progress.close()
    out = capsys.readouterr().out
    for part in ("9.8 grad/s", "spi 63.2", "lag 1/0.5", "restarts 2", "40/100", "step/s"):
        assert part in out


def test_inline_run_prints_progress_lines_with_the_named_numbers():
    lines: list[str] = []
    run, _ = _inline(0, progress_lines=lines.append)
    assert lines and lines[-1].startswith(
        f"DistributedQ2Opt: {run.num_timesteps}/{INLINE_STEPS} env steps"
    )
    for field in LINE_FIELDS:
        assert field in lines[-1]


def test_a_collector_rebuilds_its_env_every_n_episodes():
    spec = EnvSpec(REACH_ID, {"max_steps": 2}).probe()
    collector = Collector(spec, "MlpPolicy", SETTINGS, seed=0, rebuild_every=2)
    first_env = collector.model.env
    episodes = [e for _ in range(5) for e in collector.run_episodes(1, 0)]
    assert collector.rebuilds == 2 and collector.model.env is not first_env
    assert [e.episode_id[2] for e in episodes] == list(range(5))
    collector.close()


def test_without_ray_the_distributed_mode_says_how_to_install_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as where it is missing
    for name in ("sb3_q2opt.distributed.ray_driver", "sb3_q2opt.distributed.actors"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    with pytest.raises(ImportError, match=r"pip install 'q2opt\[ray\]'"):
        DistributedQ2Opt("MlpPolicy", REACH_ID, **SETTINGS)
    # inline needs no Ray
    DistributedQ2Opt("MlpPolicy", REACH_ID, inline=True, **SETTINGS)


@pytest.mark.parametrize("acting", ["online", "average"])
def test_a_collector_acts_with_the_published_network_its_acting_critic_names(acting):
    spec = EnvSpec(REACH_ID, {"max_steps": 3}).probe()
    settings = {**SETTINGS, "variant": "qtopt", "acting_critic": acting}
    learner = Learner(spec, "MlpPolicy", settings, seed=0)
    collector = Collector(spec, "MlpPolicy", settings, seed=1)
    with th.no_grad():  # θ and θ̄1 of the learner differ, as after training
        for p in learner.model.policy.critic_target1.parameters():
            p.add_(1.0)
    assert collector.set_weights(learner.weights())
    held = collector.model.policy.acting_critic.state_dict()
    source = (
        learner.model.policy.critic_target1 if acting == "average" else learner.model.policy.critic
    )
    for key, value in source.state_dict().items():
        assert th.equal(held[key], value)
