"""`cot-gym` train / eval / bench / quickstart: complete help, a tiny end-to-end run, errors."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from agents import CotAgent, DiffusionAgent
from cot_gym import cli
from cot_gym.cli import HelpFormatter, build_parser, main
from cot_gym.quickstart import _probe_step_s, _steps_in_budget, _train_all
from cot_gym.train import TrainSettings, load_agent

SUBCOMMAND_NAMES = [
    "collect", "train", "reflow", "eval", "export", "export-dataset", "serve", "bench",
    "quickstart",
]  # fmt: skip


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def test_every_subcommand_is_registered():
    assert list(_subparsers()) == SUBCOMMAND_NAMES


def test_every_subcommand_takes_no_progress():
    for name, parser in _subparsers().items():
        assert "--no-progress" in parser._option_string_actions, name


@pytest.mark.parametrize("value", ["abc", "0", "1.5"])
def test_a_bad_count_names_the_expected_value_not_a_helper(value, capsys):
    with pytest.raises(SystemExit):
        main(["collect", "--task", "pusht", "--episodes", value, "--out", "x"])
    error = capsys.readouterr().err
    assert f"argument --episodes: expected an integer >= 1, got '{value}'" in error
    assert "_positive" not in error


@pytest.mark.parametrize("name", SUBCOMMAND_NAMES)
def test_help_documents_every_option_with_its_default(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    parser = _subparsers()[name]
    formatter = HelpFormatter(prog=parser.prog)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{name}: {action.dest} has no help text"
        help_string = formatter._get_help_string(action)
        assert "default" in help_string or "(required)" in help_string, (name, action.dest)
        for flag in action.option_strings:
            assert flag in text, f"{name} --help does not show {flag}"


def test_the_command_list_names_each_subcommand_without_input_markers(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in SUBCOMMAND_NAMES)
    assert "(required)" not in text and "(default: none)" not in text


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A 4-step tiny U-Net COT agent on 2 collected push-T demos, checkpointed every 2 steps."""
    root = tmp_path_factory.mktemp("cli")
    argv = ["train", "--task", "pusht", "--coupling", "cot", "--steps", "4", "--episodes", "2",
            "--policy", "UnetPolicy", "--preset", "tiny", "--batch-size", "16",
            "--datasets-dir", str(root / "data"),
            "--out", str(root / "run"), "--checkpoint-every", "2", "--eval-episodes", "1",
            "--eval-envs", "1", "--device", "cpu", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    return root


def test_train_collects_trains_checkpoints_and_evaluates(trained):
    run = trained / "run"
    assert (trained / "data" / "cot_gym" / "pusht-keypoints-v0").is_dir()
    agent = CotAgent.load(run / "model.zip", device="cpu")
    assert agent.num_timesteps == 4 and agent.coupling_name == "cot"
    assert agent.policy_kwargs == {"preset": "tiny"}
    for step in (2, 4):
        assert CotAgent.load(run / "checkpoints" / f"model_{step}_steps.zip").num_timesteps == step
    record = json.loads((run / "train.json").read_text())
    assert record["settings"]["steps"] == 4 and record["settings"]["batch_size"] == 16
    assert 0 < record["train_cpu_s"] and 0 < record["train_wall_s"]
    assert json.loads((run / "eval.json").read_text())["n_episodes"] == 1


def test_eval_prints_the_table_and_writes_json(trained, capsys):
    model, out = trained / "run" / "model.zip", trained / "eval_nfe1.json"
    argv = ["eval", "--model", str(model), "--episodes", "1", "--eval-envs", "1",
            "--nfe", "1", "--solver", "euler", "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "cot euler NFE 1" in text
    for row in ("success rate", "mean max reward", "mean max coverage", "predict ms/call median"):
        assert row in text
    result = json.loads(out.read_text())
    assert result["task"] == "pusht" and result["n_episodes"] == 1
    assert [e["seed"] for e in result["episodes"]] == [100_000]
    # The saved agent keeps its own sampler; the override applied only to this evaluation.
    assert load_agent(model).nfe == 2


def test_eval_backends_are_the_agents_and_eager():
    from agents.common.prediction import PREDICT_BACKENDS
    from cot_gym.cli import BACKENDS

    assert BACKENDS == (*PREDICT_BACKENDS, "eager")


@pytest.mark.parametrize("backend", ["onnxruntime", "eager"])
def test_eval_backends_give_the_same_episodes(trained, backend, tmp_path):
    pytest.importorskip("onnxruntime")
    model = trained / "run" / "model.zip"
    results = {}
    for name in ("torchscript", backend):
        out = tmp_path / f"{name}.json"
        argv = ["eval", "--model", str(model), "--episodes", "1", "--eval-envs", "1",
                "--backend", name, "--json", str(out)]  # fmt: skip
        assert main(argv) == 0
        results[name] = json.loads(out.read_text())["episodes"][0]
    # Equal within float rounding: the same seeded episode reaches the same coverage.
    assert results[backend]["max_reward"] == pytest.approx(results["torchscript"]["max_reward"])


@pytest.mark.parametrize("suffix", [".onnx", ".pt"])
def test_export_writes_a_standalone_policy(trained, suffix, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    out = tmp_path / f"policy{suffix}"
    argv = ["export", "--model", str(trained / "run" / "model.zip"), "--out", str(out),
            "--nfe", "1", "--solver", "euler"]  # fmt: skip
    assert main(argv) == 0
    assert out.is_file() and "cot euler NFE 1" in capsys.readouterr().out
    if suffix == ".onnx":
        import onnxruntime

        session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        meta = json.loads(session.get_modelmeta().custom_metadata_map["policy.json"])
        assert (meta["solver"], meta["nfe"]) == ("euler", 1)


def test_train_and_eval_diffusion_policy(trained, capsys):
    run = trained / "dp"
    argv = ["train", "--coupling", "dp", "--steps", "2", "--preset", "tiny", "--batch-size", "16",
            "--datasets-dir", str(trained / "data"), "--out", str(run), "--checkpoint-every", "0",
            "--eval-episodes", "0", "--device", "cpu", "--no-progress",
            "--precision", "bfloat16"]  # fmt: skip
    assert main(argv) == 0  # reuses the collected dataset
    assert DiffusionAgent.load(run / "model.zip").config.precision == "bfloat16"
    assert not (run / "checkpoints").exists() and not (run / "eval.json").exists()
    model = run / "model.zip"
    assert main(["eval", "--model", str(model), "--episodes", "1", "--eval-envs", "1"]) == 0
    assert "dp DDIM NFE 10" in capsys.readouterr().out
    assert (run / "model.eval.json").is_file()
    with pytest.raises(SystemExit, match="DDIM: solver applies to flow agents only"):
        main(["eval", "--model", str(model), "--solver", "euler"])


def test_eval_with_raw_weights_predicts_with_the_trained_network_not_the_ema(trained, capsys):
    model = trained / "run" / "model.zip"
    argv = ["eval", "--model", str(model), "--episodes", "1", "--eval-envs", "1", "--weights",
            "raw", "--deterministic", "--json", str(trained / "raw.json")]  # fmt: skip
    assert main(argv) == 0
    assert "cot midpoint NFE 2 (raw weights)" in capsys.readouterr().out
    raw = json.loads((trained / "raw.json").read_text())["episodes"][0]
    argv[argv.index("raw")] = "ema"
    argv[-1] = str(trained / "ema.json")
    assert main(argv) == 0
    ema = json.loads((trained / "ema.json").read_text())["episodes"][0]
    assert raw["seed"] == ema["seed"] and raw["total_reward"] != ema["total_reward"]


def test_reflow_saves_a_one_step_student_and_records_the_stage(trained, capsys):
    teacher = trained / "run" / "model.zip"
    before = teacher.read_bytes()
    argv = ["reflow", "--model", str(teacher), "--steps", "3", "--teacher-nfe", "2",
            "--eval-episodes", "1", "--eval-envs", "1", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    out = trained / "run-reflow"  # beside the teacher's run, which is left as it was
    assert teacher.read_bytes() == before
    student = CotAgent.load(out / "model.zip", device="cpu")
    assert (student.solver, student.nfe, student.num_timesteps) == ("euler", 1, 3)
    record = json.loads((out / "reflow.json").read_text())
    assert (record["teacher_solver"], record["teacher_nfe"], record["steps"]) == ("midpoint", 2, 3)
    assert record["teacher_steps"] == 4 and record["cpu_s"] > 0
    assert json.loads((out / "eval.json").read_text())["n_episodes"] == 1
    assert "euler NFE 1" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="would overwrite the teacher"):
        main(["reflow", "--model", str(teacher), "--out", str(trained / "run"), "--steps", "1"])
    with pytest.raises(SystemExit, match=r"no train\.json"):
        main(["reflow", "--model", str(out / "model.zip"), "--steps", "1"])


@pytest.mark.parametrize("command", ["train", "eval", "collect"])
def test_unknown_task_is_a_clear_error(command, tmp_path):
    argv = {
        "train": ["train", "--task", "no-such-task", "--out", str(tmp_path)],
        "eval": ["eval", "--task", "no-such-task", "--model", str(tmp_path / "m.zip")],
        "collect": ["collect", "--task", "no-such-task", "--episodes", "1"],
    }[command]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    message = str(exit_info.value)
    assert "unknown task 'no-such-task'" in message and "pusht" in message
    assert not any(tmp_path.iterdir())


def test_eval_of_a_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no agent archive at"):
        main(["eval", "--model", str(tmp_path / "missing.zip")])


@pytest.mark.parametrize("content", ["empty", "empty-data", "garbage"])
def test_train_on_a_folder_that_is_no_dataset_is_a_clear_error(tmp_path, content):
    folder = tmp_path / "data" / "cot_gym" / "broken-v0"
    folder.mkdir(parents=True)
    if content != "empty":
        (folder / "data").mkdir()
    if content == "garbage":
        (folder / "data" / "main_data.hdf5").write_bytes(b"not hdf5")
        (folder / "data" / "metadata.json").write_text("{}")
    argv = ["train", "--dataset", "cot_gym/broken-v0", "--datasets-dir", str(tmp_path / "data"),
            "--out", str(tmp_path / "run"), "--steps", "1", "--eval-episodes", "0"]  # fmt: skip
    with pytest.raises(SystemExit, match="is not a Minari dataset"):
        main(argv)


def test_train_rejects_a_solver_for_diffusion_policy(tmp_path):
    with pytest.raises(SystemExit, match="DDIM: solver applies to flows only"):
        main(["train", "--coupling", "dp", "--solver", "euler", "--out", str(tmp_path)])


def test_bench_runs_a_script_by_name_with_its_arguments(tmp_path, monkeypatch):
    (tmp_path / "benchmarks").mkdir()
    script = tmp_path / "benchmarks" / "echo.py"
    script.write_text(
        "import json, os, sys\n"
        "json.dump({'argv': sys.argv[1:], 'cwd': os.getcwd()}, open(sys.argv[-1], 'w'))\n"
    )
    monkeypatch.setattr(cli, "benchmarks_dir", lambda: tmp_path / "benchmarks")
    out = tmp_path / "out.json"
    assert main(["bench", "echo", "--quick", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record == {"argv": ["--quick", str(out)], "cwd": str(tmp_path)}
    with pytest.raises(SystemExit, match="unknown benchmark 'nope'; available: echo"):
        main(["bench", "nope"])


def test_bench_lists_the_repository_benchmarks():
    names = cli._benchmark_names()
    assert {"toy", "coupling_overhead", "speed", "pusht_expert", "experts"} <= set(names)


def test_console_script_entry_point():
    import importlib.metadata

    (entry,) = [e for e in importlib.metadata.entry_points(group="console_scripts")
                if e.name == "cot-gym"]  # fmt: skip
    assert entry.value == "cot_gym.cli:main"


def test_quickstart_fits_the_steps_to_its_time_budget(trained):
    dataset = trained / "data" / "cot_gym" / "pusht-keypoints-v0"
    settings = TrainSettings(task="pusht", steps=250, policy="MlpPolicy", batch_size=16,
                             device="cpu")  # fmt: skip
    step_s = _probe_step_s(settings, dataset, threads=1)
    assert 0 < step_s < 10
    assert _steps_in_budget(1e9, step_s, cap=250) == 250  # capped at --steps
    assert _steps_in_budget(-5.0, step_s, cap=250) == 100  # the earlier stages overran: floor
    assert _steps_in_budget(1234 * 0.1, 0.1, cap=10_000) == 1200  # a multiple of 100


def test_quickstart_training_probes_side_by_side_then_trains_the_fitted_steps(trained, tmp_path):
    dataset = trained / "data" / "cot_gym" / "pusht-keypoints-v0"
    base = TrainSettings(task="pusht", steps=10_000, policy="MlpPolicy", batch_size=16,
                         device="cpu")  # fmt: skip
    runs = {"COT": replace(base, method="cot"), "CFM": replace(base, method="cfm")}
    probed = []

    def fit(step_s: float) -> int:
        probed.append(step_s)
        return 100

    paths, steps = _train_all(runs, dataset, tmp_path / "fit", jobs=2, progress=False, fit=fit)
    assert steps == 100 and len(probed) == 1 and probed[0] > 0
    # The same weights as runs told to train 100 steps: the probe leaves no trace in a worker.
    fixed = {label: replace(s, steps=100) for label, s in runs.items()}
    again, _ = _train_all(fixed, dataset, tmp_path / "fixed", jobs=2, progress=False)
    for label, path in paths.items():
        agent, same = load_agent(path), load_agent(again[label])
        assert agent.num_timesteps == 100  # the fitted steps (the probe ran 60 in the worker)
        weights, same_weights = agent.policy.state_dict(), same.policy.state_dict()
        assert weights.keys() == same_weights.keys()
        for name, value in weights.items():
            torch.testing.assert_close(value, same_weights[name], rtol=0, atol=0)


@pytest.mark.slow
def test_quickstart_tiny_budget(tmp_path, capsys):
    argv = ["quickstart", "--out", str(tmp_path), "--episodes", "2", "--steps", "6",
            "--minutes", "0", "--moons-steps", "5",
            "--batch-size", "16", "--eval-episodes", "2", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "COT midpoint NFE 2" in text and "CFM midpoint NFE 2" in text
    assert "success rate: share of episodes" in text
    assert "conditioned two moons, 5 steps per method" in text
    record = json.loads((tmp_path / "quickstart.json").read_text())
    # push-T's recipe network, at the batch given on the command line.
    assert (record["network"], record["batch_size"]) == ("UnetPolicy {'preset': 'small'}", 16)
    assert list(record["moons"]) == ["CFM", "OT-CFM", "COT"]
    assert set(record["moons"]["COT"]) == {"euler-1", "midpoint-2"}
    assert list(record["results"]) == [
        "COT midpoint NFE 2", "CFM midpoint NFE 2", "COT euler NFE 1", "CFM euler NFE 1"
    ]  # fmt: skip
    for label, coupling in (("COT", "cot"), ("CFM", "independent")):
        agent = CotAgent.load(tmp_path / label.lower() / "model.zip")
        assert agent.coupling_name == coupling and agent.num_timesteps == 6
    assert (tmp_path / "cot_rollouts.gif").stat().st_size > 0


def test_eval_with_a_delay_records_it_and_rejects_bad_ones(trained, capsys):
    model, out = trained / "run" / "model.zip", trained / "eval_delay.json"
    argv = ["eval", "--model", str(model), "--episodes", "1", "--eval-envs", "1",
            "--delay", "3", "--join", "ensemble", "--threshold", "1", "--n-action-steps", "5",
            "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "delay [steps] median" in capsys.readouterr().out
    realtime = json.loads(out.read_text())["realtime"]
    assert realtime["execution"]["join"] == "ensemble" and set(realtime["delays"]) == {3}
    assert realtime["execution"]["threshold"] == 1
    assert realtime["execution"]["n_action_steps"] == 5
    with pytest.raises(SystemExit):
        main(["eval", "--model", str(model), "--threshold", "2"])
    assert "give --delay too" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--model", str(model), "--delay", "measured", "--delay-quantile", "2"])
    assert "delay_quantile must be a number in [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--model", str(model), "--delay", "-1"])
    assert "delay must be an int >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--model", str(model), "--delay", "soon"])


def test_eval_with_join_bid_takes_an_early_checkpoint_as_the_weak_policy(trained, capsys):
    run, out = trained / "run", trained / "eval_bid.json"
    weak = run / "checkpoints" / "model_2_steps.zip"
    common = ["eval", "--model", str(run / "model.zip"), "--episodes", "1", "--eval-envs", "1",
              "--delay", "2", "--weak-model", str(weak)]  # fmt: skip
    assert main([*common, "--join", "bid", "--json", str(out)]) == 0
    realtime = json.loads(out.read_text())["realtime"]
    assert realtime["execution"]["join"] == "bid"
    assert realtime["weak_policy"] == {"type": "CotAgent", "steps": 2}
    with pytest.raises(SystemExit):
        main([*common, "--join", "best_of_n"])
    assert "--weak-model is for --join bid (got --join best_of_n)" in capsys.readouterr().err


def test_train_with_prefix_rows_evaluates_with_join_prefix(trained, tmp_path, capsys):
    out = tmp_path / "prefix"
    argv = ["train", "--task", "pusht", "--steps", "2", "--episodes", "2", "--policy",
            "UnetPolicy", "--preset", "tiny", "--batch-size", "16", "--prefix-rows", "5",
            "--prefix-weighting", "uniform",
            "--datasets-dir", str(trained / "data"), "--out", str(out), "--eval-episodes", "0",
            "--device", "cpu", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    config = CotAgent.load(out / "model.zip").config
    assert (config.prefix_rows, config.prefix_weighting) == (5, "uniform")
    record = tmp_path / "prefix.json"
    assert main(["eval", "--model", str(out / "model.zip"), "--episodes", "1", "--eval-envs",
                 "1", "--delay", "2", "--join", "prefix", "--json", str(record)]) == 0  # fmt: skip
    assert json.loads(record.read_text())["realtime"]["execution"]["join"] == "prefix"
    with pytest.raises(SystemExit):  # a model trained without a prefix
        main(["eval", "--model", str(trained / "run" / "model.zip"), "--delay", "2",
              "--join", "prefix"])  # fmt: skip
    assert "prefix_rows > 0" in capsys.readouterr().err
    # Its prefixed policy exports; a model trained without a prefix has none to export.
    exported = tmp_path / "prefixed.onnx"
    assert main(["export", "--model", str(out / "model.zip"), "--out", str(exported),
                 "--prefixed"]) == 0  # fmt: skip
    assert "continues up to 5 known rows" in capsys.readouterr().out and exported.is_file()
    with pytest.raises(SystemExit):
        main(["export", "--model", str(trained / "run" / "model.zip"), "--out",
              str(tmp_path / "plain.onnx"), "--prefixed"])  # fmt: skip
    assert "prefixed export needs an agent trained with prefix_rows > 0" in capsys.readouterr().err
