"""benchmarks/stop_probe.py: last actions sorted by what the gripper did, the critic's scores of
the stop against continuing, calibration on fresh episodes and on a replay buffer."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer

from sb3_q2opt.rollout import Episode

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "stop_probe.py"
_spec = importlib.util.spec_from_file_location("stop_probe", _PATH)
stop_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stop_probe)

OPEN_STATE = np.array([0.0, 0.0, 0.02, 5.0], np.float32)  # command open
EMPTY = np.array([1.0, 0.99, 0.02, 5.0], np.float32)  # closed on nothing
HOLDING = np.array([1.0, 0.5, 0.02, 5.0], np.float32)  # closed on something


def act(close: bool, stop: bool) -> np.ndarray:
    a = np.zeros(6, np.float32)
    a[4], a[5] = (1.0 if close else -1.0), (1.0 if stop else -1.0)
    return a


class _Fixed:
    """A policy that always takes ``action``."""

    def __init__(self, action):
        self.action = action

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return self.action.copy(), state


def test_stop_groups():
    assert stop_probe.stop_group(OPEN_STATE, act(True, True)) == "close and stop"
    assert stop_probe.stop_group(OPEN_STATE, act(False, True)) == "stop open"
    assert stop_probe.stop_group(EMPTY, act(True, True)) == "stop closed on nothing"
    assert stop_probe.stop_group(HOLDING, act(True, True)) == "stop holding"
    assert stop_probe.stop_group(HOLDING, act(True, False)) == "no stop"
    ep = Episode(
        np.stack([act(False, False), act(True, True)]),
        np.zeros(2),
        np.array([False, True]),
        np.zeros(2, bool),
        [{}, {}, {"is_success": True}],
        observations=[{"state": OPEN_STATE}] * 3,
    )
    assert stop_probe.last_state_group(ep) == "close and stop"


def test_auc_is_exact():
    assert stop_probe.auc([0.9, 0.8], [0.1, 0.2]) == 1.0
    assert stop_probe.auc([0.1], [0.9]) == 0.0
    assert stop_probe.auc([0.5, 0.9], [0.5]) == pytest.approx(0.75)  # a tie counts half
    assert np.isnan(stop_probe.auc([], [0.5]))


def test_continuing_candidates_never_stop_and_keep_the_move():
    space = spaces.Box(-1.0, 1.0, (6,), np.float32)
    taken = np.array([0.3, -0.2, 0.1, 0.0, 1.0, 1.0], np.float32)
    cands = stop_probe.continuing_candidates(taken, space, 50, np.random.default_rng(0))
    assert cands.shape == (51, 6)
    assert np.all(cands[:, 5] == -1.0)  # terminate off
    np.testing.assert_array_equal(cands[0, :5], taken[:5])  # the same move without the stop
    assert set(np.unique(cands[1:, 4])) == {-1.0, 1.0}  # gripper open or closed
    assert np.all(np.abs(cands) <= 1.0)


class _Critic:
    """score_actions: ψ = the action's x (dim 0), so that tests know every score."""

    class policy:  # noqa: N801 - stands in for model.policy
        @staticmethod
        def score_actions(obs, actions):
            a = np.asarray(actions, np.float32)
            return a[..., 0]  # (S, A) for one observation: (S,); (B, S, A): (B, S)


def test_summary_and_probe_compare_the_stop_with_continuing():
    eps = []
    for x, won in ((0.9, True), (0.7, False), (0.8, False)):
        taken = act(True, True)
        taken[0] = x
        eps.append(
            Episode(
                taken[None],
                np.zeros(1),
                np.array([True]),
                np.zeros(1, bool),
                [{}, {"is_success": won}],
                observations=[{"state": OPEN_STATE}] * 2,
            )
        )
    model = _Critic()
    model.action_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
    rows = stop_probe.probe(model, eps, candidates=200)
    assert [r["group"] for r in rows] == ["close and stop"] * 3
    assert [r["psi_taken"] for r in rows] == pytest.approx([0.9, 0.7, 0.8])
    assert [r["psi_same_no_stop"] for r in rows] == pytest.approx([0.9, 0.7, 0.8])
    assert all(r["psi_best_continue"] > 0.95 for r in rows)  # some random x near 1
    (ok, bad, both) = stop_probe.summary(rows)
    assert (ok["outcome"], ok["episodes"], bad["episodes"], both["episodes"]) == (
        "success",
        1,
        2,
        3,
    )
    assert both["success"] == pytest.approx(1 / 3)  # against a mean ψ of 0.8: over-confident
    assert both["psi_taken"] == pytest.approx(0.8)
    assert both["auc"] == 1.0 and both["continue_scores_higher"] == 1.0


def test_replay_calibration_reads_the_terminal_transitions_by_group():
    obs_space = spaces.Dict({"state": spaces.Box(0.0, 20.0, (4,), np.float32)})
    act_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
    buf = DictReplayBuffer(8, obs_space, act_space, device="cpu")
    transitions = [  # state, close, stop, x (= ψ), reward
        (OPEN_STATE, False, False, 0.0, -0.01),  # not terminal: ignored
        (OPEN_STATE, True, True, 0.9, 1.0),
        (OPEN_STATE, True, True, 0.2, 0.0),
        (HOLDING, True, True, 0.6, 1.0),
        (EMPTY, True, True, 0.1, 0.0),
    ]
    for state, close, stop, x, r in transitions:
        a = act(close, stop)
        a[0] = x
        o = {"state": state[None]}
        buf.add(o, o, a[None], np.array([r]), np.array([stop]), [{}])
    rows = {r["group"]: r for r in stop_probe.replay_calibration(_Critic(), buf)}
    assert set(rows) == {"close and stop", "stop holding", "stop closed on nothing"}
    cs = rows["close and stop"]
    assert (cs["in_replay"], cs["scored"]) == (2, 2)
    assert cs["reward"] == pytest.approx(0.5) and cs["psi_taken"] == pytest.approx(0.55)
    assert cs["auc"] == 1.0
    assert rows["stop holding"]["reward"] == 1.0 and np.isnan(rows["stop holding"]["auc"])
    newest = stop_probe.replay_calibration(_Critic(), buf, rows=1)
    assert {r["group"]: r["psi_taken"] for r in newest}["close and stop"] == pytest.approx(0.2)
    # age bins: transitions back from the newest (the EMPTY stop is age 0, 0.2's close age 2)
    binned = stop_probe.replay_calibration(_Critic(), buf, ages=[3])
    cs = [r for r in binned if r["group"] == "close and stop"]
    assert [(r["ages"], r["psi_taken"]) for r in cs] == [
        ("0-3", pytest.approx(0.2)),
        ("3-5", pytest.approx(0.9)),
    ]


def test_replay_calibration_reads_a_full_buffer_from_its_oldest_row():
    obs_space = spaces.Dict({"state": spaces.Box(0.0, 20.0, (4,), np.float32)})
    buf = DictReplayBuffer(3, obs_space, spaces.Box(-1.0, 1.0, (6,), np.float32), device="cpu")
    for x in (0.1, 0.2, 0.3, 0.4):  # four close-and-stops into three rows: 0.1 is overwritten
        a = act(True, True)
        a[0] = x
        o = {"state": OPEN_STATE[None]}
        buf.add(o, o, a[None], np.array([1.0]), np.array([True]), [{}])
    assert buf.full and buf.pos == 1
    (row,) = stop_probe.replay_calibration(_Critic(), buf, rows=2)
    assert row["in_replay"] == 3 and row["psi_taken"] == pytest.approx(0.35)  # 0.3 and 0.4


def test_bad_input_is_one_clear_line(capsys, tmp_path):
    with pytest.raises(SystemExit):
        stop_probe.main([str(tmp_path / "missing.zip")])
    assert "no such model" in capsys.readouterr().err
    model = tmp_path / "m.zip"
    model.write_bytes(b"")
    with pytest.raises(SystemExit):
        stop_probe.main([str(model), "--replay", str(tmp_path / "none.pkl")])
    assert "--replay needs one model and an existing buffer .pkl" in capsys.readouterr().err


def test_a_real_model_on_real_episodes_writes_one_row_per_episode(tmp_path, fast, capsys):
    import csv

    import gymnasium as gym

    import grasp_gym  # noqa: F401 - registers BinGrasp-v1
    from sb3_q2opt import Q2Opt

    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    Q2Opt("MultiInputPolicy", env, variant="q2f", **fast).save(tmp_path / "m.zip")
    env.close()
    out = tmp_path / "rows.csv"
    argv = [str(tmp_path / "m.zip"), "--episodes", "2", "--image-size", "40", "--candidates", "8"]
    stop_probe.main([*argv, "--csv", str(out), "--move-first", "--close-in-place"])
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    # learn_bingrasp's test episodes of seed 0: as the model acts, then with each wrapper
    assert [r["seed"] for r in rows] == ["2", "3"] * 3
    assert [Path(r["model"]).name for r in rows] == (
        ["m.zip"] * 2 + ["m.zip [move-first]"] * 2 + ["m.zip [close-in-place]"] * 2
    )
    assert all(r["group"] in stop_probe.GROUPS for r in rows)
    printed = capsys.readouterr().out
    assert "group | outcome | episodes | success" in printed
    assert "move before closing (MoveBeforeClose, min move 0.1, at most 3 per episode)" in printed
    assert "close in place (CloseInPlace, min move 0.1)" in printed


def test_look_before_stop_splits_only_a_close_and_stop_from_an_open_gripper():
    grasp = act(True, True)
    grasp[:4] = (0.3, -0.1, -0.5, 0.2)
    looked, _ = stop_probe.LookBeforeStop(_Fixed(grasp)).predict({"state": OPEN_STATE})
    np.testing.assert_array_equal(looked[:5], grasp[:5])  # the same move and close ...
    assert looked[5] == -1.0  # ... without the stop
    for state, action in ((HOLDING, act(True, True)), (OPEN_STATE, act(False, True))):
        same, _ = stop_probe.LookBeforeStop(_Fixed(action)).predict({"state": state})
        np.testing.assert_array_equal(same, action)  # a stop after a close, or open: unchanged


def test_move_before_close_defers_a_moving_close_at_most_max_defers_times_per_episode():
    grasp = act(True, True)
    grasp[:4] = (0.3, -0.1, -0.5, 0.2)
    mover = stop_probe.MoveBeforeClose(_Fixed(grasp), min_move=0.1, max_defers=2)
    start = np.array([True])
    first, _ = mover.predict({"state": OPEN_STATE}, episode_start=start)
    np.testing.assert_array_equal(first[:4], grasp[:4])  # the same move ...
    assert first[4] == -1.0 and first[5] == -1.0  # ... open, no stop
    second, _ = mover.predict({"state": OPEN_STATE}, episode_start=np.array([False]))
    assert second[4] == -1.0
    third, _ = mover.predict({"state": OPEN_STATE}, episode_start=np.array([False]))
    np.testing.assert_array_equal(third, grasp)  # two deferred: the third closes as chosen
    again, _ = mover.predict({"state": OPEN_STATE}, episode_start=start)
    assert again[4] == -1.0 and mover.deferred == 3  # a new episode counts again
    still = act(True, True)
    still[:4] = (0.05, -0.05, 0.0, 0.08)  # within min_move: closes in place as chosen
    for state, action in ((OPEN_STATE, still), (HOLDING, grasp), (OPEN_STATE, act(False, True))):
        same, _ = stop_probe.MoveBeforeClose(_Fixed(action)).predict({"state": state})
        np.testing.assert_array_equal(same, action)  # small move, already closed, or no close


def test_close_in_place_makes_a_moving_close_in_place_or_as_the_move_whichever_scores_higher():
    class _Model:
        def __init__(self, action, prefer_here):
            self.action, self.prefer_here, self.scored = action, prefer_here, []
            self.policy = self

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return self.action.copy(), state

        def score_actions(self, obs, actions):
            self.scored.append(actions)
            return np.array([0.2, 0.7]) if self.prefer_here else np.array([0.7, 0.2])

    grasp = act(True, True)
    grasp[:4] = (0.3, -0.1, -0.5, 0.2)
    here_model = _Model(grasp, prefer_here=True)
    placer = stop_probe.CloseInPlace(here_model)
    here, _ = placer.predict({"state": OPEN_STATE})
    np.testing.assert_array_equal(here, [0, 0, 0, 0, 1, 1])  # the close and stop, no motion
    move, scored_here = here_model.scored[0]
    # the move alone, open and not stopping
    np.testing.assert_array_equal(move, np.float32([0.3, -0.1, -0.5, 0.2, -1, -1]))
    np.testing.assert_array_equal(scored_here, here)
    placer = stop_probe.CloseInPlace(_Model(grasp, prefer_here=False))
    moved, _ = placer.predict({"state": OPEN_STATE})
    np.testing.assert_array_equal(moved, move)
    assert (placer.in_place, placer.moved) == (0, 1)
    still = act(True, True)
    still[:4] = (0.05, -0.05, 0.0, 0.08)
    for state, action in ((OPEN_STATE, still), (HOLDING, grasp), (OPEN_STATE, act(False, True))):
        model = _Model(action, prefer_here=True)
        same, _ = stop_probe.CloseInPlace(model).predict({"state": state})
        np.testing.assert_array_equal(same, action)  # small move, already closed, or no close
        assert model.scored == []


def test_against_own_counts_gains_losses_and_episodes_out_of_steps():
    def episode(success: bool, stop: bool, steps: int) -> Episode:
        actions = np.stack([act(False, False)] * (steps - 1) + [act(True, stop)])
        return Episode(
            actions,
            np.zeros(steps),
            np.array([False] * (steps - 1) + [stop]),
            np.array([False] * (steps - 1) + [not stop]),
            [{}] * steps + [{"is_success": success}],
            observations=[{"state": OPEN_STATE}] * (steps + 1),
        )

    own = [{"success": s, "length": n} for s, n in ((True, 2), (False, 4), (False, 6))]
    other = [episode(False, True, 3), episode(True, True, 5), episode(False, False, 20)]
    assert stop_probe.against_own(own, other) == (
        "success 0.33 on the same episodes (+1 / -1), 9.3 steps (own: 4.0), 1 out of steps"
    )
