"""benchmarks/replay_probe.py: a replay cut into episodes, online episodes held out, a fresh
critic trained on the rest and scored on the held-out stops."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl

import grasp_gym  # noqa: F401

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "replay_probe.py"
_spec = importlib.util.spec_from_file_location("replay_probe", _PATH)
replay_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(replay_probe)

STATE = spaces.Dict({"state": spaces.Box(0.0, 20.0, (4,), np.float32)})
ACTIONS = spaces.Box(-1.0, 1.0, (6,), np.float32)


def _buffer(lengths: list[int], size: int = 100, timeout_last: bool = False) -> DictReplayBuffer:
    """Episodes of these lengths, each row's state[3] its episode number."""
    buf = DictReplayBuffer(size, STATE, ACTIONS, device="cpu")
    for n, length in enumerate(lengths):
        for t in range(length):
            o = {"state": np.array([[0.0, 0.0, 0.1, n]], np.float32)}
            end = t == length - 1
            truncated = end and timeout_last and n == len(lengths) - 1
            info = {"TimeLimit.truncated": truncated}
            buf.add(o, o, np.zeros((1, 6), np.float32), np.array([0.0]), np.array([end]), [info])
    return buf


def _episode_numbers(buf, episodes):
    return [int(buf.observations["state"][ep[0], 0, 3]) for ep in episodes]


def test_episodes_in_insertion_order():
    buf = _buffer([3, 2, 4])
    eps = replay_probe.episodes_of(buf)
    assert [len(ep) for ep in eps] == [3, 2, 4] and _episode_numbers(buf, eps) == [0, 1, 2]
    assert eps[1].tolist() == [3, 4]


def test_a_full_buffer_starts_at_its_oldest_row_and_drops_the_cut_episode():
    buf = _buffer([3, 3, 3, 3], size=10)  # 12 rows into 10: episode 0 loses two rows
    assert buf.full and buf.pos == 2
    eps = replay_probe.episodes_of(buf)
    assert _episode_numbers(buf, eps) == [1, 2, 3] and [len(ep) for ep in eps] == [3, 3, 3]
    assert eps[-1].tolist() == [9, 0, 1]  # wraps around


def test_held_out_episodes_come_from_the_newest_transitions_only():
    eps = replay_probe.episodes_of(_buffer([2] * 10))
    train, held = replay_probe.split(eps, online=8, held_out=0.5, seed=0)  # the newest 4
    assert len(held) == 2 and len(train) == 8
    assert all(ep[0] >= 12 for ep in held)
    again = replay_probe.split(eps, online=8, held_out=0.5, seed=0)[1]
    assert [ep.tolist() for ep in again] == [ep.tolist() for ep in held]  # seeded
    with pytest.raises(ValueError, match="no episode to hold out"):
        replay_probe.split(eps, online=1, held_out=0.5, seed=0)
    # keep: the same held-out episodes, half the other online ones, every older one
    fewer, same = replay_probe.split(eps, online=8, held_out=0.5, seed=0, keep=0.5)
    assert [ep.tolist() for ep in same] == [ep.tolist() for ep in held]
    assert len(fewer) == 7 and sum(ep[0] >= 12 for ep in fewer) == 1
    # keep_warm: the same held-out and online episodes, half the six older ones
    warm, same = replay_probe.split(eps, online=8, held_out=0.5, seed=0, keep_warm=0.5)
    assert [ep.tolist() for ep in same] == [ep.tolist() for ep in held]
    assert [ep.tolist() for ep in warm if ep[0] >= 12] == [
        ep.tolist() for ep in train if ep[0] >= 12
    ]
    assert len(warm) == 5 and sum(ep[0] < 12 for ep in warm) == 3
    none = replay_probe.split(eps, online=8, held_out=0.5, seed=0, keep_warm=0.0)[0]
    assert all(ep[0] >= 12 for ep in none) and len(none) == 2


def test_final_rows_leave_out_episodes_the_step_budget_ended():
    buf = _buffer([2, 3], timeout_last=True)
    eps = replay_probe.episodes_of(buf)
    assert replay_probe.final_rows(buf, eps).tolist() == [1]


def _grasp_replay(path: Path, episodes: int = 240, size: int = 40) -> None:
    """A replay of BinGrasp-v1's observations at ``size`` px; random images; each episode one or two
    steps, the last a close and a stop, rewarded exactly when the state's measured closure is
    below 0.5 (as holding is): a task the critic can learn from the state alone."""
    env = gym.make("BinGrasp-v1", image_size=size, obs_mode="rgb_wrist_proprio")
    image = spaces.Box(0, 255, (3, size, size), np.uint8)  # channels first, as Q2Opt stores them
    space = spaces.Dict({"image": image, "wrist": image, "state": env.observation_space["state"]})
    buf = DictReplayBuffer(4 * episodes, space, env.action_space, device="cpu")
    env.close()
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for t in range(int(rng.integers(1, 3))):
            end = rng.random() < 0.5 or t == 1
            closure = rng.random()
            obs = {
                "image": rng.integers(0, 256, (1, 3, size, size), dtype=np.uint8),
                "wrist": rng.integers(0, 256, (1, 3, size, size), dtype=np.uint8),
                "state": np.array([[0.0, closure, 0.1, 10.0]], np.float32),
            }
            a = rng.uniform(-1, 1, (1, 6)).astype(np.float32)
            a[0, 4:] = (1.0, 1.0) if end else (-1.0, -1.0)
            r = (1.0 if closure < 0.5 else 0.0) if end else -0.01
            buf.add(obs, obs, a, np.array([r]), np.array([end]), [{}])
            if end:
                break
    save_to_pkl(path, buf)


def test_a_fresh_critic_learns_the_held_out_stops(tmp_path, capsys):
    replay, out = tmp_path / "replay.pkl", tmp_path / "probe.csv"
    _grasp_replay(replay)
    flags = "--image-size 40 --online 200 --held-out 0.5 --steps 300 --eval-every 150"
    flags += " --targets final --set learning_rate=3e-3"
    replay_probe.main([str(replay), *flags.split(), "--csv", str(out)])
    rows = list(csv.DictReader(out.open()))
    assert [int(r["steps"]) for r in rows] == [150, 300]
    last = rows[-1]
    assert int(last["held_n"]) > 20 and float(last["held_auc"]) > 0.85
    assert float(last["held_psi_won"]) > float(last["held_psi_lost"])
    assert int(last["held_close_stop_n"]) == int(last["held_n"])  # every stop here closes
    assert "held out:" in capsys.readouterr().out


def test_bad_input_is_one_clear_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        replay_probe.main([str(tmp_path / "missing.pkl")])
    assert "no replay buffer at" in capsys.readouterr().err
    replay = tmp_path / "replay.pkl"
    _grasp_replay(replay, episodes=20)
    with pytest.raises(SystemExit):  # a 40 px replay read as 64 px
        replay_probe.main([str(replay), "--online", "40", "--steps", "1"])
    err = capsys.readouterr().err
    assert "does not match" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), "--blank", "shoulder"])
    assert "--blank shoulder: the replay's observations are ['image', 'state', 'wrist']" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), "--keep", "1.5"])
    assert "--keep and --keep-warm must be in [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), "--keep-warm", "-0.1"])
    assert "--keep and --keep-warm must be in [0, 1]" in capsys.readouterr().err


def test_extra_dataset_episodes_join_the_training_set(tmp_path, capsys):
    from sb3_q2opt import datasets

    replay = tmp_path / "replay.pkl"
    _grasp_replay(replay)
    extra = datasets.collect(
        "BinGrasp-v1",
        env_kwargs={"obs_mode": "rgb_wrist_proprio", "image_size": 40},
        policy="scripted",
        episodes=3,
        dataset_id="probe/extra-v0",
        data_path=tmp_path / "data",
        progress_bar=False,
    )
    flags = "--image-size 40 --online 200 --held-out 0.5 --steps 2 --eval-every 2"
    base = ["--csv", str(tmp_path / "a.csv")]
    replay_probe.main([str(replay), *flags.split(), *base])
    plain = capsys.readouterr().out.splitlines()[0]
    more = ["--extra", "probe/extra-v0", "--data-path", str(tmp_path / "data")]
    replay_probe.main([str(replay), *flags.split(), *more, "--csv", str(tmp_path / "b.csv")])
    first = capsys.readouterr().out.splitlines()[0]
    n_plain = int(plain.split(" (")[1].split()[0])
    assert "+ 3 of probe/extra-v0" in first
    assert int(first.split(" (")[1].split()[0]) == n_plain + extra.total_steps
    # the same held-out stops are scored
    held = [r["held_n"] for p in ("a", "b") for r in csv.DictReader((tmp_path / f"{p}.csv").open())]
    assert held[0] == held[1]
    # the dataset alone: no replay episode trains, so there is no fit to score
    only = ["--keep", "0", "--keep-warm", "0", "--csv", str(tmp_path / "c.csv")]
    replay_probe.main([str(replay), *flags.split(), *more, *only])
    first = capsys.readouterr().out.splitlines()[0]
    assert (
        first.split(": ")[1].startswith("0 train") and f"({extra.total_steps} transitions" in first
    )
    row = next(csv.DictReader((tmp_path / "c.csv").open()))
    assert row["held_n"] == held[0] and row["fit_n"] == "0"
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), *flags.split(), "--keep", "0", "--keep-warm", "0"])
    assert "nothing to train on" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), *flags.split(), *more, "--targets", "final"])
    assert "--extra trains on whole episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        replay_probe.main([str(replay), *flags.split(), "--extra", "probe/nothing-v0"])
    err = capsys.readouterr().err
    assert "probe/nothing-v0" in err and "Traceback" not in err
