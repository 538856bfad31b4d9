"""`d4d train`: runs, resumes, and reports bad input as one line without a traceback."""

from __future__ import annotations

import json

from conftest import NO_FLOW_URI, ingested, one_line_error, run_d4d


def test_train_then_resume(train_ds, tmp_path):
    out = tmp_path / "run"
    first = run_d4d(
        "train", "world-model", "--data", train_ds, "--tiny", "--steps", "3", "--out", str(out), "--no-progress"
    )
    assert first.returncode == 0, first.stderr
    assert "trained world-model to step 3" in first.stdout
    again = run_d4d(
        "train",
        "world-model",
        "--data",
        train_ds,
        "--tiny",
        "--steps",
        "5",
        "--out",
        str(out),
        "--resume",
        "--no-progress",
        "--json",
    )
    assert again.returncode == 0, again.stderr
    res = json.loads(again.stdout)
    assert res["step"] == 5 and res["model"].endswith("model.pt")
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]


def test_bad_input_is_one_line(train_ds, tmp_path_factory, tmp_path):
    no_flow = ingested(tmp_path_factory, "noflow", NO_FLOW_URI)
    one_line_error(
        run_d4d("train", "world-model", "--data", no_flow, "--tiny", "--steps", "2", "--out", str(tmp_path / "a")),
        "needs modalities the dataset lacks",
        "flow",
    )
    (tmp_path / "nan.json").write_text(json.dumps({"optim": {"lr": 1e30, "warmup_steps": 1}, "model": {"blocks": 2}}))
    one_line_error(
        run_d4d(
            "train",
            "world-model",
            "--data",
            train_ds,
            "--tiny",
            "--config",
            str(tmp_path / "nan.json"),
            "--steps",
            "20",
            "--out",
            str(tmp_path / "b"),
            "--no-progress",
        ),
        "diverged",
    )
    ok = run_d4d(
        "train", "policy", "--data", train_ds, "--tiny", "--steps", "2", "--out", str(tmp_path / "c"), "--no-progress"
    )
    assert ok.returncode == 0, ok.stderr
    (tmp_path / "other.json").write_text(json.dumps({"model": {"hidden": 64}}))
    one_line_error(
        run_d4d(
            "train",
            "policy",
            "--data",
            train_ds,
            "--tiny",
            "--config",
            str(tmp_path / "other.json"),
            "--steps",
            "4",
            "--out",
            str(tmp_path / "c"),
            "--resume",
        ),
        "another config",
        "model.hidden: 128 -> 64",
    )
