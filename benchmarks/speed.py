"""Speed of COT Policy vs Diffusion Policy on CPU: predict latency, training steps, data, PCA.

Sections, all on synthetic data of push-T's shapes (chunks of
16 x 2-D actions, windows of 2 frames of a 5-D state, or of a 96x96 RGB camera + 2-D agent
position):

1. Predict latency per chunk: public ``agent.predict`` on one obs window (batch 1, warm,
   a chunk env's spaces so it returns the whole chunk), median and p95 over ``--calls``
   calls, for COT at NFE 1 (Euler), 2 and 4 (midpoint) and DP-DDIM at NFE 10 / 100, on
   the MLP and the "cpu" and "dp" U-Net presets (and the image policy), on the paths:
   eager (``fast_predict=False``), the default traced fast path, the ONNX Runtime fast
   path (``predict_backend="onnxruntime"``, when onnxruntime is installed), and the
   `agent.export` artifacts (``.pt`` and ``.onnx``) called directly; with the ratio to
   issue 12's targets. The per env step figure is the chunk latency amortised over
   ``n_action_steps = 8`` executed actions. Beside it: this core's memory bandwidth and
   matmul rate against each network's weight bytes and FLOPs (how far a batch-1 forward is
   from the hardware's floors), the sampler graph under each backend measured (eager
   module, TorchScript trace, trace + freeze, ``torch.compile``, TorchScript script, ONNX
   Runtime), AdamW's CPU
   implementations and the EMA update, and the contention defaults before / after
   (`agents.common.threads`) with and without busy processes on every core.
2. Training step time: median wall time between consecutive `learn` steps after warm-up
   (batch 256 low-dim; batch 64 images at 96x96 with the "cpu" U-Net preset, which is what
   this CPU can train, not DP's image network).
3. COT coupling overhead on the "cpu" U-Net step: ``cot`` vs ``independent``, with batches
   built in one DataLoader worker (``num_workers=1``, the coupling overlaps the step) or in
   the training process (0). Runs alternate between couplings to cancel load drift.
4. Data pipeline: samples/s of ``FlowBatchBuilder`` with the COT coupling (batch 256), in
   one process, vs the samples/s of a training step.
5. Image PCA of the COT conditions on a synthetic 25k-frame 96x96x3 uint8 set: fit time and
   peak memory (in a fresh subprocess: ``ru_maxrss`` and tracemalloc's peak).

Every ratio is computed from numbers of the same run. Writes ``docs/results/speed.md`` and
``speed.json``. ``--smoke`` runs every section with tiny counts (a check, not a result);
``--quick`` runs the inference sections only (latency, backends, optimiser, contention),
writing ``speed_quick.md``.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from _common import describe_machine, step_times

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.ema import EMA
from agents.common.inference import ChunkSampler, freeze_for_cpu, trace_sampler
from agents.common.observations import flatten_obs
from agents.common.threads import predict_threads_for, torch_threads
from agents.data import Demonstrations, WindowDataset
from agents.diffusion_agent import DiffusionBatchBuilder
from agents.flow.batches import FlowBatchBuilder
from agents.flow.conditions import ConditionDiscretizer
from agents.flow.coupling import make_coupling

HORIZON, N_OBS, N_ACT, OBS_DIM, ACT_DIM, IMAGE = 16, 2, 8, 5, 2, 96
LOWDIM_NETS = {
    "MLP": ("MlpPolicy", {}),
    "U-Net cpu": ("UnetPolicy", {"preset": "cpu"}),
    "U-Net dp": ("UnetPolicy", {"preset": "dp"}),
}
IMAGE_NET = ("CnnUnetPolicy", {"preset": "cpu", "obs_encoder_kwargs": {"crop_shape": (84, 84)}})
#: (method, solver, nfe); DP's "solver" is DDIM.
SAMPLERS = [
    ("COT", "euler", 1),
    ("COT", "midpoint", 2),
    ("COT", "midpoint", 4),
    ("DP", "ddim", 10),
    ("DP", "ddim", 100),
]
#: Issue 12's per-chunk targets (ms, batch 1, fast path) by (network, method, NFE).
TARGETS_MS = {
    ("MLP", "COT", 1): 1.0,
    ("MLP", "COT", 2): 1.0,
    ("U-Net cpu", "COT", 1): 3.0,
    ("U-Net cpu", "COT", 2): 5.0,
    ("U-Net dp", "COT", 2): 40.0,
}
PCA_FRAMES, PCA_LIMIT_BYTES = 25_000, 2 * 1024**3
HAVE_ORT = importlib.util.find_spec("onnxruntime") is not None
#: (row key, fast_predict, predict_backend) of each timed predict path.
PREDICT_PATHS = [("eager", False, "torchscript"), ("fast", True, "torchscript")] + (
    [("onnxruntime", True, "onnxruntime")] if HAVE_ORT else []
)


# ---------------------------------------------------------------------------- data
def lowdim_episodes(n_episodes: int, length: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Smooth random-walk episodes: states ``(length + 1, 5)``, actions ``(length, 2)``."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        actions = np.cumsum(rng.normal(0, 0.1, (length, ACT_DIM)), axis=0)
        states = np.cumsum(rng.normal(0, 0.1, (length + 1, OBS_DIM)), axis=0)
        episodes.append(
            {"observations": states.astype(np.float32), "actions": actions.astype(np.float32)}
        )
    return episodes


def image_episodes(n_episodes: int, length: int, seed: int = 0) -> list[dict[str, Any]]:
    """Episodes with a uint8 96x96 RGB camera and a 2-D agent position."""
    rng = np.random.default_rng(seed)
    episodes = lowdim_episodes(n_episodes, length, seed)
    for episode in episodes:
        pixels = rng.integers(0, 256, (length + 1, IMAGE, IMAGE, 3), dtype=np.uint8)
        episode["observations"] = {"image": pixels, "agent_pos": episode["observations"][:, :2]}
    return episodes


def chunk_spaces(images: bool) -> tuple[gym.Space, gym.spaces.Box]:
    """A chunk env's spaces: ``predict`` then maps an obs window to a whole chunk."""
    state = gym.spaces.Box(-np.inf, np.inf, (N_OBS, 2 if images else OBS_DIM), np.float32)
    obs: gym.Space = state
    if images:
        pixels = gym.spaces.Box(0, 255, (N_OBS, IMAGE, IMAGE, 3), np.uint8)
        obs = gym.spaces.Dict({"image": pixels, "agent_pos": state})
    return obs, gym.spaces.Box(-np.inf, np.inf, (HORIZON, ACT_DIM), np.float32)


def make_agent(method: str, policy: str, policy_kwargs: dict, **kwargs: Any) -> BaseAgent:
    """COT (``coupling`` in kwargs, default "cot") or DP agent of push-T's chunk shapes."""
    common = dict(
        horizon=HORIZON,
        n_obs_steps=N_OBS,
        n_action_steps=N_ACT,
        policy_kwargs=policy_kwargs,
        device="cpu",
        seed=0,
        verbose=0,
    )
    if method == "DP":
        return DiffusionAgent(policy, **common, **kwargs)
    return CotAgent(policy, **common, **kwargs)


# ---------------------------------------------------------------------------- measures
def call_times(fn: Any, calls: int, warmup: int = 2) -> list[float]:
    """Wall seconds of ``calls`` calls of ``fn()`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def predict_latency(agent: BaseAgent, window: Any, calls: int, warmup: int = 2) -> list[float]:
    """Wall seconds of ``calls`` batch-1 ``predict`` calls on one obs window (after warm-up)."""
    chunk, _ = agent.predict(window)
    assert chunk.shape == (HORIZON, ACT_DIM)
    return call_times(lambda: agent.predict(window), calls, warmup)


def exported_latency(agent: BaseAgent, window: Any, calls: int, folder: Path) -> list[float]:
    """Like `predict_latency`, calling the `agent.export` artifact on the numpy window."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        policy = torch.jit.load(str(agent.export(folder / "policy.pt")))
    noise = torch.randn((1, HORIZON, ACT_DIM))

    def call() -> np.ndarray:
        obs = {k: torch.as_tensor(v)[None] for k, v in flatten_obs(window).items()}
        with torch.inference_mode():
            return policy(obs, noise)[0].numpy()

    return call_times(call, calls)


def exported_onnx_latency(agent: BaseAgent, window: Any, calls: int, folder: Path) -> list[float]:
    """Like `exported_latency`, for the ``.onnx`` artifact in an ONNX Runtime session."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    path = agent.export(folder / "policy.onnx")
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    noise = np.random.default_rng(0).normal(size=(1, HORIZON, ACT_DIM)).astype(np.float32)

    def call() -> np.ndarray:
        feed = {f"obs.{k}": v[None] for k, v in flatten_obs(window).items()}
        return session.run(["chunks"], {**feed, "noise": noise})[0][0]

    return call_times(call, calls)


def summary(times: list[float]) -> dict[str, float]:
    return {
        "median_ms": 1e3 * float(np.median(times)),
        "p95_ms": 1e3 * float(np.percentile(times, 95)),
        "n": len(times),
    }


def latency_section(name: str, policy: str, kwargs: dict, dataset: list, calls: dict) -> list:
    images = policy == "CnnUnetPolicy"
    obs_space, act_space = chunk_spaces(images)
    window = obs_space.sample()
    if images:
        window["agent_pos"] = np.zeros_like(window["agent_pos"])
    else:
        window = np.zeros_like(window)
    rows = []
    for method in ("COT", "DP"):
        agent = make_agent(
            method,
            policy,
            kwargs,
            observation_space=obs_space,
            action_space=act_space,
            batch_size=8,
            **({"n_clusters": 8} if method == "COT" else {}),
        )
        agent.learn(dataset, 1, progress_bar=False)  # builds the network, fits normalisers
        for m, solver, nfe in SAMPLERS:
            if m != method:
                continue
            agent.nfe = nfe
            if method == "COT":
                agent.solver = solver
            n_calls = calls.get((name, method, nfe), calls["default"])
            row: dict[str, Any] = {"network": name, "method": method, "solver": solver, "nfe": nfe}
            for path, fast, backend in PREDICT_PATHS:
                agent.fast_predict, agent.predict_backend = fast, backend
                row[path] = summary(predict_latency(agent, window, n_calls))
                assert agent.last_nfe == nfe
            agent.predict_backend = "torchscript"
            # The artifacts are the fast paths' graphs: timed for the few-NFE rows only.
            if method == "COT":
                with tempfile.TemporaryDirectory() as folder:
                    row["exported"] = summary(
                        exported_latency(agent, window, n_calls, Path(folder))
                    )
                    if HAVE_ORT:
                        row["exported_onnx"] = summary(
                            exported_onnx_latency(agent, window, n_calls, Path(folder))
                        )
            rows.append(row)
            print(f"  latency {name:10s} {method} {solver:8s} NFE {nfe:3d}: {row}", flush=True)
    return rows


def backend_section(dataset: list, calls: int, compile_: bool) -> list:
    """The midpoint-2 sampler graph of the MLP and "cpu" U-Net under each backend."""
    obs_space, act_space = chunk_spaces(False)
    rows = []
    for name in ("MLP", "U-Net cpu"):
        policy, kwargs = LOWDIM_NETS[name]
        agent = make_agent(
            "COT",
            policy,
            kwargs,
            observation_space=obs_space,
            action_space=act_space,
            batch_size=8,
            n_clusters=8,
            solver="midpoint",
            nfe=2,
        )
        agent.learn(dataset, 1, progress_bar=False)
        obs = {"obs": torch.zeros((1, N_OBS, OBS_DIM))}
        noise = torch.randn((1, HORIZON, ACT_DIM))
        sampler = ChunkSampler(agent).eval()
        with torch.no_grad():
            reference = sampler(obs, noise)
        traced = trace_sampler(sampler, obs, noise)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            frozen = torch.jit.freeze(trace_sampler(ChunkSampler(agent), obs, noise))
        graphs: dict[str, Any] = {
            "eager module": sampler,
            "TorchScript trace (chosen)": traced,
            "trace + torch.jit.freeze": frozen,
            # What predict runs for image policies: oneDNN convolutions (freeze_for_cpu).
            "trace + freeze_for_cpu (image policies)": freeze_for_cpu(
                trace_sampler(ChunkSampler(agent), obs, noise)
            ),
        }
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                torch.jit.script(ChunkSampler(agent))
            script_note = "scripts"
        except Exception as error:  # what fails is the point of the row
            script_note = f"fails: {type(error).__name__}"
        if compile_:
            graphs["torch.compile (inductor)"] = torch.compile(ChunkSampler(agent), dynamic=False)
        if HAVE_ORT:
            from agents.common.onnx_runtime import OnnxSampler, onnx_bytes

            plain = onnx_bytes(ChunkSampler(agent), obs, noise, optimize=False)
            optimized = onnx_bytes(ChunkSampler(agent), obs, noise)
            # The sessions take and give numpy arrays: convert so every row sees tensors.
            for backend, model in [
                ("ONNX Runtime, the exporter's graph", plain),
                ("ONNX Runtime (predict_backend='onnxruntime')", optimized),
            ]:
                session = OnnxSampler(model, ["obs"], threads=1)
                graphs[backend] = lambda o, n, s=session: torch.from_numpy(
                    s({"obs": o["obs"].numpy()}, n.numpy())
                )
        for backend, graph in graphs.items():
            start = time.perf_counter()
            with torch.inference_mode():
                out = graph(obs, noise)
            first_s = time.perf_counter() - start
            with torch.inference_mode():
                stats = summary(call_times(lambda g=graph, o=obs, n=noise: g(o, n), calls))
            diff = float((out - reference).abs().max())
            rows.append(
                {
                    "network": name,
                    "backend": backend,
                    "first_call_s": first_s,
                    "max_abs_diff": diff,
                    **stats,
                }
            )
            print(f"  backend {name} {backend}: {rows[-1]}", flush=True)
        rows.append({"network": name, "backend": "TorchScript script", "note": script_note})
    return rows


def optimizer_section(steps: int) -> list:
    """AdamW step on random gradients (single-tensor / foreach / fused) and the EMA update."""
    from agents.nets.mlp import MlpNet
    from agents.nets.unet1d import ConditionalUnet1D

    nets = {
        "MLP": MlpNet(ACT_DIM, HORIZON, N_OBS * OBS_DIM),
        "U-Net cpu": ConditionalUnet1D.from_preset("cpu", ACT_DIM, N_OBS * OBS_DIM),
    }
    variants = {
        "single-tensor (CPU default)": {"foreach": False},
        "foreach": {"foreach": True},
        "fused (chosen)": {"fused": True},
    }
    rows = []
    for name, net in nets.items():
        for param in net.parameters():
            param.grad = torch.randn_like(param)
        times: dict[str, list[float]] = {}
        for _ in range(3):  # rounds alternate between variants, to share load drift
            for variant, kwargs in variants.items():
                optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4, **kwargs)
                times.setdefault(variant, []).extend(call_times(optimizer.step, steps))
        ema = EMA(net)
        averaged, live = list(ema.averaged.parameters()), list(net.parameters())

        def loop(averaged: list = averaged, live: list = live) -> None:
            with torch.no_grad():
                for avg, new in zip(averaged, live, strict=True):
                    avg.lerp_(new, 0.01)

        times["EMA: Python loop of lerp_"] = call_times(loop, steps)

        def fused(averaged: list = averaged, live: list = live) -> None:
            with torch.no_grad():
                torch._foreach_lerp_(averaged, live, 0.01)

        times["EMA: torch._foreach_lerp_ (chosen)"] = call_times(fused, steps)
        for variant, t in times.items():
            rows.append({"network": name, "update": variant, **summary(t)})
            print(f"  optimiser {name} {variant}: {rows[-1]}", flush=True)
    return rows


def hardware_section(repeats: int) -> dict[str, Any]:
    """This core's memory bandwidth and matmul rate, and each network's bytes and FLOPs.

    Bandwidth: a 256 MiB numpy copy (read + write counted); matmul: a 1024^3 float32
    ``torch.mm`` on one thread. FLOPs of one batch-1 forward from
    ``torch.utils.flop_counter`` (a multiply-add counts 2).
    """
    from torch.utils.flop_counter import FlopCounterMode

    from agents.nets.mlp import MlpNet
    from agents.nets.unet1d import ConditionalUnet1D

    src = np.ones(256 * 1024**2 // 4, np.float32)
    dst = np.empty_like(src)
    copy_s = float(np.median(call_times(lambda: np.copyto(dst, src), repeats)))
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    with torch_threads(1):
        mm_s = float(np.median(call_times(lambda: torch.mm(a, b), repeats)))
    out: dict[str, Any] = {
        "bandwidth_gb_s": 2 * src.nbytes / copy_s / 1e9,
        "matmul_gflop_s": 2 * 1024**3 / mm_s / 1e9,
        "networks": {},
    }
    nets = {
        "MLP": MlpNet(ACT_DIM, HORIZON, N_OBS * OBS_DIM),
        "U-Net cpu": ConditionalUnet1D.from_preset("cpu", ACT_DIM, N_OBS * OBS_DIM),
        "U-Net dp": ConditionalUnet1D.from_preset("dp", ACT_DIM, N_OBS * OBS_DIM),
    }
    for name, net in nets.items():
        inputs = (torch.zeros(1, HORIZON, ACT_DIM), torch.zeros(1), torch.zeros(1, N_OBS * OBS_DIM))
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            net(*inputs)
        out["networks"][name] = {
            "parameters": sum(p.numel() for p in net.parameters()),
            "weight_bytes": sum(p.numel() * p.element_size() for p in net.parameters()),
            "flops": counter.get_total_flops(),
        }
    print(f"  hardware {out}", flush=True)
    return out


CONTENTION_MODES = {
    "before: torch defaults": "all cores' threads for both, OpenMP's default wait policy",
    "after: library defaults": (
        "predict_threads='auto' (1 thread for this network), OMP_WAIT_POLICY=PASSIVE, learn warns"
    ),
    "after + torch.set_num_threads(1)": "what the oversubscription warning advises",
}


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
                    f"import {first}; import speed; "
                    f"speed.contention_child({mode!r}, {calls}, {steps})"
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


def training_section(
    name: str,
    policy: str,
    kwargs: dict,
    dataset: list,
    batch: int,
    warmup: int,
    measure: int,
    methods: tuple[str, ...] = ("COT", "DP"),
) -> list:
    rows = []
    for method in methods:
        agent = make_agent(method, policy, kwargs, batch_size=batch, num_workers=1)
        stats = summary(step_times(agent, dataset, warmup, measure))
        rows.append({"network": name, "method": method, "batch": batch, **stats})
        print(f"  train {name:10s} {method} batch {batch}: {stats}", flush=True)
    return rows


def coupling_overhead_section(dataset: list, rounds: int, warmup: int, measure: int) -> dict:
    """Median "cpu" U-Net step per (coupling, num_workers), runs alternating couplings."""
    policy, kwargs = LOWDIM_NETS["U-Net cpu"]
    times: dict[str, list[float]] = {}
    for _ in range(rounds):
        for workers in (1, 0):
            for coupling in ("independent", "cot"):
                agent = make_agent(
                    "COT", policy, kwargs, coupling=coupling, batch_size=256, num_workers=workers
                )
                key = f"{coupling}, num_workers={workers}"
                times.setdefault(key, []).extend(step_times(agent, dataset, warmup, measure))
    out = {key: summary(t) for key, t in times.items()}
    for key, stats in out.items():
        print(f"  coupling {key}: {stats}", flush=True)
    return out


def data_section(dataset: list, images: list, builds: int) -> list:
    """Samples/s of the batch builders, in the calling process."""
    demos = Demonstrations.from_dataset(dataset)
    windows = WindowDataset(demos, HORIZON, N_OBS, N_ACT)
    conditions = ConditionDiscretizer(64).fit_predict(windows.lowdim_condition_features())
    image_windows = WindowDataset(Demonstrations.from_dataset(images), HORIZON, N_OBS, N_ACT)
    builders = {
        "FlowBatchBuilder, cot coupling (batch 256)": (
            FlowBatchBuilder(windows, make_coupling("cot"), conditions, 256),
            256,
        ),
        "FlowBatchBuilder, independent (batch 256)": (
            FlowBatchBuilder(windows, make_coupling("independent"), None, 256),
            256,
        ),
        "DiffusionBatchBuilder (batch 256)": (DiffusionBatchBuilder(windows, 100, 256), 256),
        "FlowBatchBuilder, images 96x96, independent (batch 64)": (
            FlowBatchBuilder(image_windows, make_coupling("independent"), None, 64),
            64,
        ),
    }
    rows = []
    for name, (build, batch) in builders.items():
        build(np.random.default_rng(0))
        start = time.perf_counter()
        for b in range(builds):
            build(np.random.default_rng([1, b]))
        seconds = (time.perf_counter() - start) / builds
        rows.append({"builder": name, "batch_ms": 1e3 * seconds, "samples_per_s": batch / seconds})
        print(f"  data {name}: {rows[-1]}", flush=True)
    return rows


def peak_rss_bytes() -> int:
    """This process's peak resident set size (``VmHWM``).

    Not ``getrusage``'s ``ru_maxrss``: Linux keeps that across ``exec``, so a subprocess
    would report its parent's peak.
    """
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def pca_child(n_frames: int) -> None:
    """Encode ``n_frames`` synthetic 96x96x3 frames as `CotAgent` does; print JSON stats.

    ``CotAgent.condition_features``: fit the image PCA on a frame subsample, then encode every
    frame in blocks, as the first `learn` on an image dataset does (before K-means).
    """
    rng = np.random.default_rng(0)
    images = np.empty((n_frames, IMAGE, IMAGE, 3), np.uint8)
    for lo in range(0, n_frames, 1000):  # filled in blocks: no full-size int64 temporary
        images[lo : lo + 1000] = rng.integers(0, 256, images[lo : lo + 1000].shape, np.uint8)
    length = 100
    demos = Demonstrations(  # built directly: from_dataset would concatenate a second copy
        observations={"image": images},
        actions=rng.normal(size=(n_frames, ACT_DIM)).astype(np.float32),
        episode_ends=np.arange(length, n_frames + 1, length),
    )
    windows = WindowDataset(demos, HORIZON, N_OBS, N_ACT)
    agent = make_agent("COT", *IMAGE_NET, pca_components=50)
    rss_before = peak_rss_bytes()
    tracemalloc.start()
    start = time.perf_counter()
    features = agent.condition_features(windows)
    total = time.perf_counter() - start
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    stats = {
        "frames": n_frames,
        "dataset_bytes": images.nbytes,
        "fit_frames": min(n_frames, agent.image_pca.max_fit_frames),
        "components": agent.image_pca.n_components,
        "feature_dim": features.shape[1],
        "fit_s": agent.image_pca.fit_seconds,
        "fit_and_encode_s": total,
        "rss_before_fit_bytes": rss_before,
        "peak_rss_bytes": peak_rss_bytes(),
        "traced_peak_bytes": traced_peak,
    }
    print(json.dumps(stats))


def pca_section(n_frames: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, __file__, "--pca-child", str(n_frames)],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"  pca: {stats}", flush=True)
    return stats


# ---------------------------------------------------------------------------- report
def machine() -> dict[str, Any]:
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "description": describe_machine(),
        "nproc": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_start": os.getloadavg()[0],
    }


def best_path(row: dict) -> str:
    """The fastest of the row's fast paths (TorchScript, ONNX Runtime) by median."""
    paths = [p for p in ("fast", "onnxruntime") if p in row]
    return min(paths, key=lambda p: row[p]["median_ms"])


def ratios(results: dict) -> dict[str, Any]:
    rows = {(r["network"], r["method"], r["nfe"]): r for r in results["latency"]}
    lat = {key: r["fast"]["median_ms"] for key, r in rows.items()}
    out: dict[str, Any] = {
        "dp100_over_cot2": {
            net: lat[(net, "DP", 100)] / lat[(net, "COT", 2)]
            for net, _, _ in lat
            if (net, "COT", 2) in lat
        },
        "eager_over_fast": {
            f"{r['network']}, {r['method']} {r['solver']} {r['nfe']}": r["eager"]["median_ms"]
            / r["fast"]["median_ms"]
            for r in results["latency"]
        },
        "best_over_target": {
            f"{net}, COT NFE {nfe}": {
                "path": (path := best_path(rows[(net, method, nfe)])),
                "ratio": rows[(net, method, nfe)][path]["median_ms"] / target,
            }
            for (net, method, nfe), target in TARGETS_MS.items()
            if (net, method, nfe) in rows
        },
    }
    speedup = min(out["dp100_over_cot2"][net] for net in LOWDIM_NETS)
    out["checks"] = {
        "COT NFE 2 >= 10x faster per chunk than DP NFE 100 (MLP, U-Net cpu and dp)": speedup >= 10,
        "fast path faster than eager on every row": min(out["eager_over_fast"].values()) > 1,
    }
    if HAVE_ORT:
        out["fast_over_onnxruntime"] = {
            f"{r['network']}, {r['method']} {r['solver']} {r['nfe']}": r["fast"]["median_ms"]
            / r["onnxruntime"]["median_ms"]
            for r in results["latency"]
        }
        out["checks"]["ONNX Runtime faster than TorchScript on every U-Net row"] = (
            min(v for k, v in out["fast_over_onnxruntime"].items() if "U-Net" in k) > 1
        )
    out["checks"]["every issue-12 target met on the best fast path"] = all(
        v["ratio"] <= 1 for v in out["best_over_target"].values()
    )
    if "training" in results:
        train = {(r["network"], r["method"]): r["median_ms"] for r in results["training"]}
        coupling = {k: v["median_ms"] for k, v in results["coupling_overhead"].items()}
        cot_builder = results["data"][0]["samples_per_s"]
        out["coupling_overhead"] = {
            f"num_workers={w}": coupling[f"cot, num_workers={w}"]
            / coupling[f"independent, num_workers={w}"]
            - 1
            for w in (1, 0)
        }
        # Both at batch 256: samples/s of the builder over samples/s of the step.
        out["data_over_step"] = {
            net: cot_builder * train[(net, "COT")] / 1e3 / 256 for net in LOWDIM_NETS
        }
        out["checks"].update(
            {
                "COT coupling adds < 10% to the cpu U-Net step (num_workers=1)": (
                    out["coupling_overhead"]["num_workers=1"] < 0.10
                ),
                "data pipeline >= 10x the training step's samples/s (default dp U-Net)": (
                    out["data_over_step"]["U-Net dp"] >= 10
                ),
                "image PCA fit peak RSS < 2 GB": (
                    results["pca"]["peak_rss_bytes"] < PCA_LIMIT_BYTES
                ),
            }
        )
    return out


def _ms(stats: dict | None) -> str:
    return "" if stats is None else f"{stats['median_ms']:.2f} / {stats['p95_ms']:.2f}"


def markdown(results: dict) -> str:
    m, r, cfg = results["machine"], results["ratios"], results["config"]
    # The benchmark's own process keeps about one core busy: load beyond that is others'.
    # The contention section's busy loops load the machine for a minute after it; with
    # --quick it is the last section, so the reading before it is the end's.
    end = m["load_average_end"]
    if cfg["quick"] and "load_average_before_contention" in m:
        end = m["load_average_before_contention"]
    shared = m["load_average_start"] > 1.5 or end > 1.5
    mode = " **(--smoke: tiny counts, not a result)**" if cfg["smoke"] else ""
    mode += " (--quick: inference sections only)" if cfg["quick"] else ""
    lines = [
        "# Speed: COT Policy vs Diffusion Policy on CPU",
        "",
        f"Machine: {m['description']}; {m['date_utc']}. "
        f"1-min load average {m['load_average_start']:.1f} at the start, "
        f"{end:.1f} at the end"
        + (" of the sections before the contention one" if end != m["load_average_end"] else "")
        + (
            ": **the machine was shared with other jobs during the run**, so absolute times "
            "are inflated and noisy; read the ratios between rows of this run."
            if shared
            else "."
        ),
        "",
        "Synthetic data with push-T's shapes: chunks of 16 x 2-D actions, obs windows of 2 "
        "frames (a 5-D state, or a 96x96 RGB camera + 2-D agent position); 8 actions "
        "executed per chunk. Generated by `python benchmarks/speed.py`"
        + mode
        + f"; wall time {results['wall_s'] / 60:.1f} min. The process runs "
        f"{m['torch_threads']} torch thread(s) (`--threads`); `predict` runs with the "
        'library default `predict_threads="auto"` (`agents.common.threads`: one torch '
        "thread; ONNX Runtime every core from 20M parameters, its threads not spinning).",
        "",
        "## Checks",
        "",
        *[f"- [{'x' if ok else ' '}] {name}" for name, ok in r["checks"].items()],
        "",
        "## Issue 12's targets (best fast path, median per chunk, batch 1)",
        "",
        "| row | target ms | path | measured / target |",
        "|---|---:|---|---:|",
        *[
            f"| {net}, {method} NFE {nfe} | {target:.0f} | {PATH_NAMES[best['path']]} | "
            f"{best['ratio']:.2f} |"
            for (net, method, nfe), target in TARGETS_MS.items()
            if (best := r["best_over_target"].get(f"{net}, COT NFE {nfe}")) is not None
        ],
        "",
        "## Predict latency per chunk (batch 1, warm, CPU)",
        "",
        "Public `agent.predict` on one obs window (validation, normalisation, encoder, sampler, "
        "unnormalisation) on the eager path (`agent.fast_predict = False`), the default fast "
        "path (the fixed-NFE sampler traced to one TorchScript graph, "
        "`agents.common.inference`) and the ONNX Runtime fast path "
        '(`agent.predict_backend = "onnxruntime"`, `agents.common.onnx_runtime`), and the '
        "`agent.export` artifacts called on the same window (numpy to tensors included): "
        "`policy.pt` under torch, `policy.onnx` in an ONNX Runtime session (one thread). "
        "Cells: median / p95 ms per chunk. Per env step = the best fast path's median / 8 "
        "executed actions.",
        "",
        "| network | method | sampler | NFE | eager | fast (TorchScript) | fast (ONNX Runtime) "
        "| exported .pt | exported .onnx | eager / best | per env step ms | calls |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in results["latency"]:
        best = row[best_path(row)]["median_ms"]
        lines.append(
            f"| {row['network']} | {row['method']} | {row['solver']} | {row['nfe']} | "
            f"{_ms(row['eager'])} | {_ms(row['fast'])} | {_ms(row.get('onnxruntime'))} | "
            f"{_ms(row.get('exported'))} | {_ms(row.get('exported_onnx'))} | "
            f"{row['eager']['median_ms'] / best:.2f}x | {best / N_ACT:.3f} | {row['fast']['n']} |"
        )
    lines += [
        "",
        "DP NFE 100 / COT NFE 2 per chunk (TorchScript fast path, median): "
        + ", ".join(f"{net} **{x:.0f}x**" for net, x in r["dp100_over_cot2"].items())
        + ". With images the ResNet-18 encoder runs once per chunk whatever the NFE, which "
        "bounds the ratio.",
        "",
        *hardware_markdown(results),
        "## Sampler graph backends (midpoint NFE 2, batch 1)",
        "",
        "The `ChunkSampler` module (normalise, encode, 2 network calls, unnormalise) called "
        "directly under `torch.inference_mode`. First call: tracing / compilation included "
        "for `torch.compile` (the trace itself is done before). Max |diff| against the eager "
        "module. The plain trace is what `predict` and `export` use: exact, built in under a "
        "second, sharing the live weights (so learning and `load_state_dict` reach it "
        "without a rebuild) and running on plain torch. `freeze` copies the weights into the "
        "graph (a rebuild after every weight change); `freeze_for_cpu` (freeze, then "
        "`torch.jit.optimize_for_inference`: oneDNN convolutions) is what `predict` runs for "
        "image policies on the CPU, where the ResNet-18 encoder gains from it (the images rows "
        "of the latency table); on these 1-D networks it is its own row; "
        "`torch.compile` needs a C++ toolchain "
        "and its first call is the build; `torch.jit.script` does not compile these "
        "networks as written. ONNX Runtime runs the same graph exported to ONNX (the "
        "optional `onnx` extra), after `agents.common.onnx_graph.optimize_for_cpu` "
        "rewrites its 1-D convolutions as 1 x k 2-D ones (ONNX Runtime's blocked kernels) "
        "and Mish's Softplus as one Exp; the exporter's graph unrewritten is its own row. "
        "Its session holds a copy of the weights, so `predict` rebuilds it after every "
        "weight change.",
        "",
        "| network | backend | median ms | p95 ms | first call s | max abs diff |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for row in results["backends"]:
        if "note" in row:
            lines.append(f"| {row['network']} | {row['backend']} | {row['note']} | | | |")
        else:
            lines.append(
                f"| {row['network']} | {row['backend']} | {row['median_ms']:.3f} | "
                f"{row['p95_ms']:.3f} | {row['first_call_s']:.2f} | {row['max_abs_diff']:.1e} |"
            )
    lines += [
        "",
        "## Optimiser step and EMA update (one update on random gradients)",
        "",
        "`agents` builds AdamW with `fused=True` (CPU and CUDA) and updates the EMA with one "
        "`torch._foreach_lerp_`; the loss is read once per log interval, not every step "
        "(no per-step device sync on CUDA). Seeded CPU training stays bit-reproducible "
        "(`tests/agents/test_reproducibility.py`).",
        "",
        "| network | update | median ms | p95 ms | calls |",
        "|---|---|---:|---:|---:|",
        *[
            f"| {row['network']} | {row['update']} | {row['median_ms']:.3f} | "
            f"{row['p95_ms']:.3f} | {row['n']} |"
            for row in results["optimizer"]
        ],
        "",
        "## Contention defaults, before / after",
        "",
        'Each mode in a fresh process: batch-1 `predict` of the "cpu" U-Net at midpoint NFE '
        "2, and the MLP's training step (batch 256, batches built in-process), with no extra "
        "load and with one busy-loop process per core started by the benchmark (the machine's "
        "own load comes on top). Modes: "
        + "; ".join(f"**{k}**: {v}" for k, v in CONTENTION_MODES.items())
        + ". Cells: median / p95 ms.",
        "",
        "| busy loops | mode | torch threads | predict ms / chunk | train ms / step |",
        "|---:|---|---:|---:|---:|",
        *[
            f"| {row['busy_loops']} | {row['mode']} | {row['torch_threads']} | "
            f"{_ms(row['predict'])} | {_ms(row['train'])} |"
            for row in results["contention"]
        ],
        "",
    ]
    if "threads" in results:
        lines += threads_markdown(results["threads"])
    if "training" in results:
        lines += training_markdown(results)
    return "\n".join(lines)


def threads_markdown(rows: list[dict]) -> list[str]:
    """The predict-threads table: idle and busy cells side by side per configuration."""
    cells: dict[tuple, dict[int, dict]] = {}
    for row in rows:
        key = (row["network"], row["backend"], row["threads"], row["spinning"], row["auto"])
        cells.setdefault(key, {})[row["busy_loops"]] = row
    busy = max((row["busy_loops"] for row in rows), default=0)
    lines = [
        "## Predict threads per network",
        "",
        "Batch-1 `predict` at midpoint NFE 2 (the process's torch threads raised to the core "
        "count for this section, so `predict_threads` is what limits them), on the idle "
        f"machine and beside {busy} busy-loop processes (one per core). *auto*: the count "
        '`predict_threads="auto"` picks for that network. ONNX Runtime rows are the '
        "library's session (spin-waiting off when it has several threads) unless marked "
        "*spinning* (ONNX Runtime's default, timed on the session directly). Cells: median / "
        "p95 ms per chunk.",
        "",
        f"| network | backend | threads | idle | {busy} busy loops |",
        "|---|---|---:|---:|---:|",
    ]
    for (network, backend, threads, spinning, auto), by_busy in cells.items():
        name = {"torchscript": "TorchScript", "onnxruntime": "ONNX Runtime"}[backend]
        name += ", spinning" if spinning else ""
        mark = " (auto)" if auto else ""
        idle, loaded = by_busy.get(0), by_busy.get(busy)
        lines.append(
            f"| {network} | {name} | {threads}{mark} | {_ms(idle)} | "
            f"{_ms(loaded) if busy else '-'} |"
        )
    return [*lines, ""]


PATH_NAMES = {"fast": "TorchScript", "onnxruntime": "ONNX Runtime"}


def hardware_markdown(results: dict) -> list[str]:
    """How far the best batch-1 forward is from this core's compute and memory floors."""
    hw = results["hardware"]
    euler1 = {
        r["network"]: r[best_path(r)]["median_ms"]
        for r in results["latency"]
        if (r["method"], r["nfe"]) == ("COT", 1)
    }
    lines = [
        "## How close to the hardware (one core, batch 1)",
        "",
        f"This core: {hw['bandwidth_gb_s']:.1f} GB/s memory bandwidth (a 256 MiB numpy copy, "
        f"read + write) and {hw['matmul_gflop_s']:.0f} GFLOP/s float32 matmul (1024^3 "
        "`torch.mm`, one thread). A batch-1 forward must at least do its FLOPs at that rate "
        "(compute floor) and, when its weights exceed the last-level cache, read every "
        "weight from memory once (memory floor). The measured column is the whole Euler-1 "
        "chunk on the best fast path (one forward plus normalisation, encoder and "
        "unnormalisation).",
        "",
        "| network | parameters | weights MB | MFLOP / forward | compute floor ms "
        "| memory floor ms | measured Euler-1 chunk ms | measured / max floor |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, net in hw["networks"].items():
        compute_ms = net["flops"] / (hw["matmul_gflop_s"] * 1e9) * 1e3
        memory_ms = net["weight_bytes"] / (hw["bandwidth_gb_s"] * 1e9) * 1e3
        measured = euler1.get(name)
        ratio = "" if measured is None else f"{measured / max(compute_ms, memory_ms):.1f}x"
        lines.append(
            f"| {name} | {net['parameters']:,} | {net['weight_bytes'] / 1e6:.1f} | "
            f"{net['flops'] / 1e6:.1f} | {compute_ms:.3f} | {memory_ms:.3f} | "
            f"{'' if measured is None else f'{measured:.3f}'} | {ratio} |"
        )
    return [*lines, ""]


def training_markdown(results: dict) -> list[str]:
    """The training, coupling, data and PCA sections of the report."""
    r, cfg = results["ratios"], results["config"]
    lines = [
        "## Training step (median wall time between consecutive `learn` steps)",
        "",
        "Batches built in one DataLoader worker (`num_workers=1`); EMA on. Images: "
        '`CnnUnetPolicy` with the **"cpu" U-Net preset** (down_dims 64/128/256) and one '
        "ResNet-18 (GroupNorm) on 84x84 crops; DP's image network (`dp-image`) does not "
        "train in useful time on this CPU.",
        "",
        "| network | method | batch | median ms / step | p95 ms | steps | samples/s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in results["training"]:
        lines.append(
            f"| {row['network']} | {row['method']} | {row['batch']} | {row['median_ms']:.1f} | "
            f"{row['p95_ms']:.1f} | {row['n']} | {row['batch'] / row['median_ms'] * 1e3:.0f} |"
        )
    lines += [
        "",
        '## COT coupling overhead on the "cpu" U-Net step (batch 256)',
        "",
        f"Runs alternate between couplings ({cfg['coupling_rounds']} rounds), so load drift "
        "hits both alike.",
        "",
        "| coupling | median ms / step | p95 ms | steps |",
        "|---|---:|---:|---:|",
    ]
    for key, stats in results["coupling_overhead"].items():
        lines.append(f"| {key} | {stats['median_ms']:.1f} | {stats['p95_ms']:.1f} | {stats['n']} |")
    lines += [
        "",
        "COT vs independent: "
        + ", ".join(f"{k} **{v:+.1%}**" for k, v in r["coupling_overhead"].items())
        + " (in a worker the assignment overlaps the optimiser step).",
        "",
        "## Data pipeline (one process)",
        "",
        "| builder | ms / batch | samples/s |",
        "|---|---:|---:|",
    ]
    for row in results["data"]:
        lines.append(f"| {row['builder']} | {row['batch_ms']:.2f} | {row['samples_per_s']:,.0f} |")
    lines += [
        "",
        "COT builder samples/s over the COT training step's samples/s (batch 256): "
        + ", ".join(f"{net} **{x:.1f}x**" for net, x in r["data_over_step"].items())
        + ".",
        "",
        "## Image PCA of the COT conditions (synthetic 96x96x3 uint8 frames)",
        "",
    ]
    pca = results["pca"]
    gib = 1024**3
    lines += [
        "| frames | dataset (uint8) | frames in fit | components | fit s | fit + encode all s |"
        " RSS before | peak RSS | traced peak |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {pca['frames']:,} | {pca['dataset_bytes'] / gib:.2f} GiB | {pca['fit_frames']:,} | "
        f"{pca['components']} | {pca['fit_s']:.1f} | {pca['fit_and_encode_s']:.1f} | "
        f"{pca['rss_before_fit_bytes'] / gib:.2f} GiB | {pca['peak_rss_bytes'] / gib:.2f} GiB | "
        f"{pca['traced_peak_bytes'] / gib:.2f} GiB |",
        "",
        "`CotAgent.condition_features` (randomised-SVD PCA on a frame subsample, then every "
        "frame encoded in blocks of 1024), in a fresh subprocess with one BLAS thread. Peak "
        "RSS (`VmHWM`) is the whole process: Python, torch, the uint8 dataset itself; the "
        "traced peak is what the encoding allocated through numpy (tracemalloc).",
        "",
    ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--smoke", action="store_true", help="tiny counts: a check, not a result")
    parser.add_argument("--quick", action="store_true", help="the inference sections only")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    parser.add_argument("--calls", type=int, default=50, help="predict calls per latency row")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the trainer")
    parser.add_argument("--pca-child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.pca_child is not None:
        pca_child(args.pca_child)
        return
    torch.set_num_threads(args.threads)
    smoke, quick = args.smoke, args.quick
    config = {
        "smoke": smoke,
        "quick": quick,
        "calls": 5 if smoke else args.calls,
        "compile": not (smoke or quick or args.no_compile),
        "optimizer_steps": 3 if smoke else 20,
        "contention_calls": 5 if smoke else 30,
        "contention_steps": 2 if smoke else 10,
        "train_warmup": 1 if smoke else 3,
        "train_measure": 2 if smoke else 10,
        "slow_train_measure": 1 if smoke else 3,
        "coupling_rounds": 1 if smoke else 2,
        "coupling_measure": 2 if smoke else 8,
        "builds": 3 if smoke else 30,
        "pca_frames": 2_000 if smoke else PCA_FRAMES,
    }
    start = time.perf_counter()
    results: dict[str, Any] = {"machine": machine(), "config": config}
    lowdim = lowdim_episodes(n_episodes=20 if smoke else 100, length=200)
    images = image_episodes(n_episodes=4 if smoke else 8, length=60)

    print("latency", flush=True)
    # DP NFE 100 on the big networks takes 0.5-7 s per chunk here: fewer calls.
    calls = {
        "default": config["calls"],
        ("U-Net dp", "DP", 10): max(5, config["calls"] * 2 // 5),
        ("U-Net dp", "DP", 100): max(5, config["calls"] // 10),
        ("images, U-Net cpu", "DP", 100): max(5, config["calls"] // 5),
    }
    results["latency"] = [
        row
        for name, (policy, kwargs) in LOWDIM_NETS.items()
        for row in latency_section(name, policy, kwargs, lowdim, calls)
    ]
    results["latency"] += latency_section("images, U-Net cpu", *IMAGE_NET, images, calls)
    print("hardware", flush=True)
    results["hardware"] = hardware_section(3 if smoke else 10)
    print("backends", flush=True)
    results["backends"] = backend_section(lowdim, config["calls"], config["compile"])
    print("optimiser", flush=True)
    results["optimizer"] = optimizer_section(config["optimizer_steps"])
    print("threads", flush=True)
    results["machine"]["load_average_before_contention"] = os.getloadavg()[0]
    results["threads"] = threads_section(config["contention_calls"])
    print("contention", flush=True)
    results["contention"] = contention_section(
        config["contention_calls"], config["contention_steps"]
    )

    if not quick:
        print("training", flush=True)
        results["training"] = []
        for name, (policy, kwargs) in LOWDIM_NETS.items():
            if name == "U-Net dp":  # seconds per step here: fewer steps, and COT only (DP's
                # step is the same network's forward and backward)
                results["training"] += training_section(
                    name, policy, kwargs, lowdim, 256, 1, config["slow_train_measure"], ("COT",)
                )
            else:
                results["training"] += training_section(
                    name,
                    policy,
                    kwargs,
                    lowdim,
                    256,
                    config["train_warmup"],
                    config["train_measure"],
                )
        results["training"] += training_section(
            "images, U-Net cpu", *IMAGE_NET, images, 64, 1, config["slow_train_measure"], ("COT",)
        )
        print("coupling overhead", flush=True)
        results["coupling_overhead"] = coupling_overhead_section(
            lowdim, config["coupling_rounds"], config["train_warmup"], config["coupling_measure"]
        )
        print("data", flush=True)
        results["data"] = data_section(lowdim, images, config["builds"])
        print("pca", flush=True)
        results["pca"] = pca_section(config["pca_frames"])

    results["machine"]["load_average_end"] = os.getloadavg()[0]
    results["wall_s"] = time.perf_counter() - start
    results["ratios"] = ratios(results)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "speed_smoke" if smoke else "speed_quick" if quick else "speed"
    (args.out / f"{name}.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out / f"{name}.md").write_text(markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()
