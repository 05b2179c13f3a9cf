"""benchmarks/contact_probe.py: the kind of each step and the per-kind tally, exact; one real
scripted episode on BinGrasp."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.evaluation import evaluate
from sb3_q2opt.protocol import make_named_policy
from sb3_q2opt.rollout import Episode

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "contact_probe.py"
_spec = importlib.util.spec_from_file_location("contact_probe", _PATH)
contact_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(contact_probe)


def _action(dz: float, close: bool) -> list[float]:
    return [0.0, 0.0, dz, 0.0, 1.0 if close else -1.0, -1.0]


def _episode(actions, terminations, step_infos) -> Episode:
    """A finished episode of rollout.Episode's layout: the reset's info, then each step's."""
    n = len(actions)
    return Episode(
        actions=np.asarray(actions),
        rewards=np.zeros(n),
        terminations=np.asarray(terminations),
        truncations=np.zeros(n, bool),
        infos=[{}, *step_infos],
    )


def test_each_step_gets_its_kind():
    actions = np.array(
        [
            _action(-1, False),
            _action(0.5, False),
            _action(-1, True),
            _action(-1, True),
            _action(0, False),
            _action(0, True),
            _action(0, True),
        ]
    )
    last = np.array([False] * 6 + [True])
    assert contact_probe.step_kinds(actions, last) == [
        "open, down",
        "open, other",
        "closing",
        "closed",
        "open, other",
        "closing",
        "last step",
    ]


def test_tally_counts_steps_high_force_steps_and_force_by_kind():
    actions = np.array([_action(-1, False), _action(-1, True), _action(0, True)])
    forces = [10.0, 80.0, 60.0]
    ep = _episode(actions, [False, False, True], [{"max_contact_force": f} for f in forces])
    counts = contact_probe.tally([ep, ep], threshold=50.0)
    assert dict(counts["open, down"]) == {"steps": 2, "high": 0, "force": 20.0}
    assert dict(counts["closing"]) == {"steps": 2, "high": 2, "force": 160.0}
    assert dict(counts["last step"]) == {"steps": 2, "high": 2, "force": 120.0}


def test_a_real_scripted_episode_has_one_kind_per_step():
    env = gym.make("BinGrasp-v1", image_size=32, object_split="test", obs_mode="rgb_proprio")
    [ep] = evaluate(make_named_policy(env, "scripted", 0), env, 1, 4)
    kinds = contact_probe.step_kinds(ep.actions, ep.terminations)
    assert len(kinds) == len(ep.actions) and kinds[-1] == "last step"
    assert "closing" in kinds  # the script closes before it stops
    counts = contact_probe.tally([ep], env.unwrapped.high_force_threshold)
    assert sum(c["steps"] for c in counts.values()) == len(ep.actions)
    env.close()


def test_success_is_split_by_the_first_close_force():
    def episode(kinds_forces, success):
        acts = {"down": _action(-1, False), "close": _action(-1, True), "stop": _action(0, True)}
        names = [k for k, _ in kinds_forces]
        return _episode(
            np.array([acts[k] for k in names]),
            [k == "stop" for k in names],
            [{"max_contact_force": f} for _, f in kinds_forces[:-1]]
            + [{"max_contact_force": kinds_forces[-1][1], "is_success": success}],
        )

    episodes = [
        episode([("down", 5.0), ("close", 90.0), ("stop", 10.0)], True),  # pressed, grasped
        episode([("down", 5.0), ("close", 20.0), ("stop", 10.0)], False),  # light, missed
        episode([("close", 60.0), ("stop", 10.0)], False),  # pressed, missed
        episode([("down", 5.0), ("stop", 99.0)], True),  # closes only with the stop
    ]
    assert contact_probe.success_by_close_force(episodes, 50.0) == {
        "pressed": (1, 2),
        "light": (0, 1),
        "no close": (1, 1),
    }
