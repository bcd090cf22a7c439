"""What serving a policy across processes costs: transports, and the server's added time.

1. Transport round trip on localhost of one push-T pixel chunk request, its frame built by
   `cot_gym.serving.encoding` (an observation window of 2 x 96x96x3 uint8 images and 2 x 2
   float agent positions, 55 kB) answered by a fixed reply frame (a 16 x 2 float32 chunk),
   the server in another process doing nothing else: websockets (the ``websockets`` sync
   client and server, as `cot_gym.serving` uses them, no compression), ZeroMQ (REQ / REP,
   ``pyzmq``) and gRPC (a unary call of raw bytes, ``grpcio``). A transport whose package
   is not installed is skipped and the table says so.
2. The server's added time per chunk: a push-T pixel agent (the CPU pixel recipe's network,
   `cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE`: CnnUnetPolicy "small" with the small CNN; COT
   at midpoint NFE 2; random weights after one training step on random frames: latency
   does not depend on training) served by ``cot-gym serve`` in a subprocess, against the
   same saved agent in this process. Blocks of calls alternate (in-process, then through
   the server) so load drift hits both alike; the overhead is the median over blocks of the
   difference of the two blocks' medians.
   Target (issue 33): at most 1 ms.

Medians over ``--calls`` calls after ``--warmup``; the load average (``os.getloadavg``) is
stated before and after, since the host may be shared. Torch runs one thread here and in
the server (``OMP_NUM_THREADS=1``). Writes ``docs/results/serving.md`` and ``serving.json``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import REPO, describe_machine, kept_notes, write_atomic, write_json

from cot_gym.serving import PolicyClient
from cot_gym.serving.encoding import encode
from cot_gym.serving.protocol import window_arrays
from cot_gym.train import TrainSettings, load_agent, make_agent

HORIZON, N_OBS, IMAGE = 16, 2, 96
#: Seconds the `cot-gym serve` subprocess may take to print its URL.
STARTUP_S = 180.0
NOTES_MARKER = "<!-- notes: kept when the benchmark rewrites this file -->"


def pixel_window(seed: int = 0) -> dict[str, np.ndarray]:
    """One push-T pixel observation window, as the env gives it (float64 positions)."""
    rng = np.random.default_rng(seed)
    return {
        "pixels": rng.integers(0, 256, (N_OBS, IMAGE, IMAGE, 3), np.uint8),
        "agent_pos": rng.uniform(0, 512, (N_OBS, 2)),
    }


def request_frame() -> bytes:
    header = {"op": "predict_chunks", "id": 0, "deterministic": True}
    return encode(header, window_arrays(pixel_window()))


def reply_frame() -> bytes:
    return encode({"op": "chunks", "id": 0}, {"chunks": np.zeros((HORIZON, 2), np.float32)})


def timed(call: Callable[[], Any], calls: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        call()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return times


def stats_us(times: list[float]) -> dict[str, float]:
    return {"median_us": 1e6 * float(np.median(times)),
            "p95_us": 1e6 * float(np.percentile(times, 95)), "n": len(times)}  # fmt: skip


# ------------------------------------------------------------------------ echo servers


def _echo_websockets(ports: Any, stop: Any) -> None:
    from websockets.sync.server import serve

    reply = reply_frame()

    def handler(connection: Any) -> None:
        for _ in connection:
            connection.send(reply)

    with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        ports.put(server.socket.getsockname()[1])
        stop.wait(600)
        server.shutdown()


def _echo_zeromq(ports: Any, stop: Any) -> None:
    import zmq

    reply = reply_frame()
    context = zmq.Context()
    socket = context.socket(zmq.REP)
    ports.put(socket.bind_to_random_port("tcp://127.0.0.1"))
    while not stop.is_set():
        if socket.poll(100):
            socket.recv(copy=False)
            socket.send(reply)
    socket.close(0)
    context.term()


def _echo_grpc(ports: Any, stop: Any) -> None:
    from concurrent import futures

    import grpc

    reply = reply_frame()
    method = grpc.unary_unary_rpc_method_handler(lambda request, context: reply)
    handler = grpc.method_handlers_generic_handler("bench", {"echo": method})
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    server.add_generic_rpc_handlers((handler,))
    ports.put(server.add_insecure_port("127.0.0.1:0"))
    server.start()
    stop.wait(600)
    server.stop(0)


def _websockets_caller(port: int) -> tuple[Callable[[], Any], Callable[[], None]]:
    from contextlib import ExitStack

    from websockets.sync.client import connect

    stack = ExitStack()
    connection = stack.enter_context(connect(f"ws://127.0.0.1:{port}", compression=None,
                                             max_size=None, proxy=None))  # fmt: skip
    frame = request_frame()

    def call() -> bytes:
        connection.send(frame)
        return connection.recv(timeout=5)

    return call, stack.close


def _zeromq_caller(port: int) -> tuple[Callable[[], Any], Callable[[], None]]:
    import zmq

    context = zmq.Context()
    socket = context.socket(zmq.REQ)
    socket.connect(f"tcp://127.0.0.1:{port}")
    frame = request_frame()

    def call() -> bytes:
        socket.send(frame, copy=False)
        if not socket.poll(5000):
            raise TimeoutError("ZeroMQ echo server did not answer in 5 s")
        return socket.recv()

    def close() -> None:
        socket.close(0)
        context.term()

    return call, close


def _grpc_caller(port: int) -> tuple[Callable[[], Any], Callable[[], None]]:
    import grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = channel.unary_unary("/bench/echo")
    frame = request_frame()
    return (lambda: stub(frame, timeout=5)), channel.close


#: Transport -> (its package, the echo server run in a subprocess, the client's call).
TRANSPORTS = {
    "websockets": ("websockets", _echo_websockets, _websockets_caller),
    "ZeroMQ REQ/REP": ("zmq", _echo_zeromq, _zeromq_caller),
    "gRPC unary": ("grpc", _echo_grpc, _grpc_caller),
}


def transport_rows(calls: int, warmup: int) -> list[dict[str, Any]]:
    context = multiprocessing.get_context("spawn")
    rows = []
    for name, (package, server, caller) in TRANSPORTS.items():
        try:
            __import__(package)
        except ImportError:
            rows.append({"transport": name, "skipped": f"{package} is not installed"})
            continue
        ports, stop = context.Queue(), context.Event()
        process = context.Process(target=server, args=(ports, stop), daemon=True)
        process.start()
        try:
            call, close = caller(ports.get(timeout=120))
            try:
                rows.append({"transport": name, **stats_us(timed(call, calls, warmup))})
            finally:
                close()
        finally:
            stop.set()
            process.join(30)
            if process.is_alive():
                process.kill()
        print(rows[-1], flush=True)
    return rows


# ------------------------------------------------------------------ the agent's overhead


def pixel_agent(path: Path) -> Path:
    """The CPU pixel recipe's COT agent at midpoint NFE 2, random weights, saved."""
    settings = TrainSettings(task="pusht", obs_mode="pixels_agent_pos", device="cpu",
                             solver="midpoint", nfe=2, n_clusters=4, batch_size=8,
                             seed=0)  # fmt: skip
    agent = make_agent(settings)
    rng = np.random.default_rng(0)
    episodes = [
        {
            "observations": {
                "pixels": rng.integers(0, 256, (33, IMAGE, IMAGE, 3), np.uint8),
                "agent_pos": rng.uniform(0, 512, (33, 2)),
            },
            "actions": rng.uniform(0, 512, (32, 2)).astype(np.float32),
        }
        for _ in range(4)
    ]
    agent.learn(episodes, 1, progress_bar=False)  # builds the network, fits normalisers
    return agent.save(path)


def serve_subprocess(model: Path) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "cot_gym.cli", "serve", "--model", str(model), "--port", "0"],
        stdout=subprocess.PIPE, text=True, env=env, cwd=REPO,
    )  # fmt: skip
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(STARTUP_S)
    match = re.search(r"ws://127\.0\.0\.1:(\d+)", lines[0] if lines else "")
    if match is None:
        process.kill()
        raise RuntimeError(f"cot-gym serve did not start within {STARTUP_S} s: {lines}")
    return process, int(match.group(1))


def overhead_row(calls: int, warmup: int, block: int) -> dict[str, Any]:
    """The served agent against the same one in process: whole calls in alternating blocks,
    and per served call its round trip less the time the server reports for it."""
    with tempfile.TemporaryDirectory() as folder:
        model = pixel_agent(Path(folder) / "pixels.zip")
        local = load_agent(model, device="cpu")
        process, port = serve_subprocess(model)
        try:
            with PolicyClient("127.0.0.1", port, timeout_s=30) as client:
                window = pixel_window(1)
                paths = {"in_process": local.predict_chunks, "served": client.predict_chunks}
                first = {name: [call(window, True) for _ in range(warmup)][-1]
                         for name, call in paths.items()}  # fmt: skip
                same = bool(np.allclose(first["served"], first["in_process"], rtol=0, atol=1e-5))
                times: dict[str, list[float]] = {name: [] for name in paths}
                on_server: list[float] = []
                blocks: list[float] = []
                for _ in range(max(1, calls // block)):
                    medians = {}
                    for name, call in paths.items():
                        for _ in range(5):  # re-warm the caches the other copy's weights evicted
                            call(window, True)
                        block_times = []
                        for _ in range(block):
                            start = time.perf_counter()
                            call(window, True)
                            block_times.append(time.perf_counter() - start)
                            if name == "served":
                                on_server.append(1e-3 * client.last_compute_ms)
                        times[name] += block_times
                        medians[name] = float(np.median(block_times))
                    blocks.append(medians["served"] - medians["in_process"])
                label = client.spec.label
        finally:
            process.terminate()
            process.wait(30)
    added = [t - c for t, c in zip(times["served"], on_server, strict=True)]
    return {"policy": label, "backend": local.resolved_predict_backend,
            "in_process": stats_us(times["in_process"]), "served": stats_us(times["served"]),
            "on_server": stats_us(on_server), "added": stats_us(added),
            "added_blocks": stats_us(blocks), "chunks_equal_within_1e-5": same}  # fmt: skip


def breakdown_row(calls: int, warmup: int) -> dict[str, Any]:
    """Where a served chunk's time goes: the server in a thread of this process, timed at
    its entry and exit and around the agent's call (the medians of each stage)."""
    from cot_gym.serving import PolicyServer

    with tempfile.TemporaryDirectory() as folder:
        agent = load_agent(pixel_agent(Path(folder) / "pixels.zip"), device="cpu")
    marks: dict[str, float] = {}
    server = PolicyServer(agent, port=0)
    answer, predict = server.answer, agent.predict_chunks

    def timed_answer(frame: bytes) -> bytes:
        marks["in"] = time.perf_counter()
        reply = answer(frame)
        marks["out"] = time.perf_counter()
        return reply

    def timed_predict(*args: Any, **kwargs: Any) -> np.ndarray:
        marks["begin"] = time.perf_counter()
        chunks = predict(*args, **kwargs)
        marks["end"] = time.perf_counter()
        return chunks

    server.answer, agent.predict_chunks = timed_answer, timed_predict
    stages = []
    with server.start(), PolicyClient("127.0.0.1", server.port, timeout_s=30) as client:
        window = pixel_window(1)
        for _ in range(warmup + calls):
            start = time.perf_counter()
            client.predict_chunks(window, True)
            done = time.perf_counter()
            m = marks
            stages.append([m["in"] - start, m["begin"] - m["in"], m["end"] - m["begin"],
                           m["out"] - m["end"], done - m["out"], done - start])  # fmt: skip
    names = ["request (client encode, send, server receive)", "server decode and checks",
             "the agent's predict_chunks", "server encode", "reply (send, client decode)",
             "whole call"]  # fmt: skip
    medians = 1e6 * np.median(np.array(stages[warmup:]), axis=0)
    return {name: float(v) for name, v in zip(names, medians, strict=True)}


# ---------------------------------------------------------------------------- report


def markdown(result: dict[str, Any], command: str) -> str:
    load = result["load_average"]
    lines = [
        "# Serving a policy across processes",
        "",
        f"Machine: {describe_machine()}. Date: {result['date']}. Wall time: "
        f"{result['wall_s']:.0f} s. Load average (1 / 5 / 15 min) "
        f"{' / '.join(f'{v:.2f}' for v in load['before'])} before, "
        f"{' / '.join(f'{v:.2f}' for v in load['after'])} after (a shared host). "
        f"Produced by `{command}`.",
        "",
        f"## Transports: one push-T pixel chunk request on localhost "
        f"({result['request_bytes']:,} B up, {result['reply_bytes']} B back)",
        "",
        "An echo server in another process answering a fixed reply; the client's round "
        f"trip, {result['calls']} calls after {result['warmup']}:",
        "",
        "| transport | median (us) | p95 (us) |",
        "|---|---|---|",
    ]
    for row in result["transports"]:
        if "skipped" in row:
            lines.append(f"| {row['transport']} | skipped: {row['skipped']} | |")
        else:
            lines.append(f"| {row['transport']} | {row['median_us']:.0f} | {row['p95_us']:.0f} |")
    o = result["overhead"]
    verdict = "met" if o["added"]["median_us"] <= 1000 else "missed"
    rows = {
        "in process": o["in_process"],
        "through the server": o["served"],
        "of which on the server": o["on_server"],
        "a served block's median less the in-process block's": o["added_blocks"],
    }
    lines += [
        "",
        f"## The server's added time per chunk: {o['policy']}, push-T pixels",
        "",
        "`cot-gym serve` in a subprocess against the same saved agent in this process "
        f"(fast path: {o['backend']}), {result['calls']} calls each after "
        f"{result['warmup']} warm-up calls, in alternating blocks of {result['block']} (5 "
        "more untimed at each block's start: the two copies' weights evict each other from "
        "the caches). Deterministic noise, so both give the same chunk (equal within 1e-5: "
        f"{o['chunks_equal_within_1e-5']}). The server states the time each request took "
        "there (`PolicyClient.last_compute_ms`: checks and the agent's call); a call's "
        "round trip less that is what serving added to it.",
        "",
        "| | median (ms) | p95 (ms) |",
        "|---|---|---|",
        *(
            f"| {name} | {v['median_us'] / 1e3:.3f} | {v['p95_us'] / 1e3:.3f} |"
            for name, v in rows.items()
        ),
        f"| **added by the server** (per call: round trip less the time on the server) | "
        f"**{o['added']['median_us'] / 1e3:.3f}** | {o['added']['p95_us'] / 1e3:.3f} |",
        "",
        f"Target (issue 33): at most 1 ms added per chunk, median: {verdict}.",
        "",
        "## Where the time goes",
        "",
        "The server in a thread of this process (sharing its interpreter with the client), "
        "timed at its entry and exit and around the agent's call; the median of each stage "
        "(they need not add up to the whole call's median):",
        "",
        "| stage | median (us) |",
        "|---|---|",
        *(f"| {name} | {value:.0f} |" for name, value in result["breakdown"].items()),
        "",
        "## Notes",
        "",
        NOTES_MARKER,
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=2000, help="timed calls per row")
    parser.add_argument("--warmup", type=int, default=200, help="untimed calls first")
    parser.add_argument("--block", type=int, default=50, help="calls per block (section 2)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    start, before = time.perf_counter(), os.getloadavg()
    transports = transport_rows(args.calls, args.warmup)
    overhead = overhead_row(args.calls, args.warmup, args.block)
    breakdown = breakdown_row(args.calls, args.warmup)
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "calls": args.calls,
        "warmup": args.warmup,
        "block": args.block,
        "request_bytes": len(request_frame()),
        "reply_bytes": len(reply_frame()),
        "transports": transports,
        "overhead": overhead,
        "breakdown": breakdown,
        "load_average": {"before": before, "after": os.getloadavg()},
        "wall_s": time.perf_counter() - start,
    }
    command = "python benchmarks/serving.py" + "".join(
        f" --{k} {getattr(args, k)}" for k in ("calls", "warmup", "block")
        if getattr(args, k) != parser.get_default(k)
    )  # fmt: skip
    path = args.out / "serving.md"
    text = markdown(result, command) + kept_notes(path, NOTES_MARKER)
    write_atomic(path, text)
    write_json(args.out / "serving.json", {**result, "machine": describe_machine()})
    print(text)


if __name__ == "__main__":
    main()
