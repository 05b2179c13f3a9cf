"""The ``q2opt`` command: a tiny end-to-end train/eval run and one-line errors for bad input."""

from __future__ import annotations

import csv

import pytest

from sb3_q2opt import cli


def test_train_then_eval_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(
        [
            "train", "--image-size", "48", "--timesteps", "40", "--exploration-steps", "20",
            "--learning-starts", "10", "--batch-size", "8", "--buffer-size", "200",
            "--eval-freq", "20", "--eval-episodes", "1", "--final-episodes", "2",
            "--out", str(out), "--no-progress", "--seed", "3",
        ]
    )  # fmt: skip
    assert rc == 0
    for name in ("model.zip", "eval.csv", "learning_curve.png", "config.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert len(rows) >= 2  # periodic evaluations + the final one
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    printed = capsys.readouterr().out
    assert "success rate" in printed
    assert "scripted exploration policy on the same episodes" in printed

    rc = cli.main(["eval", str(out / "model.zip"), "--episodes", "2", "--no-progress"])
    assert rc == 0
    assert "success rate" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "does-not-exist.zip"], "no such model file"),
        (["train", "--dataset", "nobody/nothing-v0", "--out", "{tmp}"], "nobody/nothing-v0"),
        (["train", "--image-size", "4", "--timesteps", "5", "--out", "{tmp}"], "image_size"),
        (["train", "--risk", "bogus(1)", "--image-size", "48", "--out", "{tmp}"], "bogus"),
    ],
)
def test_user_errors_are_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    argv = [a.replace("{tmp}", str(tmp_path / "out")) for a in argv]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("q2opt: error:")
    assert message in err
    assert "Traceback" not in err


def test_argparse_rejects_bad_numbers(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--timesteps", "0"])
    assert exc.value.code == 2
    assert "positive integer" in capsys.readouterr().err
