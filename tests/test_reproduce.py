"""benchmarks/reproduce.py: every experiment end to end with --quick, resuming, plot from csvs.

One pipeline (module fixture, into a tmp dir) runs the four experiments at the --quick budget with
two jobs at a time, sharing its training runs as the real runs do (risk's neutral Q2F-Opt is the
variants run; safety evaluates risk's policies): about two CPU-minutes in all. Its tests are one
xdist group so that the pipeline runs once. The rest are plain unit tests of the pieces.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "reproduce.py"
_spec = importlib.util.spec_from_file_location("reproduce", _PATH)
reproduce = importlib.util.module_from_spec(_spec)
sys.modules["reproduce"] = reproduce  # its dataclasses look their module up
_spec.loader.exec_module(reproduce)

VARIANTS = ["qtopt", "q2f"]  # the table's rows; q2r is the same code path at another cost
RISKS = ["neutral", "CVaR(0.4)"]  # spelled as a user might: the tables use "cvar(0.4)"
COMMANDS = {
    "variants": ["variants", "--seeds", "0", "1", "--variants", *VARIANTS],
    "risk": ["risk", "--seeds", "0", "1", "--risks", *RISKS],
    "safety": ["safety", "--seeds", "0", "1", "--risks", *RISKS, "--variants", "qtopt"],
    "batch_rl": ["batch_rl", "--seeds", "0"],
}
TABLES = ("variants", "risk", "risk_acting", "safety", "batch_rl")
PLOTS = ("variants", "risk", "safety", "batch_rl")


def _run(capsys, argv: list[str]) -> tuple[int, str, str]:
    code = reproduce.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _table_rows(path: Path) -> list[list[str]]:
    """The body rows of the markdown table in ``path``, as lists of cells."""
    rows = [line for line in path.read_text().splitlines() if line.startswith("| ")]
    return [[c.strip() for c in row.strip("|").split("|")] for row in rows[1:]]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """Run the four experiments with --quick; the out dir and each command's stdout."""
    out = tmp_path_factory.mktemp("repro")
    logs = {}
    for name, argv in COMMANDS.items():
        proc = subprocess.run(
            [sys.executable, str(_PATH), *argv, "--quick", "--jobs", "2", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert proc.returncode == 0, f"{name}:\n{proc.stdout}\n{proc.stderr}"
        logs[name] = proc.stdout
    return out, logs


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_quick_pipeline_writes_every_table_and_plot(pipeline):
    out, logs = pipeline
    for name in TABLES:
        assert (out / "tables" / f"{name}.md").is_file(), name
    for name in PLOTS:
        png = out / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert all(f"plots/{name}.png" in report for name in PLOTS)
    assert "--quick: a tiny budget" in (out / "tables" / "variants.md").read_text()
    # risk reused the variants' neutral Q2F-Opt runs instead of training them again
    assert "skip (done): train Q2F-Opt seed 0" in logs["risk"]
    assert "start: train Q2F-Opt CVaR(0.4) seed 1" in logs["risk"]
    # each training evaluated its own model under the safety protocol at once, and the first of
    # a seed's trainings the scripted policy too, so the safety command's jobs found all done
    for seed in (0, 1):
        assert f"skip (done): safety protocol, seed {seed}" in logs["safety"]
        assert not (out / "safety" / f"seed{seed}" / "log.txt").exists()
        train_logs = {
            run: (out / "train" / run / f"seed{seed}" / "log.txt").read_text()
            for run in ("qtopt", "q2f", "q2f-cvar0.4")
        }
        assert "qtopt: success" in train_logs["qtopt"]
        assert sum("scripted: success" in log for log in train_logs.values()) == 1
    # every run kept its csv and its model
    for run in ("qtopt", "q2f", "q2f-cvar0.4"):
        for seed in (0, 1):
            folder = out / "train" / run / f"seed{seed}"
            assert (folder / "result.csv").is_file()
            assert (folder / run / "eval.csv").is_file()
            assert (folder / run / "model.zip").is_file()


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_quick_tables_hold_the_expected_rows_and_columns(pipeline):
    out, _ = pipeline
    tables = out / "tables"
    header = (tables / "variants.md").read_text()
    assert "| method | seeds | test success | 95% CI (t) |" in header
    rows = _table_rows(tables / "variants.md")
    assert [r[0] for r in rows] == ["QT-Opt", "Q2F-Opt"]
    assert [r[1] for r in rows] == ["2", "2"]
    assert rows[0][-2] == "0.903 ± 0.005 (0.903)"  # paper, Table sim_success
    assert rows[1][-1] == "0.820"  # paper, Table real_results
    # each run scored its checkpoints (30, 60 env steps), its final model and the snapshot
    # ensemble of those from a fifth of the run on, as soon as it ended (follow_ups)
    for run in ("qtopt", "q2f"):
        for seed in (0, 1):
            folder = out / "train" / run / f"seed{seed}" / run
            with (folder / "checkpoint_test.csv").open(newline="") as f:
                scored = [r["checkpoint"] for r in csv.DictReader(f)]
            assert scored == ["30", "60", "final", "ensemble_30-60"], scored
    assert "| snapshot ensemble |" in header and "*Snapshot ensemble*: the run" in header
    assert all("±" in r[6] for r in rows), rows  # two seeds each: mean ± std

    rows = _table_rows(tables / "risk.md")
    assert [r[0] for r in rows] == ["Q2F-Opt (neutral)", "Q2F-Opt CVaR(0.4)"]
    assert [r[1] for r in rows] == ["neutral", "averse"]
    assert rows[1][-2] == "0.938 ± 0.008 (0.938)"

    rows = _table_rows(tables / "risk_acting.md")
    # the variants run's neutral Q2F-Opt was evaluated under the quick budget's three distortions
    # as soon as it was trained (reproduce.follow_ups); the risk command asked for two of them
    assert [r[0] for r in rows] == ["neutral", "wang(0.75)", "cvar(0.4)"]
    # what the acting-time job relies on: SB3's load sets risk before the policy is built
    from sb3_q2opt import Q2Opt

    model = Q2Opt.load(out / "train" / "q2f" / "seed0" / "q2f" / "model.zip", risk="cvar(0.4)")
    assert model.policy.selector.distortion.spec == "cvar(0.4)"
    assert Q2Opt.load(out / "train" / "q2f" / "seed0" / "q2f" / "model.zip").risk is None
    # the neutral model acting neutrally on its own test episodes repeats its trained score
    assert rows[0][3] == _table_rows(tables / "risk.md")[0][3]

    rows = _table_rows(tables / "safety.md")
    assert [r[0] for r in rows] == ["scripted", "QT-Opt", "Q2F-Opt", "Q2F-Opt CVaR(0.4)"]
    assert rows[3][-1] == "1 among the three risk-averse"
    for seed in (0, 1):  # 2 objects x 2 attempts x 1 round at --quick, one row per attempt
        lines = (out / "safety" / f"seed{seed}" / "q2f-cvar0.4.csv").read_text().splitlines()
        assert len(lines) == 1 + 2
        assert lines[0].startswith("policy,round,attempt,objects_left,success,length,high_force")

    rows = _table_rows(tables / "batch_rl.md")
    assert [r[0].split()[0] for r in rows] == ["replay", "scripted", "near-optimal", "*the"]
    summary = json.loads((out / "batch_rl" / "seed0" / "summary.json").read_text())
    held = {k: summary[f"dataset_{k}"]["online"] for k in ("episodes", "steps")}
    assert rows[0][2] == f"{held['episodes']} ep., {held['steps']}"  # "say how many"
    assert summary["args"]["online_run"] == "../../train/qtopt/seed0/qtopt"  # experiment 1's
    assert rows[0][3].endswith("(1 seed)")  # one seed: no std, no interval


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_second_invocation_resumes(pipeline, capsys):
    out, _ = pipeline
    results = sorted(out.glob("*/**/result.csv")) + sorted(out.glob("*/seed*/*.csv"))
    before = {p: p.stat().st_mtime_ns for p in results}
    for name in ("variants", "risk", "safety"):
        code, stdout, _ = _run(capsys, [*COMMANDS[name], "--quick", "--out", str(out)])
        assert code == 0
        assert " 0 to run" in stdout.splitlines()[0], stdout
        assert "start:" not in stdout
    assert {p: p.stat().st_mtime_ns for p in results} == before
    # a new seed runs only what is missing: the dry run lists it and nothing else
    argv = ["variants", "--seeds", "0", "1", "2", "--variants", *VARIANTS, "--quick", "--dry-run"]
    code, stdout, _ = _run(capsys, [*argv, "--out", str(out)])
    assert code == 0 and "2 to run" in stdout.splitlines()[0]
    assert stdout.count("would run: train") == 2 and "seed 2" in stdout


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_plot_rebuilds_from_csvs_alone(pipeline, capsys, tmp_path):
    out, _ = pipeline
    copy = tmp_path / "copy"
    code, stdout, _ = _run(capsys, ["export", "--out", str(out), "--to", str(copy)])
    assert code == 0 and stdout.startswith("copied "), stdout
    tables = {p.name: p.read_text() for p in (out / "tables").glob("*.md")}
    shutil.rmtree(copy / "tables")
    shutil.rmtree(copy / "plots")
    (copy / "report.md").unlink()
    assert not list(copy.rglob("*.zip")) and not (copy / "datasets").exists()
    code, stdout, _ = _run(capsys, ["plot", "--out", str(copy)])
    assert code == 0, stdout
    assert {p.name: p.read_text() for p in (copy / "tables").glob("*.md")} == tables
    for name in PLOTS:
        assert (copy / "plots" / f"{name}.png").stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_an_out_copied_without_its_models_resumes_elsewhere(pipeline, capsys, tmp_path):
    out, _ = pipeline
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("*.zip", "running.pid"))
    (copy / "safety" / "seed1" / "scripted.csv").unlink()  # a job left to do on the new machine
    code, stdout, _ = _run(capsys, [*COMMANDS["safety"], "--quick", "--out", str(copy)])
    assert code == 0, stdout
    assert "cannot start" not in stdout and "start: safety protocol, seed 1" in stdout
    assert "start: train" not in stdout  # every training is done: its evaluations are there
    assert (copy / "safety" / "seed1" / "scripted.csv").is_file()
    # a csv that needs a model that is gone is one clear line, not a crash
    (copy / "safety" / "seed1" / "qtopt.csv").unlink()
    code, stdout, _ = _run(capsys, [*COMMANDS["safety"], "--quick", "--out", str(copy)])
    assert code == 1
    assert "cannot start safety protocol, seed 1: " in stdout and "model.zip is missing" in stdout


@pytest.mark.slow
@pytest.mark.xdist_group("reproduce")
def test_other_settings_in_the_same_out_are_refused(pipeline, capsys):
    out, _ = pipeline
    argv = [*COMMANDS["variants"], "--quick", "--timesteps", "300", "--out", str(out)]
    code, stdout, err = _run(capsys, argv)
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1 and "timesteps 60 there, 300 now" in err


def test_a_training_records_the_safety_protocol_it_ran(capsys, tmp_path, monkeypatch):
    # a variants training evaluates its model under the safety protocol (follow_ups): a later
    # safety command with another protocol would mix two protocols in one table, so it is refused
    # (the jobs themselves are not run here: the follow-ups are in the pipeline's tests)
    ran = []
    monkeypatch.setattr(reproduce, "run_jobs", lambda phases, *a, **k: ran.append(phases) or True)
    argv = ["variants", "--seeds", "0", "--variants", "qtopt", "--quick", "--out", str(tmp_path)]
    code, _, _ = _run(capsys, argv)
    assert code == 0 and ran
    ((train,),) = [p for p in ran[0] if p[0].spec["kind"] == "train"]
    assert train.spec["then"][0]["kind"] == "safety"  # the training's own follow-up
    # with the seed's scripted row (the first run to end makes it; it needs no model)
    assert train.spec["then"][0]["policies"] == ["qtopt", "scripted"]
    assert list(train.spec["then"][0]["models"]) == ["qtopt"]
    assert reproduce.saved_settings(tmp_path)["safety"]["rounds"] == 1
    argv = ["safety", "--seeds", "0", "--variants", "qtopt", "--quick", "--rounds", "3"]
    code, stdout, err = _run(capsys, [*argv, "--out", str(tmp_path)])
    assert code == 2 and stdout == "" and err.count("\n") == 1
    assert "holds safety runs made with other settings (rounds 1 there, 3 now)" in err
    assert len(ran) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["replicate", "--seeds", "0"], "invalid choice: 'replicate'"),
        (["risk", "--seeds", "0", "--risks", "cvar(2)"], "Invalid risk distortion spec 'cvar(2)'"),
        (["risk", "--seeds", "0", "--risks", "wang"], "Invalid risk distortion spec 'wang'"),
        (["variants"], "the following arguments are required: --seeds"),
        (["variants", "--seeds"], "expected at least one argument"),
        (["variants", "--seeds", "0", "0"], "--seeds must be distinct"),
        (["variants", "--seeds", "0", "--risks", "cvar(0.4)"], "--risks is for the risk"),
        (["variants", "--seeds", "0", "--set", "kappa"], "settings are KEY=VALUE"),
        (["safety", "--seeds", "0", "--rounds", "0"], "expected an integer >= 1"),
        (["variants", "--seeds", "0", "--pretrain-episodes", "0", "--data-path", "d"], "need a w"),
        (
            ["variants", "--seeds", "0", "--pretrain", "a/b-v0", "--pretrain-episodes", "3"],
            "use one",
        ),
        (["variants", "--seeds", "0", "--pretrain-episodes", "-1"], "expected an integer >= 0"),
        (["batch_rl", "--seeds", "0", "--pretrain-episodes", "5"], "not batch_rl"),
        ([], "name an experiment"),
    ],
)
def test_bad_input_is_one_clear_line(argv, message, capsys, tmp_path):
    code, stdout, err = _run(capsys, [*argv, "--out", str(tmp_path / "out")] if argv else argv)
    assert code == 2 and stdout == ""
    assert err.startswith("reproduce.py: error: ") and err.count("\n") == 1, err
    assert message in err
    assert not (tmp_path / "out").exists()


def test_export_copies_results_not_models_and_strips_repo_paths(capsys, tmp_path):
    out = tmp_path / "out"
    run = out / "train" / "q2f" / "seed0"
    (run / "q2f" / "checkpoints").mkdir(parents=True)
    (out / "datasets" / "d").mkdir(parents=True)
    (out / "settings.json").write_text("{}")
    (run / "job.json").write_text(json.dumps({"data": str(reproduce.ROOT / "runs" / "x")}))
    (run / "q2f" / "eval.csv").write_bytes(b"step,success\r\n10,0.5\r\n")
    for name in ("q2f/model.zip", "q2f/checkpoints/rl_model_10_steps.zip", "q2f/replay.pkl"):
        (run / name).write_bytes(b"model")
    (out / "datasets" / "d" / "data.json").write_text("{}")
    (out / "batch_rl" / "seed0" / "datasets").mkdir(parents=True)
    (out / "batch_rl" / "seed0" / "datasets" / "metadata.json").write_text("{}")
    running = out / "train" / "q2f" / "seed1"
    running.mkdir()
    (running / "running.pid").write_text("1")
    (running / "log.txt").write_text("half a run")
    code, stdout, _ = _run(capsys, ["export", "--out", str(out), "--to", str(tmp_path / "c")])
    assert (code, stdout.split()[:2]) == (0, ["copied", "3"])
    copied = sorted(str(p.relative_to(tmp_path / "c")) for p in (tmp_path / "c").rglob("*.*"))
    assert copied == ["settings.json", "train/q2f/seed0/job.json", "train/q2f/seed0/q2f/eval.csv"]
    job = json.loads((tmp_path / "c" / "train/q2f/seed0/job.json").read_text())
    assert job == {"data": "runs/x"}
    assert (
        tmp_path / "c/train/q2f/seed0/q2f/eval.csv"
    ).read_bytes() == b"step,success\r\n10,0.5\r\n"
    # bad input: one line, nothing written
    code, _, err = _run(capsys, ["export", "--out", str(out), "--to", str(out / "x")])
    assert code == 2 and err.count("\n") == 1 and "must lie outside --out" in err
    assert not (out / "x").exists()
    code, _, err = _run(capsys, ["export", "--out", str(tmp_path / "none"), "--to", str(tmp_path)])
    assert code == 2 and "no settings.json" in err


def test_plot_of_an_empty_out_is_one_line(capsys, tmp_path):
    code, _, err = _run(capsys, ["plot", "--out", str(tmp_path)])
    assert code == 2 and err == f"reproduce.py: error: no results under {tmp_path} (run an " + (
        "experiment first)\n"
    )


def test_command_line_error_exit_status():
    proc = subprocess.run(
        [sys.executable, str(_PATH), "risk", "--seeds", "0", "--risks", "nonsense(1)"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith("reproduce.py: error: --risks: Invalid risk distortion spec")
    assert proc.stderr.count("\n") == 1


def test_recipe_and_obs_mode_reach_learn_bingrasp(tmp_path):
    assert reproduce.RECIPE == {
        "kappa": "1.0",
        "learning_rate": "0.001",
        "target_lag": "100",
        "random_binary_probs": "(0.5,0.05)",
        "exploration_epsilon": "0.2",
        "exploration_mix": "0.2",
    }
    argv = ["risk", "--seeds", "3", "--risks", "Pow(-2.0)", "--out", str(tmp_path)]
    cfg = reproduce.parse_args([*argv, "--obs-mode", "rgb_proprio", "--set", "kappa=0.5"])
    (record,), trains, acting = reproduce.plan(cfg)  # the warm start's recording comes first
    assert record.spec["env_kwargs"] == {"obs_mode": "rgb_proprio", "image_size": 64}
    assert record.spec["episodes"] == 2000 and all(j.needs == record.outputs for j in trains)
    assert [j.name for j in trains] == ["train Q2F-Opt seed 3", "train Q2F-Opt Pow(-2) seed 3"]
    job = trains[1]
    assert job.folder == tmp_path / "train" / "q2f-pow-2" / "seed3"
    a = job.spec["argv"]
    assert a[a.index("--obs-mode") + 1] == "rgb_proprio"
    assert a[a.index("--risk") + 1] == "pow(-2)" and a[a.index("--seed") + 1] == "3"
    assert a[a.index("--pretrain") + 1] == record.spec["dataset_id"]
    assert "_rgb_proprio_64px_scripted2000_eps20_s0_" in record.spec["dataset_id"]
    assert a[a.index("--data-path") + 1] == str(tmp_path / "datasets")  # the --out holds it
    settings = a[a.index("--set") + 1 :]
    assert "kappa=0.5" in settings and "kappa=1.0" not in settings
    assert "exploration_steps=0" in settings and "learning_starts=0" in settings  # no hand-over
    assert "random_binary_probs=(0.5,0.05)" in settings and "exploration_mix=0.2" in settings
    assert a[a.index("--timesteps") + 1] == "50000" and a[a.index("--test-episodes") + 1] == "100"
    assert a[a.index("--checkpoint-freq") + 1] == "5000" and "--resume" in a  # resumable
    assert "--risk" not in trains[0].spec["argv"]  # neutral: the variants run itself
    assert acting[0].spec["env_kwargs"]["obs_mode"] == "rgb_proprio"
    # the acting-time table is whole whatever --risks trained: neutral first, then every one
    assert acting[0].spec["risks"] == list(reproduce.RISKS)
    neutral = reproduce.parse_args(
        ["risk", "--seeds", "3", "--risks", "neutral", "--out", str(tmp_path)]
    )
    (_, (train,), (table,)) = reproduce.plan(neutral)
    assert table.spec["risks"] == list(reproduce.RISKS)
    (follow,) = [t for t in train.spec["then"] if t["kind"] == "acting"]
    assert follow["risks"] == list(reproduce.RISKS) and follow["seed"] == 3 + 2
    safety = reproduce.parse_args(["safety", "--seeds", "0", "--out", str(tmp_path)])
    assert safety.safety_settings() == {"objects": 6, "attempts": 6, "rounds": 5, "seed": 30_000}
    assert reproduce.safety_policies(safety) == [
        "scripted",
        "qtopt",
        "q2r",
        *(reproduce.run_key("q2f", r) for r in reproduce.RISKS),
    ]


def test_a_training_job_whose_model_is_trained_is_scored_not_deleted(tmp_path, monkeypatch, capfd):
    """A job killed after its training and before its result (trained.json beside model.zip)
    goes to learn_bingrasp.py --resume, which scores that model: the folder is kept (here the
    marker says fewer steps than the job's, so the resume stops with one line)."""
    cfg = reproduce.parse_args(
        ["variants", "--seeds", "0", "--variants", "qtopt", "--quick", "--out", str(tmp_path)]
        + ["--pretrain-episodes", "0"]
    )
    (job,) = reproduce.plan(cfg)[0]
    run = job.folder / "qtopt"
    run.mkdir(parents=True)
    (run / "model.zip").write_bytes(b"the trained model")
    (run / "trained.json").write_text('{"steps": 1, "train_s": 1.0}')
    monkeypatch.chdir(job.folder)
    with pytest.raises(SystemExit) as stop:
        reproduce.work_train(job.spec)
    assert stop.value.code == 1
    assert (run / "model.zip").read_bytes() == b"the trained model"
    err = capfd.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("--resume: qtopt is trained to 1 env steps, fewer than --timesteps ")


def test_a_training_job_with_a_resumable_checkpoint_is_continued_not_deleted(
    tmp_path, monkeypatch, capfd
):
    """A job folder whose run has a resume.json goes to learn_bingrasp.py --resume as it is (here
    the checkpoint it names is missing, so the resume itself stops with one line)."""
    cfg = reproduce.parse_args(
        ["variants", "--seeds", "0", "--variants", "qtopt", "--quick", "--out", str(tmp_path)]
        + ["--pretrain-episodes", "0"]  # no dataset to record first
    )
    (job,) = reproduce.plan(cfg)[0]
    checkpoints = job.folder / "qtopt" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "resume.json").write_text('{"steps": 30, "train_s": 1.0}')
    monkeypatch.chdir(job.folder)
    with pytest.raises(SystemExit) as stop:
        reproduce.work_train(job.spec)
    assert stop.value.code == 1
    assert (checkpoints / "resume.json").is_file()  # not deleted to start again
    err = capfd.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("--resume: ") and "rl_model_30_steps.zip" in err


def test_stats_are_mean_std_and_a_t_interval():
    s = reproduce.Stat([0.2, 0.4])
    assert s.mean == pytest.approx(0.3) and s.std == pytest.approx(0.1414213562)
    # t(0.975, 1) = 12.7062047
    assert s.half_width == pytest.approx(12.7062047 * 0.1414213562 / 2**0.5)
    assert s.pm() == "0.300 ± 0.141" and s.ci(2) == "[-0.97, 1.57]"
    three = reproduce.Stat([0.1, 0.2, 0.3])
    assert three.half_width == pytest.approx(4.30265273 * 0.1 / 3**0.5)
    one = reproduce.Stat([0.5])
    assert one.pm() == "0.500 (1 seed)" and one.ci() == "—"
    assert reproduce.Stat([]).pm() == "—"


def test_acting_table_pairs_each_distortion_with_neutral_on_the_same_episodes(tmp_path):
    # seed 0: episodes 10..19; neutral grasps 10-14, cvar(0.4) grasps 12-19 (+5 / -2);
    # seed 1: only reset seed 30 matches neutral's, and both grasp it
    def rows(risk, seeds, grasped):
        return [
            {
                "risk": risk,
                "episode": k,
                "reset_seed": r,
                "success": int(r in grasped),
                "length": 5,
                "high_force_contacts": 0,
            }
            for k, r in enumerate(seeds)
        ]

    for seed, name, risk, seeds, grasped in [
        (0, "neutral", "neutral", range(10, 20), range(10, 15)),
        (0, "cvar0.4", "cvar(0.4)", range(10, 20), range(12, 20)),
        (1, "neutral", "neutral", [30], [30]),
        (1, "cvar0.4", "cvar(0.4)", [30, 31], [30, 31]),
        (2, "wang0.75", "wang(0.75)", [40], []),  # no neutral row for seed 2
    ]:
        (tmp_path / "acting" / f"seed{seed}").mkdir(parents=True, exist_ok=True)
        reproduce.write_csv(
            tmp_path / "acting" / f"seed{seed}" / f"{name}.csv", rows(risk, seeds, grasped)
        )
    found = reproduce.load_episodes(tmp_path / "acting")
    # exact two-sided binomial test on 5 vs 2: 2 * (1 + 7 + 21) / 2**7 = 0.453125
    assert reproduce.paired_vs_neutral(found, "cvar(0.4)") == "+5 / −2, p 0.45"
    assert reproduce.paired_vs_neutral(found, "neutral") == "—"
    assert reproduce.paired_vs_neutral(found, "wang(0.75)") == "—"
    table = reproduce.table_acting(tmp_path, {})
    row = next(r for r in table.splitlines() if r.startswith("| cvar(0.4) |"))
    assert "| +5 / −2, p 0.45 |" in row and "vs neutral, same episodes" in table


def test_risk_table_lists_each_seed_and_compares_averse_with_seeking(tmp_path):
    def runs(successes, lengths):
        return [
            {"seed": str(seed), "test_success": str(x), "mean_length": str(n), "scripted": "0.4"}
            for seed, (x, n) in enumerate(zip(successes, lengths, strict=True))
        ]

    averse = {"pow(-2)": ([0.5, 0.4], [11, 10]), "cvar(0.4)": ([0.6, 0.7], [9, 10])}
    found = {reproduce.run_key("q2f", r): runs(*v) for r, v in averse.items()}
    found["q2f-wang(0.75)"] = runs([0.55, 0.65], [7, 8])
    found["q2f"] = runs([0.5, 0.6, 0.7], [8, 9, 10])
    found["q2f"].reverse()  # the per-seed column is in seed order, whatever the csv order
    table = reproduce.table_risk(tmp_path, found)
    rows = {r[0]: r for r in _table_rows_of(table)}
    assert rows["Q2F-Opt Pow(-2)"][4] == "0.50 / 0.40"
    assert rows["Q2F-Opt (neutral)"][4] == "0.50 / 0.60 / 0.70"
    assert rows["Q2F-Opt (neutral)"][8] == "0.400 ± 0.000"  # scripted, same episodes
    assert "| averse | 4 | 0.550 ± 0.129 | 10.0 ± 0.8 |" in table
    assert "| seeking | 2 | 0.600 ± 0.071 | 7.5 ± 0.7 |" in table
    # Welch's t by hand: averse 0.5 0.4 0.6 0.7 against seeking 0.55 0.65
    from scipy import stats

    a, b = np.array([0.5, 0.4, 0.6, 0.7]), np.array([0.55, 0.65])
    va, vb = a.var(ddof=1) / 4, b.var(ddof=1) / 2
    t = (a.mean() - b.mean()) / np.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 1)
    assert f"success p = {2 * stats.t.sf(abs(t), df):.3f}," in table
    # one seeking run is not a comparison
    found["q2f-wang(0.75)"] = found["q2f-wang(0.75)"][:1]
    assert "Welch" not in reproduce.table_risk(tmp_path, found)
    # the same comparison of any per-run metric (the safety table's): t = -3 / sqrt(2), df 2
    values = {"q2f-pow(-2)": {"hf": [1.0, 3.0]}, "q2f-wang(0.75)": {"hf": [4.0, 6.0]}}
    lines = reproduce.by_attitude({**values, "q2f": {"hf": [2.0]}}, [("hf", "contacts", 2)])
    assert "| averse | 2 | 2.00 ± 1.41 |" in lines and "| seeking | 2 | 5.00 ± 1.41 |" in lines
    assert any(f"contacts p = {2 * stats.t.sf(3 / np.sqrt(2), 2):.3f} (" in x for x in lines)


def _table_rows_of(text: str) -> list[list[str]]:
    """The body rows of the first markdown table in ``text``, as lists of cells."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| "))
    table = []
    for line in lines[start + 2 :]:
        if not line.startswith("| "):
            break
        table.append([c.strip() for c in line.strip("|").split("|")])
    return table


def test_names_and_labels():
    assert reproduce.canonical_risk(" CVaR(0.40) ") == "cvar(0.4)"
    assert reproduce.run_key("q2f", "neutral") == "q2f"
    assert reproduce.slug("q2f-wang(-0.75)") == "q2f-wang-0.75"
    assert reproduce.label("q2f-wang(-0.75)") == "Q2F-Opt Wang(-0.75)"
    assert reproduce.label("q2f-cpw(0.71)") == "Q2F-Opt CPW(0.71)"
    assert reproduce.label("qtopt") == "QT-Opt"
    # every paper row is one of the risks the experiment trains
    keys = set(reproduce.VARIANTS) | {reproduce.run_key("q2f", r) for r in reproduce.RISKS}
    assert set(reproduce.PAPER_SIM) <= keys and set(reproduce.PAPER_REAL) <= keys


def test_a_stale_lock_is_taken_and_a_live_one_is_not(tmp_path):
    folder = tmp_path / "job"
    folder.mkdir()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    (folder / "running.pid").write_text(dead)
    assert reproduce._lock(folder)
    assert (folder / "running.pid").read_text() == str(os.getpid())
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (folder / "running.pid").write_text(str(alive.pid))
        assert not reproduce._lock(folder)
    finally:
        alive.kill()
        alive.wait()


def test_a_job_another_process_runs_is_waited_for_then_taken_over_if_left_undone(capsys, tmp_path):
    folder = tmp_path / "job"
    folder.mkdir()
    out_file = folder / "out.txt"
    job = reproduce.Job(name="shared", folder=folder, spec={"kind": "none"}, outputs=[out_file])
    hold = (
        "import os, sys, time; from pathlib import Path; f = Path(sys.argv[1]); "
        "(f / 'running.pid').write_text(str(os.getpid())); time.sleep(1.5)"
    )

    def other_process(code: str) -> threading.Thread:
        proc = subprocess.Popen([sys.executable, "-c", code, str(folder)])
        reaper = threading.Thread(target=proc.wait)  # no zombie that looks alive to os.kill
        reaper.start()
        while not (folder / "running.pid").is_file():
            time.sleep(0.05)
        return reaper

    # another process holds the job and finishes it: this one waits, then takes it as done
    reaper = other_process(hold + "; (f / 'out.txt').write_text('x'); (f / 'running.pid').unlink()")
    assert reproduce.run_jobs([[job]], 1, tmp_path)
    reaper.join()
    lines = capsys.readouterr().out
    assert "waiting for another process, which runs: shared" in lines
    assert "done in another process: shared" in lines
    # it stops before the end, its lock left behind: this one runs the job itself (its worker
    # then fails on the unknown kind, which is reported)
    out_file.unlink()
    reaper = other_process(hold)
    assert not reproduce.run_jobs([[job]], 1, tmp_path)
    reaper.join()
    lines = capsys.readouterr().out
    assert "waiting for another process" in lines and "start: shared" in lines
    assert "FAILED" in lines and "done in another process" not in lines


def test_pretrain_flags_reach_every_training_run_and_are_remembered_by_the_out(tmp_path):
    argv = ["variants", "--seeds", "0", "--variants", "q2f", "--out", str(tmp_path)]
    flags = ["--pretrain", "probe/x-v0", "--data-path", "runs/cache", "--pretrain-steps", "500"]
    cfg = reproduce.parse_args([*argv, *flags])
    ((job,),) = reproduce.plan(cfg)  # variants: one stage, one training run
    a = job.spec["argv"]
    assert a[a.index("--pretrain") + 1] == "probe/x-v0"
    # a job runs in its own folder: the path reaches it absolute, settings.json keeps it as given
    assert a[a.index("--data-path") + 1] == os.path.abspath("runs/cache")
    assert a[a.index("--pretrain-steps") + 1] == "500" and a.index("--pretrain") < a.index("--set")
    reproduce.check_settings(tmp_path, "train", cfg.train_settings())
    assert cfg.train_settings()["pretrain"][-1] == "runs/cache"
    again = reproduce.parse_args(argv)  # the --out's runs were made with them
    assert again.pretrain_argv() == cfg.pretrain_argv() and again.pretrain_steps == 500
    plain = reproduce.parse_args(
        ["variants", "--seeds", "0", "--pretrain-episodes", "0", "--out", str(tmp_path / "new")]
    )
    assert plain.pretrain_argv() == [] and "pretrain" not in plain.train_settings()
    assert len(reproduce.plan(plain)) == 1 and "warm_start" not in plain.train_settings()
    assert "--pretrain" not in reproduce.plan(plain)[0][0].spec["argv"]


def test_the_recipe_is_q2opt_trains():
    """reproduce.py's defaults are the recipe of q2opt/recipe.py: its observation, its
    exploration settings, its warm start (2000 episodes, 1000 offline steps, no hand-over)."""
    from q2opt.recipe import env_recipe, parse_settings

    cpu = env_recipe(reproduce.ENV_ID)
    recipe = parse_settings(f"{k}={v}" for k, v in reproduce.RECIPE.items())
    assert {k: recipe[k] for k in cpu.settings} == dict(cpu.settings)
    cfg = reproduce.parse_args(["variants", "--seeds", "0", "--out", "unused"])
    assert cfg.obs_mode == cpu.env_kwargs["obs_mode"] and cfg.image_size == 64
    assert cfg.warm_start["episodes"] == cpu.warm_start.episodes == 2000
    assert cfg.pretrain_steps == cpu.warm_start.gradient_steps
    # the same dataset id as q2opt train's: one recorded by either serves both (--data-path)
    env = {"obs_mode": cfg.obs_mode, "image_size": 64}
    assert cfg.pretrain == cpu.warm_start.dataset_id("BinGrasp-v1", env)
    assert {"exploration_steps=0", "learning_starts=0"} <= set(cfg.settings)


def test_an_out_made_before_the_warm_start_keeps_its_settings(tmp_path):
    """An --out whose settings.json has no warm start (the earlier default: the shoulder view,
    the scripted hand-over) goes on with what its runs were made with."""
    old = reproduce.parse_args(
        ["variants", "--seeds", "0", "--pretrain-episodes", "0", "--obs-mode", "rgb_proprio"]
        + ["--out", str(tmp_path)]
    )
    reproduce.check_settings(tmp_path, "train", old.train_settings())
    again = reproduce.parse_args(["variants", "--seeds", "0", "1", "--out", str(tmp_path)])
    assert again.train_settings() == old.train_settings()
    assert again.warm_start is None and again.obs_mode == "rgb_proprio"
    assert len(reproduce.plan(again)) == 1  # no recording
    warm = reproduce.parse_args(["variants", "--seeds", "0", "--out", str(tmp_path / "w")])
    reproduce.check_settings(tmp_path / "w", "train", warm.train_settings())
    warm_again = reproduce.parse_args(["risk", "--seeds", "4", "--out", str(tmp_path / "w")])
    assert warm_again.train_settings() == warm.train_settings()
    with pytest.raises(reproduce.UserError, match="warm_start"):
        other = reproduce.parse_args(
            ["variants", "--seeds", "0", "--pretrain-episodes", "10", "--out", str(tmp_path / "w")]
        )
        reproduce.check_settings(tmp_path / "w", "train", other.train_settings())


@pytest.mark.slow
def test_the_warm_start_job_records_reuses_and_redoes_a_partial_dataset(tmp_path, monkeypatch):
    from sb3_q2opt import datasets

    argv = ["variants", "--seeds", "0", "--quick", "--pretrain-episodes", "2"]
    cfg = reproduce.parse_args([*argv, "--out", str(tmp_path)])
    job = reproduce.warm_start_job(cfg)
    job.folder.mkdir(parents=True)
    monkeypatch.chdir(job.folder)
    reproduce.work_record(job.spec)
    about = json.loads((job.folder / "dataset.json").read_text())
    root = tmp_path / "datasets"
    assert about["dataset_id"] == cfg.pretrain and about["episodes"] == 2
    assert datasets.load(cfg.pretrain, data_path=root).total_episodes == 2
    assert 0.0 <= about["success"] <= 1.0
    reproduce.work_record(job.spec)  # there whole: reused, not recorded again
    assert json.loads((job.folder / "dataset.json").read_text())["success"] is None
    # an interrupted recording (fewer episodes than asked) is recorded again from the start
    spec = {**job.spec, "episodes": 3, "dataset_id": "q2opt-recipe/partial-v0"}
    datasets.collect(
        "BinGrasp-v1",
        env_kwargs=spec["env_kwargs"],
        policy="scripted",
        epsilon=0.2,
        episodes=1,
        dataset_id=spec["dataset_id"],
        data_path=root,
        progress_bar=False,
    )
    reproduce.work_record(spec)
    assert datasets.load(spec["dataset_id"], data_path=root).total_episodes == 3
    assert json.loads((job.folder / "dataset.json").read_text())["episodes"] == 3
    # done while the dataset is there; an --out copied without its datasets records it again
    assert job.done()
    shutil.rmtree(root / cfg.pretrain)
    assert not job.done()
    assert reproduce.plan(cfg)[0] == [job]


def _learn_bingrasp_run(folder: Path, cfg, seed: int, name: str = "q2r", **changes) -> Path:
    """A finished learn_bingrasp.py --out as it writes it (no training): results.json with its
    header for ``cfg``'s settings (``changes`` to them), <name>/eval.csv, <name>/logs/."""
    from q2opt.recipe import parse_settings

    settings = {**parse_settings(cfg.settings), **changes}
    header = (
        f"BinGrasp-v1 {cfg.image_size}x{cfg.image_size}, {cfg.timesteps} env steps, obs "
        f"{cfg.obs_mode}, Q2Opt defaults + {settings}, seed {seed}; test objects, "
        f"{cfg.test_episodes} episodes; replay started with {cfg.warm_start['episodes']} episodes "
        f"of probe/elsewhere-v0, {cfg.pretrain_steps} offline gradient steps first"
    )
    row = {"name": name, "test_success": 0.47, "test_success_best": 0.4, "best_eval": 0.55}
    row |= {"empty_close": 0.3, "regrasp": 0.9, "mean_length": 9.0, "train_s": 100.0}
    row |= {"train_min_after": 0.23}
    row["csv"] = f"{name}/eval.csv"
    (folder / name / "logs").mkdir(parents=True)
    (folder / "results.json").write_text(
        json.dumps({"header": header, "scripted": 0.34, "results": [row]})
    )
    (folder / name / "eval.csv").write_text(
        "timesteps,success_rate,mean_reward,episodes,wall_s\n2500,0.3,0.2,20,1\n5000,0.5,0.4,20,2\n"
    )
    (folder / name / "logs" / "progress.csv").write_text(
        "time/total_timesteps,time/episodes\n2500,200\n5000,410\n"
    )
    return folder


def test_adopt_joins_a_run_made_by_hand_with_the_same_settings(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["variants", "--seeds", "0", "--timesteps", "5000", "--out", str(out)]
    cfg = reproduce.parse_args(argv)
    code, _, err = _run(capsys, ["adopt", str(tmp_path), "--out", str(out)])
    assert code == 2 and err.count("\n") == 1 and "has no training settings" in err
    reproduce.check_settings(out, "train", cfg.train_settings())
    run = _learn_bingrasp_run(tmp_path / "run", cfg, seed=3, acting_critic="average")  # = default
    code, stdout, err = _run(capsys, ["adopt", str(run), "--out", str(out)])
    assert code == 0, err
    assert "adopted Q2R-Opt seed 3" in stdout and "tables/variants.md" in stdout
    (row,) = reproduce.read_csv(out / "train" / "q2r" / "seed3" / "result.csv")
    assert (row["key"], row["seed"], row["test_success"], row["scripted"]) == (
        "q2r",
        "3",
        "0.47",
        "0.34",
    )
    assert (out / "train" / "q2r" / "seed3" / "q2r" / "logs" / "progress.csv").is_file()
    rows = _table_rows(out / "tables" / "variants.md")
    assert rows[0][:3] == ["Q2R-Opt", "1", "0.470 (1 seed)"]
    assert rows[0][7] == "0.23 (lowest of 1)"  # the no-collapse reading (issue 11)
    # a result.csv written before that column: the run's results.json has it
    result = out / "train" / "q2r" / "seed3" / "result.csv"
    (old,) = reproduce.read_csv(result)
    reproduce.write_csv(result, [{k: v for k, v in old.items() if k != "train_min_after"}])
    assert reproduce.train_min_after(out, "q2r", reproduce.read_csv(result)[0]) == 0.23
    (out / "train" / "q2r" / "seed3" / "results.json").unlink()
    assert reproduce.train_min_after(out, "q2r", reproduce.read_csv(result)[0]) is None
    # twice, other settings, not a run: one line each, nothing changed
    code, _, err = _run(capsys, ["adopt", str(run), "--out", str(out)])
    assert code == 2 and "has Q2R-Opt seed 3 already" in err
    other = _learn_bingrasp_run(tmp_path / "other", cfg, seed=4, gradient_steps=2)
    code, _, err = _run(capsys, ["adopt", str(other), "--out", str(out)])
    assert code == 2 and err.count("\n") == 1
    assert "other settings" in err and "gradient_steps=2 there, 1 (Q2Opt's default) here" in err
    code, _, err = _run(capsys, ["adopt", str(tmp_path / "nothing"), "--out", str(out)])
    assert code == 2 and "no results.json" in err
    assert sorted(p.name for p in (out / "train").glob("*/seed*")) == ["seed3"]


def test_qtopt_runs_at_its_own_learning_rate_unless_set_or_the_out_is_older(tmp_path, capsys):
    """RECIPE_BY_VARIANT: QT-Opt's training runs get Adam 3e-4 in place of RECIPE's 1e-3 (the
    same key order), the other variants RECIPE's; ``--set learning_rate=`` is every variant's;
    an --out made before it keeps 1e-3 for QT-Opt; adopt checks a run against its variant's."""
    from q2opt.recipe import env_recipe, parse_settings

    own = env_recipe(reproduce.ENV_ID).variant_settings
    assert {
        v: parse_settings(f"{k}={x}" for k, x in d.items())
        for v, d in reproduce.RECIPE_BY_VARIANT.items()
    } == {v: dict(d) for v, d in own.items()}

    def lr(cfg, variant):
        (job,) = [j for j in reproduce.plan(cfg)[1] if j.spec["variant"] == variant]
        argv = job.spec["argv"]
        pairs = argv[argv.index("--set") + 1 :]
        assert [p.partition("=")[0] for p in pairs] == [p.partition("=")[0] for p in cfg.settings]
        return parse_settings(pairs)["learning_rate"]

    out = tmp_path / "new"
    cfg = reproduce.parse_args(
        ["variants", "--seeds", "0", "--timesteps", "5000", "--out", str(out)]
    )
    assert (lr(cfg, "qtopt"), lr(cfg, "q2r"), lr(cfg, "q2f")) == (3e-4, 1e-3, 1e-3)
    assert cfg.train_settings()["by_variant"] == {"qtopt": {"learning_rate": "0.0003"}}
    mine = reproduce.parse_args(
        ["variants", "--seeds", "0", "--set", "learning_rate=0.002", "--out", str(tmp_path / "m")]
    )
    assert (lr(mine, "qtopt"), lr(mine, "q2r")) == (0.002, 0.002)
    assert "by_variant" not in mine.train_settings()
    # an --out whose settings.json predates RECIPE_BY_VARIANT: its QT-Opt runs stay at 1e-3
    old = tmp_path / "old"
    reproduce.check_settings(old, "train", {**cfg.train_settings(), "by_variant": None})
    saved = json.loads((old / "settings.json").read_text())
    del saved["train"]["by_variant"]
    (old / "settings.json").write_text(json.dumps(saved))
    again = reproduce.parse_args(["variants", "--seeds", "1", "--out", str(old)])
    assert lr(again, "qtopt") == 1e-3
    reproduce.check_settings(old, "train", again.train_settings())  # the same settings
    # adopt: a QT-Opt run at 3e-4 joins the new --out, one at 1e-3 is refused in one line
    reproduce.check_settings(out, "train", cfg.train_settings())
    run = _learn_bingrasp_run(tmp_path / "qt", cfg, 2, name="qtopt", learning_rate=0.0003)
    start = reproduce.snapshot_from(cfg)  # its checkpoints' scores come with it
    scores = f"checkpoint,env_steps,test_success\nfinal,,0.5\nensemble_{start}-5000,,0.625\n"
    (run / "qtopt" / "checkpoint_test.csv").write_text(scores)
    (run / "qtopt" / "model.zip").write_bytes(b"model")
    (run / "qtopt" / "replay_buffer.pkl").write_bytes(b"replay")  # --keep-replay's
    batch = reproduce.parse_args(["batch_rl", "--seeds", "2", "--out", str(out)])
    assert reproduce.plan(batch)[0][0].missing_needs()  # no QT-Opt run of seed 2 yet
    code, stdout, err = _run(capsys, ["adopt", str(run), "--out", str(out)])
    assert code == 0 and "adopted QT-Opt seed 2" in stdout, err
    # its replay comes with it: experiment 4's replay data for the seed
    assert (out / "train" / "qtopt" / "seed2" / "qtopt" / "replay_buffer.pkl").read_bytes() == (
        b"replay"
    )
    assert reproduce.plan(batch)[0][0].missing_needs() == []
    table = (out / "tables" / "variants.md").read_text()
    assert "exploration_steps=0 learning_starts=0 (QT-Opt: learning_rate=0.0003);" in table
    (row,) = _table_rows(out / "tables" / "variants.md")
    assert row[:3] == ["QT-Opt", "1", "0.470 (1 seed)"] and row[6] == "0.625 (1 seed)"
    at_1e3 = _learn_bingrasp_run(tmp_path / "qt1e-3", cfg, 3, name="qtopt")
    code, _, err = _run(capsys, ["adopt", str(at_1e3), "--out", str(out)])
    assert (
        code == 2
        and err.count("\n") == 1
        and "learning_rate=0.001 (Q2Opt's default) there, 0.0003 here" in err
    )


def test_the_snapshot_ensemble_starts_at_the_first_checkpoint_from_a_fifth_of_the_run():
    def cfg(timesteps, eval_freq):
        return reproduce.Config("variants", Path("."), timesteps=timesteps, eval_freq=eval_freq)

    assert reproduce.checkpoint_freq(cfg(50_000, 2500)) == 5000
    assert reproduce.snapshot_from(cfg(50_000, 2500)) == 10_000  # docs/results.md 1ab's
    assert reproduce.snapshot_from(cfg(60, 30)) == 30  # --quick: checkpoints 30, 60
    assert reproduce.snapshot_from(cfg(20_000, 0)) == 4000
    assert reproduce.snapshot_from(cfg(12_000, 2500)) == 2500  # a fifth: 2400, the next is 2500


def test_the_variants_table_reads_each_runs_ensemble_from_a_fifth_of_the_run(tmp_path):
    row = {"seed": "1", "run": "q2r"}
    assert reproduce.snapshot_success(tmp_path, "q2r", row, 10_000) is None  # no csv
    folder = tmp_path / "train" / "q2r" / "seed1" / "q2r"
    folder.mkdir(parents=True)
    lines = ["checkpoint,env_steps,test_success", "10000,10000,0.4", "final,,0.5"]
    lines += ["ensemble_5000-15000,,0.6"]  # a probe by hand: another start
    (folder / "checkpoint_test.csv").write_text("\n".join(lines) + "\n")
    assert reproduce.snapshot_success(tmp_path, "q2r", row, 10_000) is None  # not scored yet
    lines += ["ensemble_10000-50000,,0.73", "ensemble_10000-20000,,0.65"]
    (folder / "checkpoint_test.csv").write_text("\n".join(lines) + "\n")
    assert reproduce.snapshot_success(tmp_path, "q2r", row, 10_000) == 0.73  # the longest
    assert reproduce.snapshot_success(tmp_path, "q2r", row, 5000) == 0.6


def test_batch_rl_takes_the_replay_of_experiment_1s_qtopt_run_of_its_seed(tmp_path, capsys):
    variants = reproduce.parse_args(["variants", "--seeds", "2", "--out", str(tmp_path)])
    (_, trains) = reproduce.plan(variants)
    keeps = {j.spec["variant"]: "--keep-replay" in j.spec["argv"] for j in trains}
    assert keeps == {"qtopt": True, "q2r": False, "q2f": False}  # only the one batch RL reads
    cfg = reproduce.parse_args(["batch_rl", "--seeds", "2", "--out", str(tmp_path)])
    ((job,),) = reproduce.plan(cfg)
    run = tmp_path / "train" / "qtopt" / "seed2" / "qtopt"  # the variants job's learn_bingrasp
    assert trains[0].folder / "qtopt" == run
    a = job.spec["argv"]
    assert (job.folder / a[a.index("--online-run") + 1]).resolve() == run.resolve()
    assert a[a.index("--gradient-steps") + 1] == "10000" and "--online-steps" not in a
    assert a[a.index("--image-size") + 1] == "64" and a[a.index("--episodes") + 1] == "2000"
    assert job.needs == [run / "model.zip", run / "replay_buffer.pkl"]
    # without that run: one line that says what is missing and which command makes it
    code, out, _ = _run(capsys, ["batch_rl", "--seeds", "2", "--out", str(tmp_path)])
    assert code == 1
    (line,) = [x for x in out.splitlines() if "cannot start" in x]
    assert line.strip().startswith("cannot start batch RL seed 2: ")
    assert line.endswith(
        "model.zip is missing; its replay data is experiment 1's QT-Opt run of seed 2: run "
        "`reproduce.py variants --seeds 2 --variants qtopt` with this --out first"
    )


def test_a_training_that_starts_over_deletes_the_evaluations_of_an_earlier_model(
    tmp_path, monkeypatch
):
    # experiment 1's Q2F-Opt of seed 0 rerun in an --out that holds the safety and acting csvs
    # of an earlier model (its folder moved away): those jobs would skip them as done
    args = reproduce.parse_args(["variants", "--seeds", "0", "--variants", "q2f", "--quick"])
    args.out = tmp_path
    ((train,),) = [p for p in reproduce.plan(args) if p[0].spec["kind"] == "train"]
    kinds = [t["kind"] for t in train.spec["then"]]
    assert kinds == ["safety", "acting", "checkpoints"]
    stale = [tmp_path / "safety" / "seed0" / "q2f.csv", tmp_path / "safety" / "seed0" / "q2r.csv"]
    stale += [tmp_path / "acting" / "seed0" / f"{reproduce.slug(r)}.csv" for r in ("neutral",)]
    stale += [tmp_path / "safety" / "seed0" / "scripted.csv"]  # no model's: kept
    for path in stale:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("an earlier model's\n")
    train.folder.mkdir(parents=True)
    monkeypatch.chdir(train.folder)
    dropped = {p.resolve() for p in reproduce.drop_stale_evaluations(train.spec)}
    assert dropped == {stale[0].resolve(), stale[2].resolve()}  # its own policy's rows only
    assert stale[1].is_file() and not stale[0].exists() and not stale[2].exists()
    assert stale[3].is_file()
    assert reproduce.drop_stale_evaluations(train.spec) == []  # nothing left to delete
