"""Tests of sb3_q2opt.datasets and sb3_q2opt.offline: Minari datasets, crash safety, export,
streaming sampler, offline RL.

Tiny envs defined here (importable by spawned workers as ``test_data:...``) keep the tests fast;
every dataset lives in a temporary ``MINARI_DATASETS_PATH``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_q2opt import Q2Opt, datasets
from sb3_q2opt import data as old_data  # the former module, a re-export
from sb3_q2opt.datasets import DatasetError, DatasetReplay
from sb3_q2opt.nstep import NStepBoxReplayBuffer
from sb3_q2opt.offline import learn_offline
from sb3_q2opt.rollout import stack_observations

TESTS_DIR = Path(__file__).resolve().parent
IMAGE_ID = "test_data:Q2DataTinyImage-v0"
BOX_ID = "test_data:Q2DataTinyBox-v0"
DICT_ID = "test_data:Q2DataTinyDict-v0"
# registered by importing this module only: a spawned worker must find the registering package
PLAIN_BOX_ID = "Q2DataTinyBoxPlain-v0"


class NoisyPolicy:
    """A named policy of TinyImageEnv: random actions from its own seed, terminating at step 3."""

    def __init__(self, env, seed=None):
        self.rng = np.random.default_rng(seed)
        self.action_space = env.action_space

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        t = 0 if state is None else state
        action = self.rng.uniform(-1, 1, 6).astype(np.float32)
        action[5] = 1.0 if t >= 2 else -1.0
        return action, t + 1


def _refuse(env, seed=None):
    raise ValueError("this controller needs a bigger image")


class TinyImageEnv(gym.Env):
    """uint8 (16, 16, 3) images, BinGrasp-like actions, rewards, infos and episode end.

    The episode ends (terminated) when ``action[5] > 0`` or after ``max_steps`` steps, or is
    truncated after ``truncate_at`` steps; success when the summed ``action[0]`` is positive.
    Rewards as BinGrasp-v1's: −0.01 on every step that does not end the episode, then 1 on a
    success and 0 on a failure.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        image_size: int = 16,
        max_steps: int = 5,
        truncate_at: int | None = None,
        step_delay: float = 0.0,
        interrupt_at_step: int | None = None,
        slow_reset: float = 0.0,
    ):
        self.image_size = image_size
        self.slow_reset = slow_reset  # half the episodes (by reset seed) start this many s late
        self.max_steps = max_steps
        self.truncate_at = truncate_at
        self.step_delay = step_delay
        self.interrupt_at_step = interrupt_at_step
        self.observation_space = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
        self.binary_action_dims = (4, 5)
        self.gamma = 0.9
        self.named_policies = {"noisy": NoisyPolicy, "refuses": _refuse}
        self._total_steps = 0

    def _obs(self) -> np.ndarray:
        img = self._base.copy()
        img[self._t % self.image_size, :, 0] = np.uint8(np.clip(int(40 * (self._x + 3)), 0, 255))
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._base = self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)
        self._t, self._x = 0, 0.0
        if self.slow_reset and self.np_random.random() < 0.5:
            time.sleep(self.slow_reset)
        return self._obs(), {}

    def step(self, action):
        if self.step_delay:
            time.sleep(self.step_delay)
        self._total_steps += 1
        if self.interrupt_at_step is not None and self._total_steps >= self.interrupt_at_step:
            raise KeyboardInterrupt
        action = np.asarray(action, dtype=np.float32)
        self._t += 1
        self._x += float(action[0])
        force = float(abs(action[2]) * 10.0)
        end = bool(action[5] > 0) or self._t >= self.max_steps
        truncated = self.truncate_at is not None and self._t >= self.truncate_at and not end
        success = end and self._x > 0
        reward = float(success) if end else -0.01
        info = {"max_contact_force": force, "high_force_contacts": int(force > 9.0)}
        if end:
            info["is_success"] = success
        return self._obs(), reward, end, truncated, info


class TinyBoxEnv(gym.Env):
    """Float (4,) observations and a Box(-2, 2, (2,)) action (tests action scaling)."""

    def __init__(self, max_steps: int = 4):
        self.max_steps = max_steps
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Box(-2.0, 2.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._s = self.np_random.normal(size=4).astype(np.float32)
        self._t = 0
        return self._s.copy(), {}

    def step(self, action):
        self._t += 1
        self._s = (self._s + np.concatenate([action, action])).astype(np.float32)
        return self._s.copy(), float(action[0]), self._t >= self.max_steps, False, {}


class TinyDictEnv(gym.Env):
    """Dict observations: an (8, 8, 3) uint8 image and a float (3,) state; a Box(-2, 2) action."""

    def __init__(self, max_steps: int = 4):
        self.max_steps = max_steps
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (8, 8, 3), np.uint8),
                "state": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )
        self.action_space = spaces.Box(-2.0, 2.0, (2,), np.float32)

    def _obs(self):
        return {"image": self._img.copy(), "state": self._s.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._img = self.np_random.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        self._s = self.np_random.normal(size=3).astype(np.float32)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        self._s = (self._s + action[0]).astype(np.float32)
        self._img = np.roll(self._img, 1, axis=0)
        return self._obs(), float(action[1]), self._t >= self.max_steps, False, {"t": self._t}


for _id, _entry in [
    ("Q2DataTinyImage-v0", "test_data:TinyImageEnv"),
    ("Q2DataTinyBox-v0", "test_data:TinyBoxEnv"),
    ("Q2DataTinyDict-v0", "test_data:TinyDictEnv"),
    (PLAIN_BOX_ID, "test_data:TinyBoxEnv"),
]:
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry)


class FixedPolicy:
    """An SB3-style predict() object: a fixed action sequence (terminate at step 3)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        t = 0 if state is None else state
        action = np.array([0.5, 0.0, -0.95, 0.0, 1.0, 1.0 if t >= 2 else -1.0], np.float32)
        return action, t + 1


@pytest.fixture(autouse=True)
def datasets_path(tmp_path, monkeypatch):
    root = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _episodes(dataset) -> list:
    return list(dataset.iterate_episodes())


def _assert_same_episode(a, b) -> None:
    assert a.observations.dtype == b.observations.dtype
    assert a.observations.tobytes() == b.observations.tobytes()
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.terminations, b.terminations)
    np.testing.assert_array_equal(a.truncations, b.truncations)
    assert set(a.infos) == set(b.infos)
    for key in a.infos:
        np.testing.assert_array_equal(a.infos[key], b.infos[key])


def _by_collection_index(dataset) -> list:
    metas = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    order = np.argsort([m["collection_index"] for m in metas])
    eps = _episodes(dataset)
    return [eps[i] for i in order]


# ------------------------------------------------------------------------------------------- #
# recording
# ------------------------------------------------------------------------------------------- #


def test_collect_round_trip_same_bytes_as_a_replay():
    ds = datasets.collect(
        IMAGE_ID,
        policy="random",
        epsilon=0.0,
        episodes=4,
        dataset_id="tiny/rt-v0",
        seed=3,
        progress_bar=False,
    )
    # Minari's own loader reads it
    loaded = minari.load_dataset("tiny/rt-v0")
    assert loaded.total_episodes == ds.total_episodes == 4
    eps = _episodes(loaded)
    assert loaded.total_steps == sum(len(e) for e in eps)
    # each episode's (reset seed, policy seed), as the metadata documents them
    seeds = [
        np.random.SeedSequence(3, spawn_key=(j,)).generate_state(2, dtype=np.uint32)
        for j in range(4)
    ]
    metas = list(loaded.storage.get_episode_metadata(range(4)))
    env = gym.make(IMAGE_ID)
    for j, (ep, meta) in enumerate(zip(eps, metas, strict=True)):
        assert meta["seed"] == seeds[j][0] and meta["policy_seed"] == seeds[j][1]
        assert meta["collection_index"] == j and meta["worker"] == 0
        assert meta["total_steps"] == len(ep)
        assert ep.observations.shape == (len(ep) + 1, 16, 16, 3)
        assert ep.actions.dtype == np.float32 and ep.actions.shape == (len(ep), 6)
        # replaying the stored actions from the stored seed gives the stored frames byte for byte
        obs, _ = env.reset(seed=meta["seed"])
        frames, rewards = [obs], []
        for a in ep.actions:
            obs, r, term, trunc, info = env.step(a)
            frames.append(obs)
            rewards.append(r)
        assert np.stack(frames).tobytes() == ep.observations.tobytes()
        np.testing.assert_array_equal(ep.rewards, rewards)
        assert ep.terminations[-1] and not ep.terminations[:-1].any()
        assert ep.infos["is_success"].shape == (len(ep) + 1,)
        assert ep.infos["is_success"][-1] == info["is_success"]
        assert ep.infos["max_contact_force"][-1] == info["max_contact_force"]
        assert ep.infos["high_force_contacts"].dtype.kind == "i"
    meta = loaded.storage.metadata
    q2 = meta["q2opt"]
    assert q2["status"] == "complete" and q2["policy"] == "random" and q2["seed"] == 3
    assert q2["epsilon"] == 0.0 and q2["image_size"] == 16 and q2["env_id"] == IMAGE_ID
    assert meta["jpeg_encoding"] is False and meta["observation_space"] == env.observation_space
    assert loaded.env_spec.id == "Q2DataTinyImage-v0"
    # determinism: the same call gives the same bytes
    again = datasets.collect(
        IMAGE_ID,
        policy="random",
        episodes=4,
        dataset_id="tiny/rt-v1",
        seed=3,
        progress_bar=False,
    )
    for a, b in zip(_episodes(again), eps, strict=True):
        _assert_same_episode(a, b)


def test_collect_with_predict_object_epsilon_and_kwargs():
    ds = datasets.collect(
        IMAGE_ID,
        env_kwargs={"max_steps": 8},
        policy=FixedPolicy(),
        epsilon=0.0,
        episodes=2,
        dataset_id="tiny/obj-v0",
        progress_bar=True,
    )
    for ep in _episodes(ds):
        assert len(ep) == 3  # FixedPolicy terminates at its third step
        np.testing.assert_allclose(ep.actions[:, 0], 0.5)
    assert datasets.dataset_env_kwargs("tiny/obj-v0") == {"max_steps": 8}
    noisy = datasets.collect(
        IMAGE_ID,
        env_kwargs={"max_steps": 8},
        policy=FixedPolicy(),
        epsilon=1.0,
        episodes=2,
        dataset_id="tiny/obj-v1",
        progress_bar=False,
    )
    acts = np.concatenate([ep.actions for ep in _episodes(noisy)])
    assert not np.allclose(acts[:, 0], 0.5)  # epsilon = 1: every action random


def test_collect_random_binary_probs_set_the_binary_dims_of_random_actions():
    # close (dim 4) always on, terminate (dim 5) never: the random policy runs to max_steps
    ds = datasets.collect(
        IMAGE_ID,
        env_kwargs={"max_steps": 5},
        policy="random",
        random_binary_probs=(1.0, 0.0),
        episodes=3,
        dataset_id="tiny/rbp-v0",
        progress_bar=False,
    )
    eps = _episodes(ds)
    assert [len(ep) for ep in eps] == [5, 5, 5]
    acts = np.concatenate([ep.actions for ep in eps])
    np.testing.assert_array_equal(acts[:, 4], 1.0)
    np.testing.assert_array_equal(acts[:, 5], -1.0)
    assert np.unique(acts[:, 0]).size == len(acts)  # the continuous dims stay uniform
    assert ds.storage.metadata["q2opt"]["random_binary_probs"] == [1.0, 0.0]
    # the epsilon draws of a policy too: FixedPolicy stops at its third step unless a random
    # action replaces that one, and random ones never stop here
    noisy = datasets.collect(
        IMAGE_ID,
        env_kwargs={"max_steps": 8},
        policy=FixedPolicy(),
        epsilon=1.0,
        random_binary_probs=0.0,
        episodes=2,
        dataset_id="tiny/rbp-v1",
        progress_bar=False,
    )
    assert [len(ep) for ep in _episodes(noisy)] == [8, 8]
    # unset, the random actions are uniform: some stop before max_steps
    uniform = datasets.collect(
        IMAGE_ID,
        env_kwargs={"max_steps": 5},
        policy="random",
        episodes=6,
        dataset_id="tiny/rbp-v2",
        progress_bar=False,
    )
    assert min(len(ep) for ep in _episodes(uniform)) < 5
    assert uniform.storage.metadata["q2opt"]["random_binary_probs"] is None
    with pytest.raises(DatasetError, match="has no binary_action_dims"):
        datasets.collect(
            BOX_ID,
            policy="random",
            random_binary_probs=0.5,
            episodes=1,
            dataset_id="tiny/rbp-v3",
            progress_bar=False,
        )


def _collect_with_1_and_2_workers(env_id: str, name: str, **kwargs):
    """Collect the same call with 1 and 2 workers; assert they hold the same episodes, in the
    same order (a replay filled from either is the same)."""
    kwargs = {"progress_bar": False, **kwargs}
    one = datasets.collect(env_id, dataset_id=f"tiny/{name}-v0", **kwargs)
    two = datasets.collect(env_id, dataset_id=f"tiny/{name}-v1", workers=2, **kwargs)
    assert two.total_episodes == one.total_episodes and two.total_steps == one.total_steps
    for a, b in zip(_episodes(one), _episodes(two), strict=True):
        _assert_same_episode(a, b)
    metas = list(two.storage.get_episode_metadata(two.episode_indices))
    assert [m["collection_index"] for m in metas] == list(range(two.total_episodes))
    return one, two


def test_two_workers_give_the_same_episodes():
    _, two = _collect_with_1_and_2_workers(IMAGE_ID, "w", policy="random", episodes=5, seed=11)
    # some episodes start late, so two workers finish them out of order: still the same order
    _collect_with_1_and_2_workers(
        IMAGE_ID, "slow", env_kwargs={"slow_reset": 0.3}, policy="random", episodes=8, seed=3
    )
    datasets.validate(two)
    metas = list(two.storage.get_episode_metadata(range(5)))
    assert sorted(m["worker"] for m in metas)[-1] <= 1
    assert not list((Path(two.storage.data_path) / "episodes").glob(".tmp-*"))


def test_keyboard_interrupt_keeps_finished_episodes():
    # max_steps 5, random terminate: the interrupt lands inside a later episode
    with pytest.raises(datasets.CollectionInterrupted) as info:
        datasets.collect(
            IMAGE_ID,
            env_kwargs={"interrupt_at_step": 9},
            policy="random",
            episodes=50,
            dataset_id="tiny/int-v0",
            seed=5,
            progress_bar=False,
        )
    assert isinstance(info.value, KeyboardInterrupt)
    kept = info.value.episodes
    assert kept >= 1
    ds = datasets.load("tiny/int-v0")
    assert ds.total_episodes == kept and ds.storage.metadata["q2opt"]["status"] == "interrupted"
    full = datasets.collect(
        IMAGE_ID,
        policy="random",
        episodes=kept,
        dataset_id="tiny/int-v1",
        seed=5,
        progress_bar=False,
    )
    for a, b in zip(_episodes(ds), _episodes(full), strict=True):
        _assert_same_episode(a, b)


_KILL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from sb3_q2opt.datasets import collect
collect({env!r}, env_kwargs={{"step_delay": 0.02}}, policy="random", episodes=10_000,
        dataset_id="tiny/kill-v0", seed=2, workers={workers}, progress_bar=False)
"""


@pytest.mark.parametrize("workers", [1, 2])
def test_sigkill_keeps_finished_episodes_and_dataset_loads(datasets_path, workers):
    script = _KILL_SCRIPT.format(tests=str(TESTS_DIR), env=IMAGE_ID, workers=workers)
    proc = subprocess.Popen([sys.executable, "-c", script], env=dict(os.environ))
    meta = datasets_path / "tiny/kill-v0/data/metadata.json"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if meta.exists() and json.loads(meta.read_text())["total_episodes"] >= 4:
                break
            assert proc.poll() is None, "collection process ended early"
            time.sleep(0.05)
        else:
            pytest.fail("collection did not write 4 episodes in time")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.5)  # workers die with their parent: nothing is added afterwards
    ds = datasets.load("tiny/kill-v0")  # validates every episode
    n = ds.total_episodes
    assert n >= 4
    assert minari.load_dataset("tiny/kill-v0").total_episodes == n
    assert json.loads(meta.read_text())["total_episodes"] == n
    ref = datasets.collect(
        IMAGE_ID, policy="random", episodes=n, dataset_id="tiny/kill-v1", seed=2, progress_bar=False
    )
    got = {e.rewards.tobytes() + e.observations.tobytes(): e for e in _episodes(ds)}
    # with any number of workers the kept episodes are the first n, in order (two workers finish
    # them out of order; they are committed in schedule order)
    for a, b in zip(_episodes(ds), _episodes(ref), strict=True):
        _assert_same_episode(a, b)
    assert len(got) == n


def test_named_policy_is_the_envs_own_fresh_per_episode_and_seeded():
    one, _ = _collect_with_1_and_2_workers(IMAGE_ID, "named", policy="noisy", episodes=3, seed=4)
    assert one.storage.metadata["q2opt"]["policy"] == "noisy"
    metas = list(one.storage.get_episode_metadata(one.episode_indices))
    env = gym.make(IMAGE_ID)
    for ep, meta in zip(_episodes(one), metas, strict=True):
        # a fresh NoisyPolicy per episode, seeded with the episode's policy seed
        fresh = NoisyPolicy(env, seed=meta["policy_seed"])
        want = [fresh.predict(None, t if t else None)[0] for t in range(len(ep))]
        np.testing.assert_array_equal(ep.actions, np.stack(want))


def test_unknown_or_refusing_named_policy():
    with pytest.raises(DatasetError, match="unknown policy 'scripted'.*'noisy', 'refuses'") as info:
        datasets.collect(
            IMAGE_ID, policy="scripted", episodes=1, dataset_id="tiny/nn-v0", progress_bar=False
        )
    assert "tiny/nn-v0" in str(info.value)
    with pytest.raises(DatasetError, match="offers no named policies"):
        datasets.collect(
            BOX_ID, policy="scripted", episodes=1, dataset_id="tiny/nn-v0", progress_bar=False
        )
    with pytest.raises(DatasetError, match="'tiny/nn-v0': policy 'refuses': .*bigger image"):
        datasets.collect(
            IMAGE_ID, policy="refuses", episodes=1, dataset_id="tiny/nn-v0", progress_bar=False
        )
    assert not (Path(os.environ["MINARI_DATASETS_PATH"]) / "tiny/nn-v0").exists()


def test_workers_register_an_id_the_parent_registered():
    # PLAIN_BOX_ID exists only once this module is imported: spawned workers import the package
    # of its entry point themselves
    _collect_with_1_and_2_workers(PLAIN_BOX_ID, "plain", policy="random", episodes=3, seed=6)


_IMPORTS_SCRIPT = """
import sys
import sb3_q2opt.offline, sb3_q2opt.datasets
assert "sb3_q2opt.datasets.collection" not in sys.modules  # collect is lazy
import sb3_q2opt.datasets.collection  # the submodule first: the function stays the function
from sb3_q2opt.datasets import collect
import sb3_q2opt.data
assert callable(collect) and sb3_q2opt.data.collect is collect
assert "grasp_gym" not in sys.modules, "sb3_q2opt imported grasp_gym"
"""


def test_imports_have_no_cycle_and_no_env_package():
    subprocess.run([sys.executable, "-c", _IMPORTS_SCRIPT], check=True, timeout=120)


def test_old_import_paths_are_the_same_objects():
    for name in datasets.__all__:
        assert getattr(old_data, name) is getattr(datasets, name)
    assert old_data.learn_offline is learn_offline


# ------------------------------------------------------------------------------------------- #
# replay-buffer export
# ------------------------------------------------------------------------------------------- #


def _fill_buffer(buffer, n_envs: int, steps: int, seed: int = 0, make=TinyImageEnv):
    """Step n_envs ``make()`` envs with random actions into ``buffer`` (SB3's add protocol).

    The buffer gets the actions scaled to [-1, 1], as SB3 stores them; the returned episodes
    (per env, a list of dicts of obs / act / rew / term) hold the env actions.
    """
    envs = [make() for _ in range(n_envs)]
    space = envs[0].action_space
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    rng = np.random.default_rng(seed)
    first = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    episodes = [[{"obs": [first[i]], "act": [], "rew": [], "term": []}] for i in range(n_envs)]
    for _ in range(steps):
        scaled = rng.uniform(-1, 1, (n_envs, *space.shape)).astype(np.float32)
        acts = (low + 0.5 * (scaled.astype(np.float64) + 1.0) * (high - low)).astype(np.float32)
        obs = [ep[-1]["obs"][-1] for ep in episodes]
        nxt, rews, dones, infos = [], [], [], []
        for i, e in enumerate(envs):
            o, r, term, trunc, _ = e.step(acts[i])
            cur = episodes[i][-1]
            cur["obs"].append(o)
            cur["act"].append(acts[i])
            cur["rew"].append(r)
            cur["term"].append(term)
            nxt.append(o)
            rews.append(r)
            dones.append(term or trunc)
            infos.append({"TimeLimit.truncated": trunc and not term})
            if term or trunc:
                o, _ = e.reset()
                episodes[i].append({"obs": [o], "act": [], "rew": [], "term": []})
        buffer.add(
            stack_observations(obs),
            stack_observations(nxt),
            scaled,
            np.array(rews),
            np.array(dones),
            infos,
        )
    return episodes


@pytest.mark.parametrize("optimize", [False, True])
def test_export_replay_buffer_episodes(optimize):
    env = TinyImageEnv()
    buf = ReplayBuffer(
        200,
        env.observation_space,
        env.action_space,
        n_envs=2,
        optimize_memory_usage=optimize,
        handle_timeout_termination=not optimize,
    )
    truth = _fill_buffer(buf, 2, 23)
    ds = datasets.export_replay_buffer(buf, "tiny/export-v0", env=IMAGE_ID)
    datasets.validate(ds, env.observation_space, env.action_space)
    eps = _episodes(ds)
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    expected = [(i, ep) for i in range(2) for ep in truth[i] if ep["act"]]
    assert len(eps) == len(expected) and ds.total_steps == 46
    for ep, meta, (i, want) in zip(eps, metas, expected, strict=True):
        assert meta["env_index"] == i
        n = len(want["act"])
        np.testing.assert_array_equal(ep.actions, np.stack(want["act"]))
        np.testing.assert_allclose(ep.rewards, want["rew"], rtol=1e-6)
        np.testing.assert_array_equal(ep.terminations, want["term"])
        finished = bool(want["term"][-1])
        assert ep.truncations[-1] == (not finished)
        frames = np.stack(want["obs"])
        if optimize and finished:  # the terminal frame is not in the buffer
            assert meta["terminal_observation_missing"]
            assert ep.observations[:n].tobytes() == frames[:n].tobytes()
            assert ep.observations[n].tobytes() == frames[n - 1].tobytes()
        else:
            assert ep.observations.tobytes() == frames.tobytes()
    assert ds.storage.metadata["q2opt"]["collector"] == "export_replay_buffer"


def test_export_wrapped_buffer_keeps_the_newest_transitions():
    env = TinyImageEnv()
    buf = ReplayBuffer(
        7, env.observation_space, env.action_space, n_envs=1, handle_timeout_termination=True
    )
    truth = _fill_buffer(buf, 1, 18)
    assert buf.full
    ds = datasets.export_replay_buffer(buf, "tiny/wrap-v0", env=IMAGE_ID)
    assert ds.total_steps == 7
    flat_act = np.concatenate([np.stack(ep["act"]) for ep in truth[0] if ep["act"]])
    got = np.concatenate([ep.actions for ep in _episodes(ds)])
    np.testing.assert_array_equal(got, flat_act[-7:])
    first = next(iter(ds.storage.get_episode_metadata([0])))
    assert first["starts_mid_episode"]


def test_export_unscales_actions_and_transposes_channel_first_images():
    box = TinyBoxEnv()
    buf = ReplayBuffer(10, box.observation_space, box.action_space, n_envs=1)
    obs, _ = box.reset(seed=0)
    scaled = np.array([[0.5, -1.0]], np.float32)  # SB3 stores actions scaled to [-1, 1]
    nxt, r, term, _, _ = box.step(np.array([1.0, -2.0], np.float32))
    buf.add(obs[None], nxt[None], scaled, np.array([r]), np.array([term]), [{}])
    ds = datasets.export_replay_buffer(buf, "tiny/scale-v0", env=BOX_ID)
    np.testing.assert_allclose(_episodes(ds)[0].actions, [[1.0, -2.0]])

    img = TinyImageEnv()
    chw = spaces.Box(0, 255, (3, 16, 16), np.uint8)
    buf = ReplayBuffer(10, chw, img.action_space, n_envs=1)
    o0, _ = img.reset(seed=1)
    o1, r, term, _, _ = img.step(np.zeros(6, np.float32))
    t = lambda x: np.transpose(x, (2, 0, 1))[None]  # noqa: E731
    buf.add(t(o0), t(o1), np.zeros((1, 6), np.float32), np.array([r]), np.array([True]), [{}])
    ds = datasets.export_replay_buffer(buf, "tiny/chw-v0", env=IMAGE_ID)
    ep = _episodes(ds)[0]
    assert ep.observations.tobytes() == np.stack([o0, o1]).tobytes()


# ------------------------------------------------------------------------------------------- #
# every kind of dataset, read back through Minari's public API only
# ------------------------------------------------------------------------------------------- #


def _replayed(env_id: str, env_kwargs: dict, seed: int, actions: np.ndarray):
    """The observations (stacked) and rewards of stepping ``actions`` from ``reset(seed)``."""
    env = gym.make(env_id, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    frames, rewards = [obs], []
    for a in actions:
        obs, r, *_ = env.step(a)
        frames.append(obs)
        rewards.append(r)
    env.close()
    return stack_observations(frames), np.asarray(rewards)


def _assert_same_obs(got, want) -> None:
    if isinstance(want, dict):
        assert set(got) == set(want)
        for key in want:
            assert got[key].dtype == want[key].dtype
            assert got[key].tobytes() == want[key].tobytes()
    else:
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def _truth_of_export(truth: list) -> list[dict]:
    """The episodes an export of the buffer filled by ``_fill_buffer`` must hold, in order."""
    out = []
    for column in truth:
        for ep in column:
            if ep["act"]:
                out.append(
                    {
                        "obs": stack_observations(ep["obs"]),
                        "act": np.stack(ep["act"]),
                        "rew": np.asarray(ep["rew"]),
                        "term": np.asarray(ep["term"]),
                    }
                )
    return out


def test_minari_public_api_reads_every_kind_of_dataset():
    kw = {"episodes": 3, "policy": "random", "seed": 8, "progress_bar": False}
    datasets.collect(IMAGE_ID, dataset_id="kinds/single-v0", **kw)
    datasets.collect(IMAGE_ID, dataset_id="kinds/workers-v0", workers=2, **kw)
    datasets.collect(DICT_ID, dataset_id="kinds/dict-v0", **kw)
    box_buffer = ReplayBuffer(50, TinyImageEnv().observation_space, TinyImageEnv().action_space)
    box_truth = _fill_buffer(box_buffer, 1, 12, seed=3)
    datasets.export_replay_buffer(box_buffer, "kinds/export-v0", env=IMAGE_ID)
    dict_env = TinyDictEnv()
    dict_buffer = DictReplayBuffer(50, dict_env.observation_space, dict_env.action_space)
    dict_truth = _fill_buffer(dict_buffer, 1, 10, seed=4, make=TinyDictEnv)
    datasets.export_replay_buffer(dict_buffer, "kinds/dict-export-v0", env=DICT_ID)

    ids = {
        "kinds/single-v0": IMAGE_ID,
        "kinds/workers-v0": IMAGE_ID,
        "kinds/dict-v0": DICT_ID,
        "kinds/export-v0": IMAGE_ID,
        "kinds/dict-export-v0": DICT_ID,
    }
    assert set(ids) <= set(minari.list_local_datasets())
    for dataset_id, env_id in ids.items():
        ds = minari.load_dataset(dataset_id)
        env = gym.make(env_id)
        assert ds.observation_space == env.observation_space
        assert ds.action_space == env.action_space
        recovered = ds.recover_environment()
        assert recovered.observation_space == env.observation_space
        episodes = list(ds.iterate_episodes())
        assert len(episodes) == ds.total_episodes >= 2
        assert sum(len(e) for e in episodes) == ds.total_steps
        assert [e.id for e in episodes] == list(ds.episode_indices)
        metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
        if "export" in dataset_id:
            truth = _truth_of_export(box_truth if dataset_id == "kinds/export-v0" else dict_truth)
            assert len(truth) == len(episodes)
            for ep, want in zip(episodes, truth, strict=True):
                _assert_same_obs(ep.observations, want["obs"])
                np.testing.assert_array_equal(ep.actions, want["act"])
                np.testing.assert_allclose(ep.rewards, want["rew"], rtol=1e-6)
                np.testing.assert_array_equal(ep.terminations, want["term"])
        else:  # a collection: the stored actions replayed from the stored seed give the episode
            assert sorted(m["collection_index"] for m in metas) == list(range(3))
            for ep, meta in zip(episodes, metas, strict=True):
                frames, rewards = _replayed(env_id, {}, int(meta["seed"]), ep.actions)
                _assert_same_obs(ep.observations, frames)
                np.testing.assert_array_equal(ep.rewards, rewards)
                assert ep.terminations[-1] and not ep.truncations.any()
        ds.set_seed(0)
        by_id = {e.id: e for e in episodes}
        for sampled in ds.sample_episodes(2):
            np.testing.assert_array_equal(sampled.actions, by_id[sampled.id].actions)
            _assert_same_obs(sampled.observations, by_id[sampled.id].observations)
        recovered.close()
        env.close()
    cli = shutil.which("minari", path=os.path.dirname(sys.executable))
    if cli is not None:  # the CLI of this Minari version describes each dataset
        for dataset_id in ids:
            shown = subprocess.run(
                [cli, "show", dataset_id],
                capture_output=True,
                text=True,
                timeout=120,
                env={**os.environ, "COLUMNS": "200"},
            )
            assert shown.returncode == 0, shown.stderr
            total = minari.load_dataset(dataset_id).total_episodes
            assert dataset_id in shown.stdout and "Total Episodes" in shown.stdout
            assert re.search(rf"Total Episodes\W+{total}\b", shown.stdout), shown.stdout


# ------------------------------------------------------------------------------------------- #
# the streaming sampler
# ------------------------------------------------------------------------------------------- #


@pytest.fixture
def tiny_dataset():
    return datasets.collect(
        IMAGE_ID,
        env_kwargs={"truncate_at": 2, "max_steps": 5},
        policy="random",
        episodes=12,
        dataset_id="tiny/sample-v0",
        seed=1,
        progress_bar=False,
    )


def test_sampler_transitions_match_the_episodes(tiny_dataset):
    rb = DatasetReplay(tiny_dataset, device="cpu", seed=0)
    eps = _episodes(tiny_dataset)
    assert rb.size() == tiny_dataset.total_steps
    k = 0
    saw_truncation = False
    for ep in eps:
        for t in range(len(ep)):
            tr = rb.transitions(np.array([k]))
            assert tr["observations"][0].tobytes() == ep.observations[t].tobytes()
            assert tr["next_observations"][0].tobytes() == ep.observations[t + 1].tobytes()
            np.testing.assert_array_equal(tr["actions"][0], ep.actions[t])
            assert tr["rewards"][0, 0] == np.float32(ep.rewards[t])
            # done = termination only; a truncated end bootstraps from its final frame
            assert tr["dones"][0, 0] == float(ep.terminations[t])
            saw_truncation |= bool(ep.truncations[t])
            k += 1
    assert saw_truncation
    s = rb.sample(32)
    assert s.observations.dtype == th.uint8 and s.observations.shape == (32, 16, 16, 3)
    assert s.next_observations.shape == (32, 16, 16, 3)
    assert s.actions.shape == (32, 6) and s.actions.dtype == th.float32
    assert s.rewards.shape == (32, 1) and s.dones.shape == (32, 1)
    assert rb.fully_cached and rb.disk_reads <= sum(len(e) + 1 for e in eps)
    with pytest.raises(RuntimeError, match="read-only"):
        rb.add()


def test_sampler_seeded_and_streaming_equals_cached(tiny_dataset):
    frame = 16 * 16 * 3
    cached = DatasetReplay(tiny_dataset, device="cpu", seed=42, preload=True)
    streamed = DatasetReplay(tiny_dataset, device="cpu", seed=42, cache_bytes=3 * frame)
    assert cached.fully_cached and not streamed.fully_cached
    again = DatasetReplay(tiny_dataset, device="cpu", seed=42)
    for _ in range(5):
        a, b, c = cached.sample(64), streamed.sample(64), again.sample(64)
        for x, y, z in zip(a, b, c, strict=True):
            if x is None:
                continue
            assert th.equal(x, y) and th.equal(x, z)
    assert streamed._stores[""].capacity == 3  # the cache holds 3 frames, the rest streams
    assert streamed.disk_reads > cached.disk_reads


@pytest.mark.parametrize("optimize", [False, True])
def test_fill_puts_every_transition_into_an_sb3_replay_buffer(tiny_dataset, optimize):
    rb = DatasetReplay(tiny_dataset, device="cpu", seed=0)
    buf = ReplayBuffer(
        200,
        rb.observation_space,
        rb.action_space,
        optimize_memory_usage=optimize,
        handle_timeout_termination=not optimize,
    )
    n = rb.total_steps
    assert rb.fill(buf) == n and buf.size() == n
    want = rb.transitions(np.arange(n))
    np.testing.assert_array_equal(buf.observations[:n, 0], want["observations"])
    np.testing.assert_array_equal(buf.actions[:n, 0], want["actions"])
    np.testing.assert_array_equal(buf.rewards[:n, 0], want["rewards"][:, 0])
    ends = np.zeros(n, bool)
    ends[np.cumsum([len(e) for e in _episodes(tiny_dataset)]) - 1] = True
    np.testing.assert_array_equal(buf.dones[:n, 0], ends | (want["dones"][:, 0] > 0))
    if not optimize:  # truncated ends bootstrap: timeout set where the episode was cut
        truncated = ends & (want["dones"][:, 0] == 0)
        assert truncated.any()
        np.testing.assert_array_equal(buf.timeouts[:n, 0], truncated)
        np.testing.assert_array_equal(buf.next_observations[:n, 0], want["next_observations"])
    else:  # within an episode the next frame is the buffer's next row
        inside = ~ends
        np.testing.assert_array_equal(
            buf.observations[1 : n + 1, 0][inside], want["next_observations"][inside]
        )
    small = ReplayBuffer(200, rb.observation_space, rb.action_space)
    assert rb.fill(small, max_transitions=3) == 3 and small.size() == 3
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="max_transitions"):
            rb.fill(small, max_transitions=bad)
    two = ReplayBuffer(200, rb.observation_space, rb.action_space, n_envs=2)
    with pytest.raises(ValueError, match="n_envs=2"):
        rb.fill(two)


def test_fill_as_the_teacher_marks_every_transition_and_keeps_truncations(tiny_dataset):
    rb = DatasetReplay(tiny_dataset, device="cpu", seed=0)
    kw = dict(n_steps=2, gamma=0.9, handle_timeout_termination=True)
    plain = NStepBoxReplayBuffer(200, rb.observation_space, rb.action_space, **kw)
    marked = NStepBoxReplayBuffer(200, rb.observation_space, rb.action_space, **kw)
    n = rb.fill(plain)
    assert rb.fill(marked, teacher=True) == n
    assert not plain.teacher[:n].any() and marked.teacher[:n, 0].all()
    np.testing.assert_array_equal(marked.timeouts[:n], plain.timeouts[:n])
    assert marked.timeouts[:n].any()  # the truncated ends are still marked as such


def test_sampler_channel_first_and_action_scaling():
    box = datasets.collect(
        BOX_ID, policy="random", episodes=2, dataset_id="tiny/box-v0", progress_bar=False
    )
    rb = DatasetReplay(box, device="cpu", seed=0)
    ep = _episodes(box)[0]
    tr = rb.transitions(np.array([0]))
    np.testing.assert_allclose(tr["actions"][0], ep.actions[0] / 2.0, rtol=1e-6)  # [-2,2]->[-1,1]
    np.testing.assert_array_equal(tr["observations"][0], ep.observations[0])

    img = datasets.collect(
        IMAGE_ID, policy="random", episodes=2, dataset_id="tiny/img-v0", progress_bar=False
    )
    chw = spaces.Box(0, 255, (3, 16, 16), np.uint8)
    rb = DatasetReplay(img, chw, spaces.Box(-1, 1, (6,), np.float32), device="cpu")
    ep = _episodes(img)[0]
    s = rb.transitions(np.array([0]))
    np.testing.assert_array_equal(s["observations"][0], np.transpose(ep.observations[0], (2, 0, 1)))
    np.testing.assert_array_equal(s["next_observations"][0], ep.observations[1].transpose(2, 0, 1))


# ------------------------------------------------------------------------------------------- #
# bad input
# ------------------------------------------------------------------------------------------- #


def test_unknown_and_malformed_ids(tiny_dataset):
    with pytest.raises(DatasetError, match="unknown dataset 'tiny/nope-v0'.*tiny/sample-v0"):
        datasets.load("tiny/nope-v0")
    with pytest.raises(DatasetError, match="malformed dataset id 'no version'"):
        datasets.load("no version")
    # Minari's rule that the form does not show: a namespace of one character is refused
    with pytest.raises(DatasetError, match="namespaces have 2 or more characters, 't' has 1"):
        datasets.load("t/sample-v0")
    with pytest.raises(DatasetError, match="'tiny/sample-v0' already exists"):
        datasets.collect(
            IMAGE_ID, policy="random", episodes=1, dataset_id="tiny/sample-v0", progress_bar=False
        )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"policy": "greedy"}, "unknown policy 'greedy'"),
        ({"policy": "missing.zip"}, "'missing.zip' does not exist"),
        ({"policy": 3}, "has no predict"),
        ({"epsilon": 1.5}, "epsilon must be in"),
        ({"episodes": 0}, "episodes must be"),
        ({"workers": 0}, "workers must be"),
        ({"env_kwargs": {"bogus": 1}}, "cannot make env"),
        ({"random_binary_probs": (0.5, 0.5, 0.5)}, "has 3 values but the env has 2 binary"),
        ({"random_binary_probs": 1.5}, r"must be numbers in \[0, 1\]"),
        ({"random_binary_probs": "often"}, r"must be numbers in \[0, 1\], got 'often'"),
    ],
)
def test_collect_bad_arguments(kwargs, match):
    args = {"policy": "random", "episodes": 1, **kwargs}
    with pytest.raises(DatasetError, match=match) as info:
        datasets.collect(IMAGE_ID, dataset_id="tiny/bad-v0", progress_bar=False, **args)
    assert "tiny/bad-v0" in str(info.value)
    assert not (Path(os.environ["MINARI_DATASETS_PATH"]) / "tiny/bad-v0").exists()


def _episode_file(ds, i: int) -> Path:
    return Path(ds.storage.data_path) / "episodes" / f"episode_{i:07d}.hdf5"


def test_truncated_episode_file(tiny_dataset):
    path = _episode_file(tiny_dataset, 2)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(DatasetError, match="dataset 'tiny/sample-v0', episode 2"):
        datasets.load("tiny/sample-v0")


def test_truncated_main_file_and_corrupt_metadata(tiny_dataset):
    data_dir = Path(tiny_dataset.storage.data_path)
    (data_dir / "metadata.json").write_text('{"total_episodes": ')
    with pytest.raises(DatasetError, match="'tiny/sample-v0': corrupt metadata.json"):
        datasets.load("tiny/sample-v0")
    other = datasets.collect(
        IMAGE_ID, policy="random", episodes=2, dataset_id="tiny/main-v0", progress_bar=False
    )
    main = Path(other.storage.data_path) / "main_data.hdf5"
    with open(main, "r+b") as f:
        f.truncate(100)
    with pytest.raises(DatasetError, match="tiny/main-v0"):
        datasets.load("tiny/main-v0")


def test_mismatched_lengths(tiny_dataset):
    with h5py.File(_episode_file(tiny_dataset, 1), "r+") as f:
        g = f["episode"]
        rewards = g["rewards"][()]
        del g["rewards"]
        g.create_dataset("rewards", data=rewards[:-1])
    with pytest.raises(DatasetError, match="episode 1: .* actions but .* rewards"):
        datasets.load("tiny/sample-v0")


def test_space_mismatch(tiny_dataset):
    wrong_img = spaces.Box(0, 255, (32, 32, 3), np.uint8)
    act = spaces.Box(-1, 1, (6,), np.float32)
    with pytest.raises(DatasetError, match="16x16 images .* expects 32x32 images"):
        datasets.validate(tiny_dataset, wrong_img, act)
    with pytest.raises(DatasetError, match="'tiny/sample-v0': action space"):
        datasets.validate(
            tiny_dataset, tiny_dataset.observation_space, spaces.Box(-1, 1, (4,), np.float32)
        )
    with pytest.raises(DatasetError, match="16x16"):
        DatasetReplay(tiny_dataset, wrong_img, act)


# ------------------------------------------------------------------------------------------- #
# offline training with Q2Opt
# ------------------------------------------------------------------------------------------- #


@pytest.mark.parametrize("n", [2, 3])
def test_sampler_n_step_windows_stop_at_episode_ends(n, datasets_path):
    ds = datasets.collect(
        IMAGE_ID,
        env_kwargs={"truncate_at": 4, "max_steps": 8},
        policy="random",
        episodes=100,
        dataset_id="tiny/nstep-v0",
        seed=3,
        progress_bar=False,
    )
    eps = _episodes(ds)
    # every transition's expected n-step sample, by hand
    want = []
    for ep in eps:
        T = len(ep)
        for t in range(T):
            m = min(n, T - t)
            ret = sum(0.5**i * float(ep.rewards[t + i]) for i in range(m))
            want.append((ret, ep.observations[t + m], float(ep.terminations[t + m - 1]), 0.5**m))
    assert max(len(ep) for ep in eps) > n and any(ep.truncations[-1] for ep in eps)
    rb = DatasetReplay(ds, device="cpu", seed=5, n_steps=n, gamma=0.5)
    s = rb.sample(200)
    idx = np.random.default_rng(5).integers(0, rb.size(), size=200)  # the sampler's draws
    for j, k in enumerate(idx):
        ret, next_obs, done, discount = want[k]
        assert s.rewards[j, 0].item() == pytest.approx(ret, abs=1e-6)
        assert s.next_observations[j].numpy().tobytes() == next_obs.tobytes()
        assert s.dones[j, 0].item() == done  # a truncated end bootstraps
        assert s.discounts[j, 0].item() == pytest.approx(discount)
    assert DatasetReplay(ds, device="cpu", seed=5).sample(4).discounts is None  # one-step
    with pytest.raises(ValueError, match="n_steps"):
        DatasetReplay(ds, device="cpu", n_steps=0)


def _offline_setup(dataset_id: str, episodes: int, **model_kwargs):
    """A tiny random dataset of 36-px images and a Q2Opt model of the same env."""
    ds = datasets.collect(
        IMAGE_ID,
        env_kwargs={"image_size": 36},
        policy="random",
        episodes=episodes,
        dataset_id=dataset_id,
        progress_bar=False,
    )
    return ds, _tiny_model(**model_kwargs)


def _tiny_model(**model_kwargs) -> Q2Opt:
    """A small, seeded Q2Opt model of the 36-px TinyImageEnv."""
    env = make_vec_env(IMAGE_ID, n_envs=1, seed=0, env_kwargs={"image_size": 36})
    settings = dict(batch_size=8, cem_samples=8, cem_iterations=1, seed=0, device="cpu")
    return Q2Opt("CnnPolicy", env, **{**settings, **model_kwargs})


def test_learn_offline_uses_the_models_n_step_returns(datasets_path, monkeypatch):
    import sb3_q2opt.offline as offline

    ds, model = _offline_setup("tiny/nstep-v1", 3, variant="qtopt", n_steps=3, gamma=0.8)
    made = []

    class Spy(DatasetReplay):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(offline, "DatasetReplay", Spy)
    learn_offline(model, ds, 2)
    assert [(r.n_steps, r.gamma) for r in made] == [(3, 0.8)]


def test_learn_offline_in_chunks_draws_new_batches_each_call(datasets_path, monkeypatch):
    import copy

    import sb3_q2opt.offline as offline

    ds, model = _offline_setup("tiny/chunks-v1", 3, variant="qtopt")
    first_draws = []

    class Spy(DatasetReplay):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            first_draws.append(copy.deepcopy(self.rng).integers(0, 1 << 30, size=8).tolist())

    monkeypatch.setattr(offline, "DatasetReplay", Spy)
    learn_offline(model, ds, 2)
    learn_offline(model, ds, 2)  # as batch_rl.py trains between its evaluations
    assert model._n_updates == 4
    assert first_draws[0] != first_draws[1]  # not the first call's batches again
    learn_offline(_tiny_model(variant="qtopt"), ds, 2)
    assert first_draws[2] == first_draws[0]  # a fresh model's stream is the seed's, as before


@pytest.mark.parametrize("rows", ["all", "last_on", "before_end"])
def test_learn_offline_samples_the_switches_as_the_models_replay(datasets_path, monkeypatch, rows):
    import sb3_q2opt.offline as offline

    ds, model = _offline_setup(
        f"tiny/switch-{rows.replace('_', '')}-v1",
        12,
        variant="qtopt",
        switch_share=0.5,
        switch_dims=(4,),
        switch_rows=rows,
    )
    made = []

    class Spy(DatasetReplay):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(offline, "DatasetReplay", Spy)
    learn_offline(model, ds, 2)
    (spied,) = made
    assert spied.switch_share == 0.5 and spied.switch_dims == model.switch_dims == (4,)
    assert spied.switch_rows == rows
    space, actions = model.observation_space, model.action_space
    replay = DatasetReplay(
        ds, space, actions, device="cpu", switch_dims=(4,), switch_share=0.5, switch_rows=rows
    )
    # the marks (the switches, the last turn-ons or the steps before the ends) are the rows
    # the online buffer marks as it takes the same episodes
    buf = model.replay_buffer
    assert replay.fill(buf) == replay.total_steps
    np.testing.assert_array_equal(
        np.flatnonzero(buf.switch[: replay.total_steps, 0]), replay._switches
    )
    assert 0 < len(replay._switches) < replay.total_steps
    batch = 4000
    replay.seed(3)
    got = replay.sample(batch)
    replay.close()
    base = len(replay._switches) / replay.total_steps
    # the batch's share of switches: ~0.5 + 0.5 * base (binomial: within 4 sd)
    hit = np.isin(got.actions.numpy(), replay._actions[replay._switches]).all(axis=1).mean()
    assert abs(hit - (0.5 + 0.5 * base)) < 4 * np.sqrt(0.25 / batch) + 0.02


def _critic_params(model) -> th.Tensor:
    return th.cat([p.detach().flatten().clone() for p in model.policy.critic.parameters()])


def test_learn_offline_changes_the_critic_without_env_steps():
    ds, model = _offline_setup(
        "tiny/offline-v0", 4, variant="q2r", learning_starts=0, exploration_policy="random"
    )
    buffer_before = model.replay_buffer

    class Count(BaseCallback):
        def __init__(self):
            super().__init__()
            self.started = self.ended = False

        def _on_training_start(self):
            self.started = True

        def _on_step(self):
            return True

        def _on_training_end(self):
            self.ended = True

    before = _critic_params(model)
    cb = Count()
    eval_env = make_vec_env(IMAGE_ID, n_envs=1, seed=1, env_kwargs={"image_size": 36})
    ev = EvalCallback(eval_env, eval_freq=2, n_eval_episodes=1, verbose=0)
    out = learn_offline(model, ds, 3, callback=[cb, ev])
    assert out is model
    assert model.num_timesteps == 0
    assert not th.equal(before, _critic_params(model))
    assert cb.started and cb.ended and cb.n_calls == 3
    assert np.isfinite(ev.last_mean_reward)  # it evaluated (after gradient step 2)
    before = _critic_params(model)  # the algorithm's entry point delegates to learn_offline
    assert model.learn_offline("tiny/offline-v0", gradient_steps=2) is model
    assert not th.equal(before, _critic_params(model)) and model.num_timesteps == 0
    assert model.replay_buffer is buffer_before
    # a dataset that does not fit the model: DatasetError before any gradient step
    small = datasets.collect(
        IMAGE_ID, policy="random", episodes=1, dataset_id="tiny/offline-v1", progress_bar=False
    )
    before = _critic_params(model)
    with pytest.raises(DatasetError, match="tiny/offline-v1"):
        learn_offline(model, small, 2)
    assert th.equal(before, _critic_params(model))
    with pytest.raises(DatasetError, match="unknown dataset"):
        learn_offline(model, "tiny/none-v0", 2)


def test_warm_start_fills_the_replay_then_trains_offline(datasets_path):
    ds, model = _offline_setup("tiny/warm-v1", 4, variant="qtopt", n_steps=2, n_steps_on="teacher")
    added = model.warm_start(ds, gradient_steps=3)
    buf = model.replay_buffer
    assert added == ds.total_steps == buf.size()
    assert buf.teacher[:added, 0].all()  # the teacher's steps: n-step returns for them
    assert model._n_updates == 3 and model.num_timesteps == 0
    # bad input: nothing added, nothing trained
    with pytest.raises(ValueError, match="gradient_steps must be an int >= 1"):
        model.warm_start(ds, gradient_steps=-2)
    other, _ = _offline_setup("tiny/warm-v2", 1, variant="qtopt")
    env = make_vec_env(IMAGE_ID, n_envs=1, seed=0, env_kwargs={"image_size": 40})
    small = Q2Opt("CnnPolicy", env, batch_size=8, cem_samples=8, cem_iterations=1, device="cpu")
    with pytest.raises(DatasetError, match="36x36 images .* expects 40x40"):
        small.warm_start(other, gradient_steps=1)
    assert small.replay_buffer.size() == 0 and small._n_updates == 0
    assert buf.size() == added and model._n_updates == 3


# ------------------------------------------------------------------------------------------- #
# combine
# ------------------------------------------------------------------------------------------- #


def _tiny(dataset_id: str, episodes: int, seed: int, env_id: str = IMAGE_ID, **env_kwargs):
    return datasets.collect(
        env_id,
        env_kwargs=env_kwargs,
        policy="random",
        episodes=episodes,
        dataset_id=dataset_id,
        seed=seed,
        progress_bar=False,
    )


def test_combine_keeps_every_episode_in_order_with_raw_frames():
    a, b = _tiny("tiny/ca-v0", 3, seed=1), _tiny("tiny/cb-v0", 2, seed=2)
    both = datasets.combine(["tiny/ca-v0", b], "tiny/cab-v0", description="a then b")
    datasets.validate(both)
    assert (both.total_episodes, both.total_steps) == (5, a.total_steps + b.total_steps)
    for got, want in zip(_episodes(both), _episodes(a) + _episodes(b), strict=True):
        _assert_same_episode(got, want)
    meta = both.storage.metadata
    assert meta["description"] == "a then b"
    assert meta["q2opt"]["collector"] == "combine" and meta["q2opt"]["status"] == "complete"
    assert [s["dataset_id"] for s in meta["q2opt"]["sources"]] == ["tiny/ca-v0", "tiny/cb-v0"]
    assert [s["episodes"] for s in meta["q2opt"]["sources"]] == [3, 2]
    assert meta["q2opt"]["env_id"] == IMAGE_ID  # the first source's recording details
    # an episode is still one file reached through a link, its frames raw (not JPEG objects)
    with h5py.File(Path(both.storage.data_path) / "main_data.hdf5") as f:
        assert f.get("episode_4", getlink=True).__class__ is h5py.ExternalLink
        assert f["episode_4/observations"].dtype == np.uint8


def test_minari_combine_datasets_re_encodes_the_frames_and_validate_refuses_it(datasets_path):
    """Why combine() exists: Minari's own combine stores frames of 32x32 and more JPEG-encoded."""
    _tiny("tiny/ma-v0", 1, seed=1, image_size=32), _tiny("tiny/mb-v0", 1, seed=2, image_size=32)
    both = minari.combine_datasets(
        [minari.load_dataset("tiny/ma-v0"), minari.load_dataset("tiny/mb-v0")], "tiny/mab-v0"
    )
    with pytest.raises(DatasetError, match="JPEG-encoded"):
        datasets.validate(both)


@pytest.mark.parametrize(
    "sources, match",
    [
        (["tiny/c1-v0"], "two or more datasets"),
        ("tiny/c1-v0", "two or more datasets"),
        (["tiny/c1-v0", "tiny/none-v0"], "unknown dataset 'tiny/none-v0'"),
        (["tiny/c1-v0", "tiny/cbox-v0"], "'tiny/cbox-v0' does not fit 'tiny/c1-v0'"),
        (["tiny/c1-v0", "tiny/c32-v0"], r"'tiny/c32-v0' does not fit .*observation space"),
        (["tiny/c1-v0", "tiny/c1-v0"], "already exists"),  # the new id is taken
    ],
)
def test_combine_bad_input_is_one_error_and_writes_nothing(sources, match, datasets_path):
    _tiny("tiny/c1-v0", 1, seed=1)
    _tiny("tiny/cbox-v0", 1, seed=1, env_id=BOX_ID)
    _tiny("tiny/c32-v0", 1, seed=1, image_size=32)  # the same env, larger frames
    new_id = "tiny/c1-v0" if match == "already exists" else "tiny/cnew-v0"
    with pytest.raises(DatasetError, match=match):
        datasets.combine(sources, new_id)
    assert not (datasets_path / "tiny" / "cnew-v0").exists()
