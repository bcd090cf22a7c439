"""The thread settings side of `speed.py`: the predict-threads table (both U-Nets, each
backend and thread count, idle and beside busy processes) and the contention defaults before /
after (`agents.common.threads`), each mode in a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import step_times
from _speed_setup import (
    CONTENTION_MODES,
    HAVE_ORT,
    HORIZON,
    LOWDIM_NETS,
    N_ACT,
    N_OBS,
    OBS_DIM,
    call_times,
    chunk_spaces,
    lowdim_episodes,
    make_agent,
    predict_latency,
    summary,
)

from agents import CotAgent
from agents.common.base_agent import BaseAgent
from agents.common.inference import ChunkSampler
from agents.common.threads import predict_threads_for


@contextmanager
def busy_loops(n: int) -> Iterator[int]:
    """Run the block beside ``n`` busy-loop processes (one core each); yields ``n``."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    if spinners:
        time.sleep(1.0)  # let them take their cores
    try:
        yield n
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def contention_child(mode: str, calls: int, steps: int) -> None:
    """Predict and train in this fresh process under ``mode``'s defaults; print JSON.

    Run by `contention_section` after importing torch first ("before": then `agents` leaves
    OpenMP's wait policy alone) or `agents` first (the library's default).
    """
    obs_space, act_space = chunk_spaces(False)
    agent = CotAgent(
        "UnetPolicy",
        horizon=HORIZON,
        n_obs_steps=N_OBS,
        n_action_steps=N_ACT,
        policy_kwargs={"preset": "cpu"},
        observation_space=obs_space,
        action_space=act_space,
        batch_size=8,
        n_clusters=8,
        device="cpu",
        seed=0,
        verbose=0,
    )
    dataset = lowdim_episodes(10, 100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the oversubscription warning
        agent.learn(dataset, 1, progress_bar=False)
    if mode.startswith("before"):
        agent.predict_threads = None
    if mode.endswith("(1)"):
        torch.set_num_threads(1)
    window = np.zeros((N_OBS, OBS_DIM), np.float32)
    out = {"predict": summary(predict_latency(agent, window, calls))}
    trainer = make_agent("COT", "MlpPolicy", {}, coupling="independent", batch_size=256)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out["train"] = summary(step_times(trainer, dataset, 2, steps))
    out["torch_threads"] = torch.get_num_threads()
    out["omp_wait_policy"] = os.environ.get("OMP_WAIT_POLICY")
    print(json.dumps(out))


def contention_section(calls: int, steps: int) -> list:
    """Each mode in a fresh process, on an idle machine and with a busy loop on every core."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    rows = []
    for busy in (False, True):
        with busy_loops((os.cpu_count() or 1) if busy else 0) as n_busy:
            for mode in CONTENTION_MODES:
                first = "torch" if mode.startswith("before") else "agents"
                code = (
                    f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                    f"import {first}; import _speed_threads; "
                    f"_speed_threads.contention_child({mode!r}, {calls}, {steps})"
                )
                out = subprocess.run(
                    [sys.executable, "-c", code],
                    check=True,
                    capture_output=True,
                    text=True,
                    env=env,
                    timeout=900,
                )
                stats = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append({"busy_loops": n_busy, "mode": mode, **stats})
                print(f"  contention {rows[-1]}", flush=True)
    return rows


#: (backend, threads, spinning) rows of the predict-threads table; spinning applies to
#: ONNX Runtime only (None: the library's session, which spins only with one thread).
THREAD_ROWS = [
    ("torchscript", 1, None),
    ("torchscript", 2, None),
    ("onnxruntime", 1, None),
    ("onnxruntime", 2, None),
    ("onnxruntime", 2, True),
]


def spinning_session_latency(agent: BaseAgent, window: Any, calls: int, threads: int) -> list:
    """Wall seconds of the agent's ONNX graph in a session with ONNX Runtime's default
    spin-waiting threads (what `agents.common.onnx_runtime` turns off), numpy in and out."""
    import onnxruntime as ort

    from agents.common.inference import example_inputs
    from agents.common.onnx_runtime import onnx_bytes

    sampler = ChunkSampler(agent, torch.device("cpu"))
    obs, noise = example_inputs(agent)
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(onnx_bytes(sampler, obs, noise), options)
    key = sampler.obs_keys[0]
    feed = {f"obs.{key}": window[None].astype(np.float32), "noise": noise.numpy()}
    return call_times(lambda: session.run(None, feed), calls)


def threads_section(calls: int) -> list:
    """Batch-1 midpoint-2 chunks of both U-Nets per backend and thread count, on an idle
    machine and beside one busy loop per core; which count ``predict_threads="auto"`` picks."""
    obs_space, act_space = chunk_spaces(False)
    window = np.zeros(obs_space.shape, np.float32)
    agents = {}
    for name in ("U-Net cpu", "U-Net dp"):
        policy, kwargs = LOWDIM_NETS[name]
        agent = make_agent(
            "COT", policy, kwargs, observation_space=obs_space, action_space=act_space,
            batch_size=8, n_clusters=8,
        )  # fmt: skip
        agent.learn(lowdim_episodes(4, 64), 1, progress_bar=False)
        agent.solver, agent.nfe = "midpoint", 2
        agents[name] = agent
    previous = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)  # predict_threads can only lower it
    rows = []
    try:
        for busy in (False, True):
            with busy_loops((os.cpu_count() or 1) if busy else 0) as n_busy:
                for name, agent in agents.items():
                    auto = {
                        b: predict_threads_for("auto", agent.inference_model, b == "onnxruntime")
                        for b in ("torchscript", "onnxruntime")
                    }
                    n = max(5, calls // 3) if name == "U-Net dp" else calls
                    for backend, threads, spinning in THREAD_ROWS:
                        if backend == "onnxruntime" and not HAVE_ORT:
                            continue
                        if spinning:
                            times = spinning_session_latency(agent, window, n, threads)
                        else:
                            agent.predict_backend, agent.predict_threads = backend, threads
                            times = predict_latency(agent, window, n)
                        row = {
                            "network": name, "backend": backend, "threads": threads,
                            "spinning": bool(spinning), "busy_loops": n_busy,
                            "auto": threads == auto[backend] and not spinning, **summary(times),
                        }  # fmt: skip
                        rows.append(row)
                        print(f"  threads {row}", flush=True)
                    agent.predict_backend, agent.predict_threads = "torchscript", "auto"
    finally:
        torch.set_num_threads(previous)
    return rows
