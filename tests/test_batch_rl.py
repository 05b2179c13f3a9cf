"""Smoke test of benchmarks/batch_rl.py's pieces at tiny sizes (seconds)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from sb3_q2opt import datasets

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "batch_rl.py"
_spec = importlib.util.spec_from_file_location("batch_rl", _PATH)
batch_rl = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(batch_rl)


@pytest.fixture()
def args(tmp_path):
    return batch_rl.parse_args(["--quick", "--no-progress", "--out", str(tmp_path / "run")])


def test_quick_args_and_bad_sizes():
    a = batch_rl.parse_args(["--quick"])
    assert a.image_size == 48 and a.gradient_steps == 4 and a.out == "runs/batch_rl_quick"
    with pytest.raises(SystemExit, match="--gradient-steps must be >= 1"):
        batch_rl.parse_args(["--gradient-steps", "0"])


def test_oracle_dataset_round_trip_and_offline_step(args, tmp_path):
    args.episodes = 2
    ds = batch_rl.build_collected(args, tmp_path / "datasets", "oracle")
    again = datasets.load("bingrasp/oracle-v0", data_path=tmp_path / "datasets")
    assert again.total_episodes == ds.total_episodes == 2
    successes = batch_rl.episode_successes(again)
    assert successes.shape == (2,) and successes.all()  # the oracle grasps these two
    for episode in again.iterate_episodes():
        actions = np.asarray(episode.actions)
        assert actions[-1, 5] == 1.0 and np.all(actions[:-1, 5] == -1.0)  # it terminated itself
        obs = episode.observations  # the recipe's rgb_proprio by default: image and state
        assert isinstance(obs, dict) and np.asarray(obs["image"]).dtype == np.uint8
    args.gradient_steps, args.eval_every, args.eval_episodes = 1, 1, 1
    curve, seconds = batch_rl.train_offline("q2f", ds, "oracle", args)
    assert len(curve) == 1 and curve[0][0] == 1 and curve[0][1] in (0.0, 1.0) and seconds > 0
    kept = Path(args.out) / "models" / "q2f_oracle.zip"
    assert kept.is_file()  # every offline model is kept


def test_a_complete_dataset_is_reused_and_an_incomplete_one_rebuilt(args, tmp_path, monkeypatch):
    args.episodes = 2
    root = tmp_path / "datasets"
    first = batch_rl.build_collected(args, root, "scripted")

    def no_collect(*a, **k):
        raise AssertionError("collected again")

    monkeypatch.setattr(batch_rl.datasets, "collect", no_collect)
    again = batch_rl.build_collected(args, root, "scripted")
    assert again.total_episodes == first.total_episodes == 2
    args.episodes = 3  # another size: the old one is removed and collected anew
    with pytest.raises(AssertionError, match="collected again"):
        batch_rl.build_collected(args, root, "scripted")
    assert not (root / "bingrasp" / "scripted-v0").exists()


def test_settings_and_observation_reach_every_model(tmp_path):
    a = batch_rl.parse_args(["--quick", "--obs-mode", "rgb", "--set", "kappa=0.5", "tau=0.01"])
    env = batch_rl._make_vec(a, "train", 0)
    model = batch_rl._new_model("q2r", env, a, learning_starts=0)
    assert model.kappa == 0.5 and model.tau == 0.01 and model.batch_size == a.batch_size
    assert len(model.observation_space.shape) == 3  # rgb: one image, CnnPolicy
    env.close()
    with pytest.raises(SystemExit, match="--set"):
        batch_rl.parse_args(["--set", "kappa"])
    with pytest.raises(SystemExit, match="--oracle-epsilon"):
        batch_rl.parse_args(["--oracle-epsilon", "1.5"])


def test_oracle_success_runs_the_envs_oracle(args):
    rate = batch_rl.oracle_success(args, "test", 2)
    assert 0.0 <= rate <= 1.0 and rate * 2 == int(rate * 2)


def test_results_table_layout(args):
    final = {(m, d): 0.25 for m in batch_rl.METHODS for d in batch_rl.DATASETS}
    collected = {"online": 0.1, "scripted": 0.4, "oracle": 1.0}
    table = batch_rl.results_table(args, collected, 0.5, final).splitlines()
    assert table[0].endswith("| QT-Opt | Q2R-Opt | Q2F-Opt |")
    assert table[3] == ("| scripted exploration policy (40%; paper 46%) | 0.25 | 0.25 | 0.25 |")
    assert table[-1] == "| *online QT-Opt policy itself (reference)* | 0.50 | | |"


def _finished_run(args, folder: Path, image_size: int | None = None) -> int:
    """A learn_bingrasp.py --keep-replay folder in little: model.zip and replay_buffer.pkl of a
    short QT-Opt run; the number of transitions its replay holds."""
    a = batch_rl.parse_args(["--quick", "--no-progress"])
    a.image_size = image_size or args.image_size
    env = batch_rl._make_vec(a, "train", 3)
    model = batch_rl._new_model(
        "qtopt", env, a, buffer_size=100, learning_starts=20, exploration_steps=20
    )
    model.learn(30)
    folder.mkdir(parents=True)
    model.save(folder / "model.zip")
    model.save_replay_buffer(folder / "replay_buffer.pkl")
    env.close()
    return model.replay_buffer.size()


def test_an_online_run_elsewhere_gives_the_online_dataset_and_reference(args, tmp_path):
    run = tmp_path / "experiment1" / "qtopt"
    held = _finished_run(args, run)
    argv = ["--quick", "--no-progress", "--out", str(tmp_path / "b"), "--online-run", str(run)]
    argv += ["--datasets", "online", "--methods", "qtopt"]
    summary = batch_rl.main(argv)
    assert summary["dataset_steps"]["online"] == held  # every transition of its replay
    assert 0.0 <= summary["online_success"] <= 1.0
    saved = json.loads((tmp_path / "b" / "models" / "online_qtopt.json").read_text())
    assert saved["run"] == str(run.resolve())
    assert not (tmp_path / "b" / "models" / "online_qtopt.zip").exists()  # no run trained here
    assert f"online run the replay of {run}" in (tmp_path / "b" / "results.md").read_text()
    # again: the dataset and the reference are reused, not exported and scored anew
    (run / "replay_buffer.pkl").write_bytes(b"gone")
    assert batch_rl.main(argv)["online_success"] == summary["online_success"]


def test_a_bad_online_run_is_one_line(args, tmp_path):
    with pytest.raises(SystemExit, match="no model.zip there"):
        batch_rl.parse_args(["--online-run", str(tmp_path)])
    other = tmp_path / "other"
    _finished_run(args, other, image_size=40)  # another image size than --quick's 48
    argv = ["--quick", "--no-progress", "--out", str(tmp_path / "b"), "--online-run", str(other)]
    with pytest.raises(SystemExit, match="its model does not fit this run's --image-size 48") as e:
        batch_rl.main([*argv, "--datasets", "online", "--methods", "qtopt"])
    assert "\n" not in str(e.value)


def test_an_interrupted_run_resumes_at_its_first_unfinished_model(args, tmp_path, monkeypatch):
    argv = ["--quick", "--no-progress", "--out", str(tmp_path / "b"), "--datasets", "scripted"]
    argv += ["--methods", "qtopt", "q2r"]
    first = batch_rl.main(argv)
    models = tmp_path / "b" / "models"
    assert sorted(f.name for f in models.glob("*.json")) == [
        "q2r_scripted.json",
        "qtopt_scripted.json",
    ]
    (models / "q2r_scripted.json").unlink()  # as if stopped while q2r trained
    trained = []
    real = batch_rl.Q2Opt.learn_offline

    def counted(self, *a, **kw):
        trained.append(self.variant)
        return real(self, *a, **kw)

    monkeypatch.setattr(batch_rl.Q2Opt, "learn_offline", counted)
    again = batch_rl.main(argv)
    assert set(trained) == {"q2r"}  # qtopt's model and curve were reused
    assert again["final"]["qtopt/scripted"] == first["final"]["qtopt/scripted"]
    assert again["timings_s"]["qtopt on scripted"] == first["timings_s"]["qtopt on scripted"]
    # other training settings, or --fresh: trained again
    more = batch_rl.parse_args(argv)
    more.gradient_steps += 1
    ds = datasets.load("bingrasp/scripted-v0", data_path=tmp_path / "b" / "datasets")
    trained.clear()
    assert batch_rl.train_offline("qtopt", ds, "scripted", more)[0][-1][0] == 5
    assert set(trained) == {"qtopt"}
    trained.clear()
    batch_rl.main([*argv, "--fresh"])
    assert set(trained) == {"qtopt", "q2r"}


def test_a_model_stopped_mid_training_resumes_at_its_last_curve_point(tmp_path, monkeypatch):
    argv = ["--quick", "--no-progress", "--out", str(tmp_path / "b"), "--datasets", "scripted"]
    args = batch_rl.parse_args([*argv, "--methods", "qtopt"])  # 4 gradient steps, eval every 2
    batch_rl.main([*argv, "--methods", "qtopt"])  # builds the dataset
    ds = datasets.load("bingrasp/scripted-v0", data_path=tmp_path / "b" / "datasets")
    models = tmp_path / "b" / "models"
    (models / "qtopt_scripted.json").unlink()
    calls = []
    real = batch_rl.Q2Opt.learn_offline

    def killed_on_the_second_chunk(self, *a, **kw):
        calls.append(kw["gradient_steps"])
        if len(calls) == 2:
            raise KeyboardInterrupt  # as a session's end stops the run
        return real(self, *a, **kw)

    monkeypatch.setattr(batch_rl.Q2Opt, "learn_offline", killed_on_the_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        batch_rl.train_offline("qtopt", ds, "scripted", args)
    partial = json.loads((models / "qtopt_scripted.partial.json").read_text())
    assert [n for n, _ in partial["curve"]] == [2]
    assert (models / "qtopt_scripted.partial.zip").is_file()
    assert not (models / "qtopt_scripted.json").exists()  # not finished

    def counted(self, *a, **kw):
        calls.append(kw["gradient_steps"])
        return real(self, *a, **kw)

    calls.clear()
    monkeypatch.setattr(batch_rl.Q2Opt, "learn_offline", counted)
    curve, _ = batch_rl.train_offline("qtopt", ds, "scripted", args)
    assert calls == [2]  # only the last two gradient steps were trained again
    assert curve[0] == tuple(partial["curve"][0]) and [n for n, _ in curve] == [2, 4]
    model = batch_rl.Q2Opt.load(models / "qtopt_scripted.zip")
    assert model._n_updates == 4  # the resumed model carried its update count on
    assert not (models / "qtopt_scripted.partial.json").exists()
    assert not (models / "qtopt_scripted.partial.zip").exists()
    # a partial model made with other settings is not resumed: trained from step 0
    (models / "qtopt_scripted.json").unlink()
    calls.clear()
    monkeypatch.setattr(batch_rl.Q2Opt, "learn_offline", killed_on_the_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        batch_rl.train_offline("qtopt", ds, "scripted", args)
    other = batch_rl.parse_args([*argv, "--methods", "qtopt"])
    other.curve_episodes += 1
    calls.clear()
    monkeypatch.setattr(batch_rl.Q2Opt, "learn_offline", counted)
    batch_rl.train_offline("qtopt", ds, "scripted", other)
    assert calls == [2, 2]
