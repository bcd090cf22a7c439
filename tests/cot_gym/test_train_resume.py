"""`cot-gym train --resume`: a run killed with SIGKILL at a random step and resumed from its
last checkpoint ends with the weights of the same run left alone."""

from __future__ import annotations

import contextlib
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from agents import CotAgent
from cot_gym.cli import main

#: A step of this tiny model takes milliseconds: the kill lands in the first quarter of the
#: run, so hundreds of steps (seconds, even on a loaded CI machine) are still to go then.
STEPS, EVERY = 1000, 10


def train_argv(root: Path, out: str) -> list[str]:
    return ["train", "--task", "pusht", "--method", "cot", "--steps", str(STEPS),
            "--episodes", "2", "--policy", "MlpPolicy", "--batch-size", "16",
            "--policy-kwargs", '{"hidden_dim": 32, "n_blocks": 1}', "--n-clusters", "4",
            "--datasets-dir", str(root / "data"), "--out", str(root / out),
            "--checkpoint-every", str(EVERY), "--eval-episodes", "0", "--device", "cpu",
            "--no-progress"]  # fmt: skip


def cli(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same kernels in every process
    command = [sys.executable, "-m", "cot_gym.cli", *argv]
    return subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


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
    assert whole.wait(timeout=300) == 0, whole.stderr.read()
    return root


def test_a_killed_run_resumed_from_its_last_checkpoint_ends_identical(uninterrupted):
    root, run = uninterrupted, uninterrupted / "killed"
    rng = random.Random()
    # Checkpoints written before the kill; three quarters of the run are still to go then.
    kill_after = rng.randint(1, STEPS // EVERY // 4)
    killed = cli(train_argv(root, "killed"))
    deadline, lowered = time.monotonic() + 300, False
    while (written := len(checkpoints(run))) < kill_after and killed.poll() is None:
        assert time.monotonic() < deadline, "the run wrote no checkpoint in 300 s"
        if written and not lowered:
            # Training has started: at the lowest priority from here, a busy machine slows
            # the run rather than this poll (CI once saw the run end between two polls).
            with contextlib.suppress(ProcessLookupError):  # ended meanwhile: asserted below
                os.setpriority(os.PRIO_PROCESS, killed.pid, 19)
            lowered = True
        time.sleep(0.01)
    time.sleep(rng.uniform(0.0, 0.05))  # anywhere in the next steps, a checkpoint save too
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert not (run / "model.zip").exists(), f"the run finished before the kill ({kill_after})"
    last = checkpoints(run)[-1]
    # Resumed in a process like the others: bit-identity holds at the same thread count.
    resumed = cli(["train", "--resume", str(last), "--eval-episodes", "0", "--no-progress"])
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    final, reference = weights(run / "model.zip"), weights(root / "whole" / "model.zip")
    assert final.keys() == reference.keys()
    for key in final:
        torch.testing.assert_close(final[key], reference[key], rtol=0, atol=0, msg=key)
    assert not list(run.rglob("*.tmp")), "a killed save left its temporary file behind"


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
