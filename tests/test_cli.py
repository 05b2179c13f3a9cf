"""The ``q2opt`` command and its library (q2opt.evaluation, q2opt.progress): a tiny end-to-end
train/eval run, progress lines off a terminal, ``--threads``, one-line errors for bad input."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym import ScriptedGraspPolicy
from q2opt import cli, recipe
from q2opt.evaluation import (
    EVAL_CSV_FIELDS,
    evaluate,
    mean_return,
    result_line,
    scripted_success,
    success_rate,
)
from q2opt.progress import ProgressLine, ProgressLogCallback
from sb3_q2opt import Q2Opt, datasets
from sb3_q2opt.rollout import Episode

#: A training run of a few seconds.
TINY_TRAIN = [
    "train",
    "--env",
    "BinGrasp-v1",
    "--image-size",
    "48",
    "--timesteps",
    "40",
    "--exploration-steps",
    "20",
    "--learning-starts",
    "10",
    "--batch-size",
    "8",
    "--buffer-size",
    "200",
    "--eval-freq",
    "20",
    "--eval-episodes",
    "1",
    "--final-episodes",
    "2",
    "--seed",
    "3",
    "--pretrain-episodes",
    "2",
    "--pretrain-steps",
    "3",
    "--pretrain-workers",
    "1",
]  # fmt: skip  (the recipe's warm start, at 2 episodes and 3 offline steps)


@pytest.fixture(autouse=True)
def _restore_threads(monkeypatch):
    """main() sets torch's thread count and OMP_NUM_THREADS: undo both after each test."""
    threads = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny training run (stdout captured: not a terminal) shared by the tests below."""
    out = tmp_path_factory.mktemp("run")
    threads = torch.get_num_threads()
    printed = io.StringIO()
    minari_path = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(out / "datasets")  # where the warm start is recorded
    try:
        with contextlib.redirect_stdout(printed):
            rc = cli.main([*TINY_TRAIN, "--out", str(out), "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
        os.environ.pop("OMP_NUM_THREADS", None)
        if minari_path is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = minari_path
    return rc, out, printed.getvalue()


def test_train_writes_model_csv_plot_and_summary(trained):
    rc, out, printed = trained
    assert rc == 0
    for name in ("model.zip", "eval.csv", "learning_curve.png", "config.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert tuple(rows[0]) == EVAL_CSV_FIELDS
    assert len(rows) >= 3  # evaluations at 20 and 40 steps, then the final one
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    assert int(rows[-1]["episodes"]) == 2 and int(rows[-1]["timesteps"]) == 40
    assert "success rate" in printed
    assert "scripted exploration policy on the same episodes" in printed
    # too short to level off: the last model is the final policy, no snapshot ensemble
    assert "checkpoint freq 5000, snapshot from None" in printed.splitlines()[0]
    assert not (out / "ensemble.zip").exists() and "snapshot ensemble" not in printed


def test_train_header_and_progress_lines_off_a_terminal(trained):
    _, _, printed = trained
    lines = printed.splitlines()
    assert lines[0].startswith("q2opt train: env BinGrasp-v1") and "threads 1" in lines[0]
    progress = [ln for ln in lines if ln.startswith("q2opt train: ") and "env steps/s" in ln]
    assert progress, printed  # at least the closing line
    assert "40/40 env steps (100%)" in progress[-1] and "episodes" in progress[-1]
    assert any(ln.startswith("q2opt eval at 20 env steps: success") for ln in lines)
    assert any(ln.startswith("q2opt final eval: 2/2 episodes") for ln in lines)


def test_eval_command_threads_and_progress(trained, capsys):
    _, out, _ = trained
    rc = cli.main(["eval", str(out / "model.zip"), "--episodes", "2", "--threads", "2"])
    assert rc == 0
    assert torch.get_num_threads() == 2 and os.environ["OMP_NUM_THREADS"] == "2"
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("q2opt eval: model ") and lines[0].endswith("threads 2")
    assert "image_size 48" in lines[0].replace("'image_size': ", "image_size ")
    assert any(ln.startswith("q2opt eval: 2/2 episodes") for ln in lines)
    result = [ln for ln in lines if ln.startswith("success rate ")]
    assert len(result) == 1 and result[0].endswith("over 2 episodes")


def test_no_progress_prints_no_progress_lines(trained, capsys):
    _, out, _ = trained
    rc = cli.main(["eval", str(out / "model.zip"), "--episodes", "2", "--no-progress"])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3  # the header, the result and BinGrasp's re-grasp count
    assert lines[2].startswith("closed on nothing in")
    assert "threads " + str(cli.default_threads()) in lines[0]


def test_main_job_is_the_default(monkeypatch, capsys):
    seen = {}

    def fake_train(args):
        seen.update(vars(args))
        return 0

    monkeypatch.setattr(cli, "cmd_train", fake_train)
    assert cli.main([]) == 0
    assert "running the main job" in capsys.readouterr().out
    job = cli.MAIN_JOB
    assert (seen["timesteps"], seen["image_size"]) == (job["timesteps"], 64)
    assert seen["variant"] == job["variant"] == "q2r"
    assert cli.build_parser().parse_args(["train"]).variant == "q2f"  # train's own default
    assert (seen["pretrain_episodes"], seen["pretrain_steps"]) == (
        job["pretrain_episodes"],
        job["pretrain_steps"],
    )
    assert seen["threads"] == cli.default_threads() == torch.get_num_threads()


def test_default_threads_is_half_the_cpus_at_most_four():
    n = cli.default_threads()
    assert 1 <= n <= 4
    assert n == max(1, min(4, len(os.sched_getaffinity(0)) // 2))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "does-not-exist.zip"], "no such model file"),
        (["train", "--dataset", "nobody/nothing-v0", "--out", "{tmp}"], "nobody/nothing-v0"),
        (["train", "--image-size", "4", "--timesteps", "5", "--out", "{tmp}"], "image_size"),
        (["train", "--risk", "bogus(1)", "--image-size", "48", "--out", "{tmp}"], "bogus"),
        (["train", "--env", "NoSuchEnv-v9", "--out", "{tmp}"], "cannot make env"),
        (["train", "--pretrain", "nobody/nothing-v0", "--out", "{tmp}"], "--pretrain: "),
        (["train", "--pretrain-steps", "5", "--preset", "paper", "--out", "{tmp}"], "has none"),
        (["train", "--pretrain-steps", "5", "--pretrain-episodes", "0", "--out", "{tmp}"], "off"),
        (["train", "--pretrain", "a/b-v0", "--dataset", "a/b-v0", "--out", "{tmp}"], "use one"),
        (["train", "--pretrain-episodes", "3", "--dataset", "a/b-v0", "--out", "{tmp}"], "use one"),
        (["train", "--pretrain", "a/b-v0", "--pretrain-episodes", "3", "--out", "{tmp}"], "yours"),
        (["train", "--pretrain", "a/b-v0", "--pretrain-steps", "-1", "--out", "{tmp}"], ">= 0"),
        (["train", "--pretrain-episodes", "-1", "--out", "{tmp}"], ">= 0"),
        (["train", "--env", "CartPole-v1", "--pretrain-episodes", "3", "--out", "{tmp}"], "no wa"),
        (["train", "--pretrain-episodes", "3", "--distributed", "--out", "{tmp}"], "one process"),
        (["train", "--buffer-size", str(10**9), "--out", "{tmp}"], "does not fit in memory"),
        (["train", "--snapshot-from", "5", "--no-snapshot", "--out", "{tmp}"], "use one"),
        (["train", "--timesteps", "100", "--snapshot-from", "100", "--out", "{tmp}"], "1 model(s)"),
    ],
)
def test_user_errors_are_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    argv = [a.replace("{tmp}", str(tmp_path / "out")) for a in argv]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("q2opt: error:") and err.count("\n") == 1
    assert message in err
    assert "Traceback" not in err
    assert not list((tmp_path / "datasets").glob("q2opt-recipe/*"))  # nothing recorded first


@pytest.mark.parametrize("flag", ["--timesteps", "--threads"])
def test_argparse_rejects_bad_numbers(capsys, flag):
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", flag, "0"])
    assert exc.value.code == 2
    assert "expected an integer >= 1" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------- #
# the library
# --------------------------------------------------------------------------------------------- #


def _episode(success: bool | None, reward: float = 0.0) -> Episode:
    info = {} if success is None else {"is_success": success}
    return Episode(
        actions=np.zeros((1, 6)),
        rewards=np.array([reward]),
        terminations=np.array([True]),
        truncations=np.array([False]),
        infos=[{}, info],
    )


def test_success_rate():
    assert success_rate([_episode(True), _episode(False), _episode(True), _episode(None)]) == 0.5
    assert np.isnan(success_rate([]))


def test_mean_return():
    assert mean_return([_episode(True, 1.0), _episode(False, -0.5)]) == 0.25
    assert np.isnan(mean_return([]))


def test_result_line_is_a_success_rate_or_for_envs_without_one_the_mean_return():
    grasps = [_episode(True, 1.0), _episode(False), _episode(False), _episode(True, 1.0)]
    assert result_line(grasps) == "success rate 0.500 over 4 episodes"
    pendulum = [_episode(None, -100.0), _episode(None, -200.0)]
    assert result_line(pendulum) == (
        "mean return -150.0 ± 50.0 over 2 episodes (the env reports no info['is_success'])"
    )


def test_train_on_an_env_without_success_prints_and_plots_its_return(tmp_path, capsys):
    out = tmp_path / "pendulum"
    argv = ["train", "--env", "Pendulum-v1", "--variant", "q2r", "--timesteps", "40"]
    argv += ["--eval-freq", "20", "--eval-episodes", "1", "--final-episodes", "2"]
    assert cli.main([*argv, "--set", "learning_starts=10", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("q2opt eval at 20 env steps: mean return -") for ln in lines)
    final = [ln for ln in lines if ln.startswith("mean return ")]
    assert len(final) == 1 and "over 2 episodes (the env reports no" in final[0], lines
    assert not any("success" in ln for ln in lines if ln.startswith("q2opt final eval"))
    assert (out / "learning_curve.png").is_file()
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert [int(r["timesteps"]) for r in rows] == [20, 40, 40]
    assert all(float(r["mean_reward"]) < 0 for r in rows)


def test_offline_training_on_another_projects_dataset_takes_its_env(tmp_path, capsys, monkeypatch):
    """A Minari dataset made without q2opt (Pendulum, random actions, Minari's own API) trains
    offline with no --env: the env is the one the dataset was recorded on, not BinGrasp."""
    import minari
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    env = gym.make("Pendulum-v1", max_episode_steps=20)
    episodes = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        observations, actions = [obs], []
        for _ in range(20):
            actions.append(env.action_space.sample())
            observations.append(env.step(actions[-1])[0])
        episodes.append(
            EpisodeBuffer(
                observations=np.array(observations),
                actions=np.array(actions),
                rewards=[-1.0] * 20,
                terminations=[False] * 20,
                truncations=[False] * 19 + [True],
            )
        )
    with pytest.warns(UserWarning):  # Minari asks for an author and a description
        minari.create_dataset_from_buffers("test/pendulum-v0", episodes, env=env)
    env.close()
    argv = ["train", "--dataset", "test/pendulum-v0", "--variant", "q2r", "--gradient-steps", "5"]
    assert cli.main([*argv, "--final-episodes", "1", "--out", str(tmp_path / "off")]) == 0
    shown = capsys.readouterr().out
    assert "env Pendulum-v1" in shown.splitlines()[0]
    assert "offline q2r on test/pendulum-v0: mean return " in shown
    model = Q2Opt.load(tmp_path / "off" / "model.zip")
    assert model.observation_space.shape == (3,) and model.q2opt_env["id"] == "Pendulum-v1"
    # named another env: one line before any model is built (not a 472 px replay's MemoryError)
    assert cli.main([*argv, "--env", "BinGrasp-v1", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("q2opt: error: dataset 'test/pendulum-v0': observation space")
    assert err.count("\n") == 1 and "is --env BinGrasp-v1 the env it was recorded on?" in err


def test_evaluate_and_scripted_success_run_the_same_seeded_episodes():
    env = gym.make("BinGrasp-v1", image_size=32, num_objects=3)
    try:
        a = evaluate(ScriptedGraspPolicy(env, seed=4), env, 3, seed=4)
        b = evaluate(ScriptedGraspPolicy(env, seed=4), env, 3, seed=4)
        assert [ep.seed for ep in a] == [4, 5, 6]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.actions, y.actions)
        assert scripted_success(env, 3, seed=4) == success_rate(a)
    finally:
        env.close()
    cartpole = gym.make("CartPole-v1")
    assert scripted_success(cartpole, 1, seed=0) is None  # the env offers no scripted policy
    cartpole.close()


def test_progress_line_is_due_by_work_or_time():
    now = [0.0]
    lines: list[str] = []
    line = ProgressLine(
        "q2opt x", 1000, "env steps", every=100, every_s=30.0, write=lines.append,
        clock=lambda: now[0],
    )  # fmt: skip
    now[0] = 5.0
    assert not line.update(50)  # neither 100 steps nor 30 s
    assert line.update(100, episodes=4, success=0.25)
    assert lines[-1] == "q2opt x: 100/1000 env steps (10%), 20.0 env steps/s, 4 episodes, " \
        "success 0.25, 5 s"  # fmt: skip
    now[0] = 40.0
    assert line.update(120)  # 30 s since the last line
    assert not line.update(120, force=True)  # nothing new since
    assert line.update(130, force=True)
    assert len(lines) == 3
    with pytest.raises(ValueError, match="every"):
        ProgressLine("x", None, "u", every=0)


def test_progress_callback_counts_episodes_and_recent_success():
    lines: list[str] = []
    cb = ProgressLogCallback(10, every=5, write=lines.append, window=2)
    cb.num_timesteps = 0
    steps = [(0, 0, 0), (1, 1, 2), (0, 0, 0), (1, 0, 2), (1, 0, 1)]  # done, success, length
    for t, (done, success, length) in enumerate(steps, start=1):
        cb.num_timesteps = t
        info = {"is_success": bool(success)}
        if done:  # what SB3's Monitor adds at an episode's end
            info["episode"] = {"r": 0.0, "l": length, "t": 0.0}
        cb.locals = {"dones": np.array([bool(done)]), "infos": [info]}
        cb._on_step()
    assert (cb.episodes, list(cb.recent), list(cb.lengths)) == (3, [False, False], [2, 1])
    assert lines == ["q2opt train: 5/10 env steps (50%)" + lines[0].split("(50%)")[1]]
    assert "3 episodes, success 0.00, 1.5 steps/episode, " in lines[0]
    with pytest.raises(ValueError, match="count"):
        ProgressLogCallback(10, count="episodes")


def test_train_uses_the_recipe_and_eval_reads_the_model(trained, capsys):
    rc, out, printed = trained
    model = Q2Opt.load(out / "model.zip")
    # the recipe: BinGrasp's wrist view, its exploration settings and Q2Opt's CPU defaults
    assert set(model.observation_space.spaces) == {"image", "state", "wrist"}
    assert model.observation_space["state"].shape == (4,)
    assert (model.kappa, model.learning_rate, model.target_lag) == (1.0, 1e-3, 100)
    assert tuple(model.random_binary_probs) == (0.5, 0.05)
    assert (model.exploration_mix, model.exploration_epsilon) == (0.2, 0.2)
    # its warm start: 2 scripted episodes recorded under the recipe's id, 3 offline steps, then
    # one update per env step from --learning-starts 10 of 40
    warm = dataclasses.replace(recipe.env_recipe("BinGrasp-v1").warm_start, episodes=2)
    dataset_id = warm.dataset_id("BinGrasp-v1", {"obs_mode": "rgb_wrist_proprio", "image_size": 48})
    assert dataset_id.startswith("q2opt-recipe/bingrasp_rgb_wrist_proprio_48px_scripted2_eps20_s0_")
    assert f"recording the recipe's dataset {dataset_id}: 2 scripted episodes" in printed
    assert datasets.load(dataset_id, data_path=out / "datasets").total_episodes == 2
    assert model._n_updates == 3 + (40 - 10)
    assert "closed on nothing in" in printed  # the re-grasp count of the final evaluation
    assert cli.main(["eval", str(out / "model.zip"), "--episodes", "2", "--threads", "1"]) == 0
    shown = capsys.readouterr().out
    assert "success rate" in shown and "closed on nothing in" in shown


def test_qtopt_learns_at_its_own_rate_in_the_recipe_unless_set(tmp_path):
    """The recipe's per-variant settings: QT-Opt at Adam 3e-4 (docs/results.md 1ag), the others
    at Q2Opt's 1e-3 (the fixture's Q2F-Opt run above); ``--set`` overrides it."""
    v1 = recipe.env_recipe("BinGrasp-v1")
    assert v1.variant_settings == {"qtopt": {"learning_rate": 3e-4}}
    argv = [*TINY_TRAIN, "--variant", "qtopt", "--threads", "1"]
    argv[argv.index("--pretrain-steps") + 1] = "1"
    assert cli.main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert Q2Opt.load(tmp_path / "a" / "model.zip").learning_rate == 3e-4
    set_lr = ["--set", "learning_rate=0.002"]
    assert cli.main([*argv, "--out", str(tmp_path / "b"), *set_lr]) == 0
    assert Q2Opt.load(tmp_path / "b" / "model.zip").learning_rate == 0.002


def test_paper_preset(tmp_path, capsys):
    argv = [*TINY_TRAIN, "--preset", "paper", "--out", str(tmp_path), "--threads", "1"]
    argv[argv.index("--batch-size") + 1] = "4"  # the preset's 4096, overridden for a tiny run
    for flag in ("--pretrain-episodes", "--pretrain-steps"):  # the paper has no warm start
        i = argv.index(flag)
        del argv[i : i + 2]
    assert cli.main(argv) == 0
    model = Q2Opt.load(tmp_path / "model.zip")
    assert (model.kappa, model.learning_rate, model.target_lag, model.batch_size) == (
        0.002,
        1e-4,
        1000,
        4,
    )
    assert set(model.observation_space.spaces) == {"image", "state"}  # the paper's observation
    assert (tuple(model.random_binary_probs), model.exploration_mix) == ((0.5,), 0.0)
    shown = capsys.readouterr().out
    assert "preset paper" in shown and "pretrain" not in shown
    assert "snapshot from None" in shown and "snapshot ensemble" not in shown  # the last model
    assert not (tmp_path / "ensemble.zip").exists()


def test_collect_prints_progress_lines_off_a_terminal(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    # lines by episode count only: on a starved machine a 30 s line may come first
    monkeypatch.setattr(cli, "PROGRESS_SECONDS", 1e9)
    argv = ["collect", "--image-size", "32", "--episodes", "11", "--dataset-id", "test/scripted-v0"]
    assert cli.main([*argv, "--threads", "1"]) == 0
    shown = capsys.readouterr().out
    assert "q2opt collect: 10/11 episodes" in shown and "q2opt collect: 11/11 episodes" in shown


def test_train_pretrain_starts_the_replay_with_a_dataset(tmp_path, capsys, monkeypatch):
    """--pretrain: the online run's replay starts with the dataset's transitions, after offline
    gradient steps on them, and the env takes the dataset's observation settings."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    collect = ["collect", "--image-size", "48", "--obs-mode", "rgb_wrist_proprio"]
    collect += ["--episodes", "3", "--dataset-id", "test/teacher-v0", "--threads", "1"]
    assert cli.main(collect) == 0
    steps = int(capsys.readouterr().out.rsplit("episodes, ", 1)[1].split()[0])
    argv = [*TINY_TRAIN[: TINY_TRAIN.index("--pretrain-episodes")], "--pretrain", "test/teacher-v0"]
    argv += ["--pretrain-steps", "7"]
    argv[argv.index("--buffer-size") + 1] = "500"
    assert cli.main([*argv, "--out", str(tmp_path / "run"), "--threads", "1"]) == 0
    shown = capsys.readouterr().out
    assert "pretrain test/teacher-v0, pretrain steps 7" in shown
    assert f"replay starts with {steps} transitions of test/teacher-v0" in shown
    model = Q2Opt.load(tmp_path / "run" / "model.zip")
    assert "wrist" in model.observation_space.spaces  # the dataset's obs_mode, not the recipe's
    # 7 offline updates, then one per env step from step 10 of 40 (train_freq 1)
    assert model._n_updates == 7 + (40 - 10)


def test_an_interrupted_recipe_dataset_is_one_line_and_kept(tmp_path, capsys, monkeypatch):
    """A warm-start dataset with fewer episodes than asked (a recording stopped half-way) is
    neither used nor overwritten: one line says what to do."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    warm = dataclasses.replace(recipe.env_recipe("BinGrasp-v1").warm_start, episodes=3)
    dataset_id = warm.dataset_id("BinGrasp-v1", {"obs_mode": "rgb_wrist_proprio", "image_size": 48})
    collect = ["collect", "--image-size", "48", "--obs-mode", "rgb_wrist_proprio", "--threads", "1"]
    assert cli.main([*collect, "--episodes", "1", "--dataset-id", dataset_id]) == 0
    capsys.readouterr()
    argv = [*TINY_TRAIN, "--out", str(tmp_path / "run"), "--threads", "1"]
    argv[argv.index("--pretrain-episodes") + 1] = "3"
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{dataset_id} has 1 of 3 episodes" in err
    assert datasets.load(dataset_id).total_episodes == 1


def test_recipe_by_env_id_and_preset():
    v1 = recipe.env_recipe("grasp_gym:BinGrasp-v1")
    assert v1.env_kwargs == {"obs_mode": "rgb_wrist_proprio", "image_size": 64}
    assert (v1.warm_start.episodes, v1.warm_start.epsilon, v1.warm_start.gradient_steps) == (
        2000,
        0.2,
        1000,
    )
    assert recipe.env_recipe("BinGrasp-v1", "paper").warm_start is None
    v0 = recipe.env_recipe("BinGrasp-v0")  # no wrist camera in v0
    assert v0.env_kwargs == {"obs_mode": "rgb_proprio", "image_size": 64}
    assert v0.warm_start is None
    assert recipe.env_recipe("CartPole-v1") == recipe.Recipe()
    # QT-Opt's own learning rate is the CPU recipe's: the paper's preset and v0 have none
    assert v1.variant_settings == {"qtopt": {"learning_rate": 3e-4}}
    assert recipe.env_recipe("BinGrasp-v1", "paper").variant_settings == {}
    assert v0.variant_settings == {}
    # the final policy: a snapshot ensemble of a checkpoint every tenth of the run (at most every
    # 5000 env steps), those from a fifth of the run and 10k env steps on
    want = recipe.Snapshot(checkpoints=10, min_freq=5000, start=0.2, min_start=10_000)
    assert v1.snapshot == want
    assert recipe.env_recipe("BinGrasp-v1", "paper").snapshot is None and v0.snapshot is None
    assert (v1.snapshot.checkpoint_freq(50_000), v1.snapshot.first(50_000, 5000)) == (5000, 10_000)
    assert (v1.snapshot.checkpoint_freq(100_000), v1.snapshot.first(100_000, 10_000)) == (
        10_000,
        20_000,
    )
    assert (v1.snapshot.checkpoint_freq(1000), v1.snapshot.first(12_000, 3000)) == (5000, 12_000)
    # the dataset's id reads what it holds, and another env setting is another dataset
    kwargs = {"obs_mode": "rgb_wrist_proprio", "image_size": 64}
    first = v1.warm_start.dataset_id("BinGrasp-v1", kwargs)
    assert first.startswith("q2opt-recipe/bingrasp_rgb_wrist_proprio_64px_scripted2000_eps20_s0_")
    assert first.endswith("-v0")
    same = dict(reversed(kwargs.items()))
    assert first == v1.warm_start.dataset_id("grasp_gym:BinGrasp-v1", same)
    assert first != v1.warm_start.dataset_id("BinGrasp-v1", {**kwargs, "object_split": "test"})
    # the id earlier runs recorded under: a field added since must leave it as it was
    assert first.endswith("_s0_c14d3dbb-v0")
    boundary = dataclasses.replace(v1.warm_start, random_binary_probs=(0.5, 0.05))
    other = boundary.dataset_id("BinGrasp-v1", kwargs)
    assert "_scripted2000_eps20_rb50-5_s0_" in other and not other.endswith("_c14d3dbb-v0")


def test_distributed_runs_without_the_recipes_warm_start(capsys):
    """The warm start runs in one process: --distributed says so and goes on without it."""
    args = cli.build_parser().parse_args(["train", "--distributed", "--env", "BinGrasp-v1"])
    bin_grasp = recipe.env_recipe("BinGrasp-v1")
    assert cli._recipe_warm_start(args, bin_grasp, {"obs_mode": "rgb_wrist_proprio"}) is None
    assert "runs without the recipe's warm start" in capsys.readouterr().out
    args = cli.build_parser().parse_args(["train", "--env", "BinGrasp-v1"])
    warm = cli._recipe_warm_start(args, bin_grasp, {"obs_mode": "rgb_wrist_proprio"})
    assert (warm.episodes, args.pretrain_steps) == (2000, 1000)
    assert args.pretrain == warm.dataset_id("BinGrasp-v1", {"obs_mode": "rgb_wrist_proprio"})


@pytest.mark.parametrize(
    "flags, freq, start",
    [
        ([], 5000, 10_000),  # the recipe's: a tenth, and the first checkpoint from 10k on
        (["--timesteps", "15000"], 5000, 10_000),  # 10k and 15k
        (["--timesteps", "14999"], 5000, None),  # one checkpoint from 10k on: the last model
        (["--timesteps", "1000"], 5000, None),  # the main job's
        (["--timesteps", "200000"], 20_000, 40_000),
        (["--snapshot-from", "20000"], 5000, 20_000),
        (["--checkpoint-freq", "3000"], 3000, 12_000),
        (["--no-snapshot"], cli.CHECKPOINT_FREQ, None),
        (["--preset", "paper"], cli.CHECKPOINT_FREQ, None),
        (["--env", "Pendulum-v1"], cli.CHECKPOINT_FREQ, None),  # no recipe: the last model
        (["--env", "Pendulum-v1", "--snapshot-from", "20000"], cli.CHECKPOINT_FREQ, 20_000),
    ],
)
def test_the_recipes_final_policy_is_a_snapshot_ensemble(flags, freq, start):
    args = cli.build_parser().parse_args(["train", "--timesteps", "50000", *flags])
    args.env = args.env or cli.DEFAULT_ENV
    cli._resolve_snapshot(args, recipe.env_recipe(args.env, args.preset))
    assert (args.checkpoint_freq, args.snapshot_from) == (freq, start)


def test_snapshot_members_are_this_runs_checkpoints_and_its_last_model(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    for n, when in ((5, 100), (10, 100), (15, 300), (20, 300), (25, 300)):
        path = folder / f"q2opt_{n}_steps.zip"
        path.write_text("x")
        os.utime(path, (when, when))
    names = lambda paths: [p.name for p in paths]  # noqa: E731
    # from 10 on, to 20 env steps, saved since time 200: 15 and 20 (10 is an earlier run's)
    assert names(cli._snapshot_members(tmp_path, 10, 20, 200.0)) == [
        "q2opt_15_steps.zip",
        "q2opt_20_steps.zip",
    ]
    # a run that ended between checkpoints adds its last model
    assert names(cli._snapshot_members(tmp_path, 10, 22, 200.0))[-1] == "model.zip"
    # a resumed run's (since None): its checkpoints from before the resume count too
    assert names(cli._snapshot_members(tmp_path, 10, 25, None)) == [
        "q2opt_10_steps.zip",
        "q2opt_15_steps.zip",
        "q2opt_20_steps.zip",
        "q2opt_25_steps.zip",
    ]


def test_train_and_eval_a_critic_ensemble_on_another_env(tmp_path, capsys):
    from sb3_q2opt import Q2Opt
    from sb3_q2opt.ensemble import CriticEnsemble

    out = tmp_path / "pendulum"
    argv = ["train", "--env", "Pendulum-v1", "--variant", "q2r", "--timesteps", "30"]
    argv += ["--eval-freq", "30", "--eval-episodes", "1", "--final-episodes", "1", "--set"]
    argv += ["learning_starts=10", "exploration_steps=10", "exploration_policy=random"]
    argv += ["policy_kwargs={'n_critics': 2}", "--out", str(out)]
    assert cli.main(argv) == 0
    model = Q2Opt.load(out / "model.zip")
    assert model.policy.n_critics == 2 and isinstance(model.policy.critic, CriticEnsemble)
    assert model._n_updates == 20  # the two critics took turns: ten gradient steps each
    capsys.readouterr()
    assert cli.main(["eval", str(out / "model.zip"), "--episodes", "1", "--no-progress"]) == 0
    assert "mean return" in capsys.readouterr().out


def test_train_saves_its_snapshot_ensemble_and_refuses_one_it_cannot_make(tmp_path, capsys):
    from sb3_q2opt import Q2Opt

    out = tmp_path / "pendulum"
    stale = out / "checkpoints" / "q2opt_25_steps.zip"  # an earlier run's, in the same --out
    stale.parent.mkdir(parents=True)
    stale.write_text("not this run's")
    os.utime(stale, (0, 0))
    argv = ["train", "--env", "Pendulum-v1", "--variant", "q2r", "--timesteps", "30"]
    argv += ["--eval-freq", "30", "--eval-episodes", "1", "--final-episodes", "1", "--set"]
    argv += ["learning_starts=10", "exploration_steps=10", "exploration_policy=random"]
    argv += ["--checkpoint-freq", "10", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--snapshot-from", "10"]) == 0
    printed = capsys.readouterr().out
    assert "the snapshot ensemble of 3 models from 10 env steps on, the same episodes:" in printed
    ensemble = Q2Opt.load(out / "ensemble.zip")
    assert ensemble.policy.n_critics == 3 and ensemble.num_timesteps == 30  # 10, 20, 30
    assert cli.main(["eval", str(out / "ensemble.zip"), "--episodes", "1", "--no-progress"]) == 0
    assert "mean return" in capsys.readouterr().out  # the env it was trained on, from the model

    for extra, message in (
        (["--snapshot-from", "30"], "--snapshot-from 30: 1 model(s) from there on"),
        (["--snapshot-from", "-1"], "from >= 0 env steps, got -1"),
        (["--snapshot-from", "10", "--dataset", "x/y-v0"], "(not --dataset)"),
    ):
        assert cli.main([*argv, *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
