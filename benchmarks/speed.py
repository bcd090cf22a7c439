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

This file holds the inference sections (1) but the thread settings ones, which are
`_speed_threads.py`; the training side (2-5) is `_speed_training.py`, the shapes, networks and
timers they share `_speed_setup.py`, the report `_speed_report.py`.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import describe_machine, write_atomic
from _speed_report import markdown, ratios
from _speed_setup import (
    ACT_DIM,
    HAVE_ORT,
    HORIZON,
    IMAGE_NET,
    LOWDIM_NETS,
    N_OBS,
    OBS_DIM,
    PCA_FRAMES,
    call_times,
    chunk_spaces,
    image_episodes,
    lowdim_episodes,
    make_agent,
    predict_latency,
    summary,
)
from _speed_threads import contention_section, threads_section
from _speed_training import (
    coupling_overhead_section,
    data_section,
    pca_child,
    pca_section,
    training_section,
)

from agents.common.base_agent import BaseAgent
from agents.common.ema import EMA
from agents.common.inference import ChunkSampler, freeze_for_cpu, trace_sampler
from agents.common.observations import flatten_obs
from agents.common.threads import torch_threads

#: (method, solver, nfe); DP's "solver" is DDIM.
SAMPLERS = [
    ("COT", "euler", 1),
    ("COT", "midpoint", 2),
    ("COT", "midpoint", 4),
    ("DP", "ddim", 10),
    ("DP", "ddim", 100),
]
#: (row key, fast_predict, predict_backend) of each timed predict path.
PREDICT_PATHS = [
    ("default", True, "auto"),
    ("eager", False, "torchscript"),
    ("fast", True, "torchscript"),
] + ([("onnxruntime", True, "onnxruntime")] if HAVE_ORT else [])


# ---------------------------------------------------------------------------- measures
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
            row["default_backend"] = "auto: " + _resolved(agent)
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


def _resolved(agent: BaseAgent) -> str:
    agent.predict_backend = "auto"
    return agent.resolved_predict_backend


def defaults_section(latency: list, hardware: dict, repeats: int) -> dict[str, Any]:
    """The default path against two references timed in this process (issue 26's targets).

    - U-Net cpu, COT midpoint NFE 2, batch 1, one thread: the default ``predict`` of one chunk
      against a square float32 ``torch.mm`` of the same FLOPs (two forwards), one thread.
    - U-Net dp (Diffusion Policy's 63.5M network): the default path's time per network call
      (the COT midpoint-2 chunk / 2) against one eager batch-1 forward of the same network with
      two torch threads, which is what an eager PyTorch implementation of Diffusion Policy
      (LeRobot's, say) runs per denoising step; LeRobot itself is not installed here (it pins
      an older torch), so this is the same computation, not its code.
    """
    from agents.nets.unet1d import ConditionalUnet1D

    rows = {(r["network"], r["method"], r["nfe"]): r for r in latency}
    chunk_flops = 2 * hardware["networks"]["U-Net cpu"]["flops"]
    n = round((chunk_flops / 2) ** (1 / 3))
    a, b = torch.randn(n, n), torch.randn(n, n)
    with torch_threads(1):
        mm_ms = 1e3 * float(np.median(call_times(lambda: torch.mm(a, b), repeats * 20)))
    net = ConditionalUnet1D.from_preset("dp", ACT_DIM, N_OBS * OBS_DIM).eval()
    inputs = (torch.zeros(1, HORIZON, ACT_DIM), torch.zeros(1), torch.zeros(1, N_OBS * OBS_DIM))
    with torch_threads(2), torch.no_grad():
        forward_ms = 1e3 * float(np.median(call_times(lambda: net(*inputs), repeats)))
    out = {
        "matmul_n": n,
        "matmul_ms": mm_ms,
        "unet_cpu_cot2_default_ms": rows[("U-Net cpu", "COT", 2)]["default"]["median_ms"],
        "dp_eager_forward_2_threads_ms": forward_ms,
        "dp_default_per_call_ms": rows[("U-Net dp", "COT", 2)]["default"]["median_ms"] / 2,
    }
    print(f"  defaults {out}", flush=True)
    return out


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


# ---------------------------------------------------------------------------- run
def machine() -> dict[str, Any]:
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "description": describe_machine(),
        "nproc": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_start": os.getloadavg()[0],
    }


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
    results["defaults"] = defaults_section(
        results["latency"], results["hardware"], 3 if smoke else 10
    )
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
    name = "speed_smoke" if smoke else "speed_quick" if quick else "speed"
    write_atomic(args.out / f"{name}.json", json.dumps(results, indent=2) + "\n")
    write_atomic(args.out / f"{name}.md", markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()
