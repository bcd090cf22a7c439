"""`cot-gym train --resume`: a run killed with SIGKILL at a random step (or in the middle of
a checkpoint save) and resumed from its last checkpoint ends with the weights of the same run
left alone."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agents import CotAgent
from cot_gym.cli import main

STEPS, EVERY = 1000, 10

#: ``cot-gym train`` in a process that SIGKILLs itself right after gradient step ``argv[1]``
#: or, with ``argv[2] == "save"``, inside the first archive save after that step (its
#: temporary file half written). The process picks the moment itself, so a busy machine
#: cannot let the run finish before a kill sent from outside arrives (CI saw that twice).
KILLED_AT = """
import os, signal, sys, torch
from torch.optim.optimizer import register_optimizer_step_post_hook
from cot_gym.cli import main
kill_step, in_save, steps, save = int(sys.argv[1]), sys.argv[2] == "save", 0, torch.save
def count(optimizer, args, kwargs):
    global steps
    steps += 1
    if steps == kill_step and not in_save:
        os.kill(os.getpid(), signal.SIGKILL)
def save_then_die(*args, **kwargs):
    save(*args, **kwargs)
    if in_save and steps >= kill_step:
        os.kill(os.getpid(), signal.SIGKILL)
register_optimizer_step_post_hook(count)
torch.save = save_then_die
sys.exit(main(sys.argv[3:]))
"""


def train_argv(root: Path, out: str) -> list[str]:
    return ["train", "--task", "pusht", "--method", "cot", "--steps", str(STEPS),
            "--episodes", "2", "--policy", "MlpPolicy", "--batch-size", "16",
            "--policy-kwargs", '{"hidden_dim": 32, "n_blocks": 1}', "--n-clusters", "4",
            "--datasets-dir", str(root / "data"), "--out", str(root / out),
            "--checkpoint-every", str(EVERY), "--eval-episodes", "0", "--device", "cpu",
            "--no-progress"]  # fmt: skip


def run(command: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same kernels in every process
    return subprocess.run(
        [sys.executable, *command], env=env, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True, timeout=300,
    )  # fmt: skip


def cli(argv: list[str]) -> subprocess.CompletedProcess:
    return run(["-m", "cot_gym.cli", *argv])


def checkpoints(run: Path) -> list[Path]:
    found = (run / "checkpoints").glob("model_*_steps.zip")
    return sorted(found, key=lambda p: int(re.findall(r"\d+", p.name)[0]))


def weights(path: Path) -> dict[str, torch.Tensor]:
    agent = CotAgent.load(path, device="cpu")
    ema = {f"ema.{k}": v for k, v in agent.ema.averaged.state_dict().items()}
    return {**agent.policy.state_dict(), **ema}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("resume")
    whole = cli(train_argv(root, "whole"))
    assert whole.returncode == 0, whole.stderr
    return root


@pytest.mark.parametrize("moment", ["step", "save"])
def test_a_killed_run_resumed_from_its_last_checkpoint_ends_identical(uninterrupted, moment):
    root, run_dir = uninterrupted, uninterrupted / f"killed-{moment}"
    # Anywhere in the first quarter, after the first checkpoint; a save is killed at its step,
    # so never the first save's (then no checkpoint would be left to resume from).
    if moment == "save":
        kill_step = random.randrange(2 * EVERY, STEPS // 4 + 1, EVERY)
    else:
        kill_step = random.randint(EVERY + 1, STEPS // 4)
    killed = run(["-c", KILLED_AT, str(kill_step), moment, *train_argv(root, run_dir.name)])
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert not (run_dir / "model.zip").exists()
    last = checkpoints(run_dir)[-1]
    assert last.name == f"model_{(kill_step - 1) // EVERY * EVERY}_steps.zip", kill_step
    if moment == "save":
        assert list(run_dir.rglob("*.tmp")), "the killed save left no temporary file to clean"
    # Resumed in a process like the others: bit-identity holds at the same thread count.
    resumed = cli(["train", "--resume", str(last), "--eval-episodes", "0", "--no-progress"])
    assert resumed.returncode == 0, resumed.stderr
    final, reference = weights(run_dir / "model.zip"), weights(root / "whole" / "model.zip")
    assert final.keys() == reference.keys()
    for key in final:
        torch.testing.assert_close(final[key], reference[key], rtol=0, atol=0, msg=key)
    assert not list(run_dir.rglob("*.tmp")), "a killed save left its temporary file behind"


def test_resume_refuses_training_options_and_foreign_checkpoints(uninterrupted, capsys):
    last = checkpoints(uninterrupted / "whole")[-1]
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--resume", str(last), "--steps", "9"])
    assert exit_info.value.code == 2 and "--steps" in capsys.readouterr().err
    lone = uninterrupted / "lone.zip"
    lone.write_bytes(last.read_bytes())
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--resume", str(lone)])
    assert exit_info.value.code == 2 and "train.json" in capsys.readouterr().err


def test_torchrun_trains_one_model_on_two_ranks(uninterrupted):
    """``torchrun --nproc_per_node 2 -m cot_gym.cli train``: one model, saved by rank 0."""
    root = uninterrupted
    argv = [arg if arg != str(STEPS) else "20" for arg in train_argv(root, "ddp")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc_per_node", "2", "-m", "cot_gym.cli", *argv]  # fmt: skip
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    agent = CotAgent.load(root / "ddp" / "model.zip", device="cpu")
    assert agent.num_timesteps == 20 and agent.batch_size == 16
    assert [p.name for p in checkpoints(root / "ddp")] == [
        "model_10_steps.zip",
        "model_20_steps.zip",
    ]
    assert done.stdout.count("saved ") == 1
