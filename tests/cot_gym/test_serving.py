"""The policy server and client: chunks equal to in-process ones, evaluations through the
network equal in-process ones at a fixed delay, and every fault ends in a clear error within
the client's timeout (bad observations, a slow, killed or replaced server), never a hang."""

from __future__ import annotations

import dataclasses
import faulthandler
import functools
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from realtime_test_utils import TASK, random_pusht_episodes

from agents import CotAgent, DiffusionAgent
from cot_gym.evaluate import evaluate
from cot_gym.serving import (
    PolicyClient,
    PolicyRequestError,
    PolicyServer,
    PolicyServerError,
    ServerConnectionError,
    ServerTimeoutError,
)
from cot_gym.serving.encoding import FrameError, decode, encode
from cot_gym.wrappers import AsyncExecution, SimulatedRuntime, ThreadedRuntime

SEEDS = [3, 1, 4]
#: The longest any test may run before its process is stopped with every thread's traceback.
TEST_TIMEOUT_S = 180
#: The longest a `cot-gym serve` subprocess may take to print its URL (torch import, load).
STARTUP_S = 90
TINY = {"hidden_dim": 32, "n_blocks": 1, "time_embed_dim": 8}


@pytest.fixture(autouse=True)
def _hang_guard():
    # pytest-timeout's job, for a suite that does not install it: nothing here may hang.
    faulthandler.dump_traceback_later(TEST_TIMEOUT_S, exit=True, file=sys.__stderr__)
    yield
    faulthandler.cancel_dump_traceback_later()


def image_episodes(n: int = 3, length: int = 12) -> list[dict]:
    rng = np.random.default_rng(0)
    return [
        {
            "observations": {
                "pixels": rng.integers(0, 256, (length + 1, 16, 16, 3), np.uint8),
                "agent_pos": rng.uniform(0, 512, (length + 1, 2)),
            },
            "actions": rng.uniform(0, 512, (length, 2)).astype(np.float32),
        }
        for _ in range(n)
    ]


@functools.cache
def saved_agent(kind: str, folder: str) -> str:
    """A tiny agent trained for a few steps, saved: ``cot`` / ``dp`` on push-T states,
    ``pixels`` (a COT CNN) on 16 x 16 images and a position, ``short`` a horizon-4 COT,
    ``prefix`` a COT trained to continue known rows."""
    cls = DiffusionAgent if kind == "dp" else CotAgent
    extra = {"nfe": 4} if kind == "dp" else {"n_clusters": 4}
    if kind == "prefix":  # trained to continue up to 3 known rows (join="prefix")
        extra["prefix_rows"] = 3
    policy, kwargs, data = "MlpPolicy", TINY, random_pusht_episodes
    if kind == "pixels":
        kwargs = {"preset": "tiny", "obs_encoder_kwargs": {"crop_shape": (12, 12)}}
        policy, data = "CnnUnetPolicy", image_episodes
    agent = cls(
        policy, horizon=4 if kind == "short" else 8, n_obs_steps=2, n_action_steps=2,
        batch_size=8, device="cpu", policy_kwargs=kwargs, seed=0, verbose=0, **extra,
    )  # fmt: skip
    agent.learn(data(), n_steps=5, progress_bar=False)
    return str(agent.save(f"{folder}/{kind}.zip"))


@pytest.fixture
def fresh(tmp_path_factory):
    """``fresh(kind)``: a newly loaded copy, whose noise generator starts where every
    other copy's does."""

    def load(kind: str):
        path = saved_agent(kind, str(tmp_path_factory.getbasetemp()))
        return (DiffusionAgent if kind == "dp" else CotAgent).load(path, device="cpu")

    return load


@pytest.fixture
def serve(fresh):
    """``serve(kind or agent, port=0)``: a `PolicyServer` in a thread, closed after the test."""
    servers = []

    def start(agent, port: int = 0) -> PolicyServer:
        server = PolicyServer(fresh(agent) if isinstance(agent, str) else agent, port=port)
        servers.append(server.start())
        return server

    yield start
    for server in servers:
        server.close()


def windows(batch: int | None = None, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dim = TASK.make_env().observation_space.shape[0]
    return rng.uniform(0, 512, (2, dim) if batch is None else (batch, 2, dim))


def pixel_windows(batch: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lead = (2,) if batch is None else (batch, 2)
    return {
        "pixels": rng.integers(0, 256, (*lead, 16, 16, 3), np.uint8),
        "agent_pos": rng.uniform(0, 512, (*lead, 2)),
    }


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# ---------------------------------------------------------------------------- wire format


def test_frames_carry_arrays_exactly_and_only_plain_dtypes():
    arrays = {
        "image": np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3),
        "pos": np.linspace(0, 1, 6).reshape(3, 2)[::-1].T,  # not contiguous
        "big-endian": np.arange(3, dtype=">f8"),
        "scalar": np.float32(2.5),
        "empty": np.zeros((0, 3), np.int64),
        "flags": np.array([True, False]),
    }
    header, decoded = decode(encode({"op": "x", "id": 7}, arrays))
    assert header == {"op": "x", "id": 7}
    for name, value in arrays.items():
        np.testing.assert_array_equal(decoded[name], value)
        assert decoded[name].shape == np.shape(value) and decoded[name].flags.writeable
    assert decoded["big-endian"].dtype == np.dtype("<f8")
    with pytest.raises(TypeError, match="'names' has dtype object"):
        encode({}, {"names": np.array(["a", None], dtype=object)})


def test_a_bad_frame_is_refused_naming_what_is_wrong():
    good = encode({"op": "x"}, {"a": np.zeros((2, 3), np.float32)})
    prefix = 9  # magic, version, header length
    length = int.from_bytes(good[5:9], "little")
    header = good[prefix : prefix + length]
    cases = {
        b"GET / HTTP/1.1": "not a cot-gym policy server frame",
        good[:4] + bytes([9]) + good[5:]: "version 9",
        good[:30]: "run past",
        good[:-8]: "array 'a' .* runs past",
        good.replace(b'"<f4"', b'"|O8"'): "dtype '|O8' is not one of",
        good.replace(b"[2,3]", b"[2,-3]"): "shape must be a list of ints >= 0",
        good[:prefix] + header.replace(b"{", b"[", 1): "not valid JSON",
    }
    for frame, message in cases.items():
        with pytest.raises(FrameError, match=message):
            decode(frame)


def test_the_server_answers_a_bad_request_with_an_error_and_goes_on(fresh):
    server = PolicyServer(fresh("cot"), port=0)
    try:
        for frame, message in [
            (b"junk", "a frame starts with 9 bytes, got 4"),
            (b"GET / HTTP/1.1", "not a cot-gym policy server frame"),
            (encode({"op": "train", "id": 1}), "unknown op 'train'"),
            (encode({"op": "predict_chunks", "id": 2, "deterministic": 1}), "deterministic"),
        ]:
            reply, _ = decode(server.answer(frame))
            assert reply["op"] == "error" and reply["kind"] == "invalid_request"
            assert re.search(message, reply["message"]), reply
        reply, _ = decode(server.answer(encode({"op": "spec", "id": 3})))
        assert reply["id"] == 3 and reply["spec"]["horizon"] == 8
    finally:
        server.close()


# ------------------------------------------------------------- equal to in-process results


@pytest.mark.parametrize("kind", ["cot", "dp"])
def test_chunks_through_the_server_equal_the_in_process_ones(kind, fresh, serve):
    server = serve(kind)
    local = fresh(kind)
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        assert (client.horizon, client.n_obs_steps, client.n_action_steps) == (8, 2, 2)
        assert client.spec.agent == type(local).__name__
        # Seeded noise: the server's generator advances exactly as the local one does.
        for window in (windows(), windows(3, seed=1), windows(seed=2)):
            for deterministic in (True, False):
                remote = client.predict_chunks(window, deterministic)
                np.testing.assert_array_equal(remote, local.predict_chunks(window, deterministic))
        target = local.predict_chunks(windows(2), True)
        weights = np.linspace(1, 0, 8)
        remote = client.predict_inpainted(windows(2), target, weights, False, max_guidance=2.0)
        expected = local.predict_inpainted(windows(2), target, weights, False, max_guidance=2.0)
        np.testing.assert_array_equal(remote, expected)


def test_dict_pixel_observations_round_trip_exactly(fresh, serve):
    server = serve("pixels")
    local = fresh("pixels")
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        assert client.spec.observations["pixels"].image
        assert client.spec.observations["pixels"].shape == (16, 16, 3)
        for window in (pixel_windows(), pixel_windows(2, seed=1)):
            remote = client.predict_chunks(window)
            np.testing.assert_array_equal(remote, local.predict_chunks(window))


@pytest.mark.parametrize("join", ["switch", "rtc", "prefix"])
def test_an_evaluation_through_the_server_equals_the_in_process_one(join, fresh, serve):
    kind = "prefix" if join == "prefix" else "cot"
    server = serve(kind)
    run = functools.partial(
        evaluate, task=TASK, seeds=SEEDS, n_envs=2, vectorization="sync", tv_max_iter=0,
        delay=2, execution=AsyncExecution(join=join),
    )  # fmt: skip
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        assert client.prefix_rows == (3 if kind == "prefix" else 0)
        remote = run(client)
    local = run(fresh(kind))
    assert remote.episodes == local.episodes  # rewards, coverages, lengths, bit for bit
    assert (
        remote.realtime["delays"] == local.realtime["delays"] == [2] * len(local.realtime["delays"])
    )


def test_the_threaded_runtime_executes_through_the_server_what_it_does_in_process(fresh, serve):
    server = serve("cot")
    actions = {}
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        for name, policy in (("served", client), ("in process", fresh("cot"))):
            env = TASK.make_env()
            obs, _ = env.reset(seed=5)
            executed = []
            with ThreadedRuntime(policy, 2, timeout_s=20) as runtime:
                runtime.reset()
                for _ in range(12):
                    executed.append(runtime.act(obs))
                    obs, *_ = env.step(executed[-1])
            actions[name] = np.stack(executed)
    np.testing.assert_array_equal(actions["served"], actions["in process"])


# ----------------------------------------------------------------------------------- faults


def test_a_bad_observation_gets_an_error_naming_the_key_and_the_client_goes_on(serve):
    server = serve("pixels")
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        small = {**pixel_windows(), "pixels": np.zeros((2, 8, 8, 3), np.uint8)}
        with pytest.raises(PolicyRequestError, match=r"'pixels' has shape \(2, 8, 8, 3\); "
                           r"expected \(2, 16, 16, 3\)"):  # fmt: skip
            client.predict_chunks(small)
        floats = {**pixel_windows(), "pixels": pixel_windows()["pixels"] / 255}
        with pytest.raises(ValueError, match="'pixels' is an image: the policy expects uint8, "
                           "got float64"):  # fmt: skip
            client.predict_chunks(floats)
        with pytest.raises(PolicyRequestError, match=r"keys \['agent_pos'\], expected"):
            client.predict_chunks({"agent_pos": pixel_windows()["agent_pos"]})
        assert client.predict_chunks(pixel_windows()).shape == (8, 2)


def slow(agent, seconds: float):
    """``agent`` with every ``predict_chunks`` taking ``seconds`` longer."""
    compute = agent.predict_chunks

    def sleeping(*args, **kwargs):
        time.sleep(seconds)
        return compute(*args, **kwargs)

    agent.predict_chunks = sleeping
    return agent


def test_a_slow_server_raises_a_timeout_and_survives_the_client_leaving(fresh, serve):
    agent = slow(fresh("cot"), 1.0)
    server = serve(agent)
    client = PolicyClient("127.0.0.1", server.port, timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(ServerTimeoutError, match=rf"{server.url} did not answer predict_chunks "
                       "within timeout_s=0.3 s") as caught:  # fmt: skip
        client.predict_chunks(windows(), True)
    assert isinstance(caught.value, TimeoutError)
    assert time.monotonic() - start < 0.3 + 0.5
    assert not client.connected  # dropped mid-request: its late answer is never read
    agent.predict_chunks = type(agent).predict_chunks.__get__(agent)  # fast again
    time.sleep(1.0)  # the server first finishes the abandoned request (its answer goes nowhere)
    chunk = client.predict_chunks(windows(), True)  # reconnects; the server survived
    np.testing.assert_array_equal(chunk, fresh("cot").predict_chunks(windows(), True))
    client.close()


def test_the_network_round_trip_is_counted_in_the_measured_delay(fresh, serve):
    server = serve(slow(fresh("cot"), 0.15))
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        runtime = SimulatedRuntime(client, "measured", control_hz=10.0)
        env = TASK.make_env()
        obs, _ = env.reset(seed=0)
        state = None
        for t in range(6):
            actions, state = runtime.predict(obs[None], state, np.array([t == 0]))
            obs, *_ = env.step(actions[0])
        assert client.last_compute_ms >= 150  # the server's share, which it reports
    assert runtime.latencies_ms and min(runtime.latencies_ms) >= 150
    assert min(runtime.delays) >= 2  # ceil(>= 0.15 s x 10 Hz)


def test_an_unreachable_server_raises_a_connection_error_at_once():
    port = free_port()
    start = time.monotonic()
    with pytest.raises(ServerConnectionError, match=rf"cannot reach the policy server at "
                       rf"ws://127.0.0.1:{port}") as caught:  # fmt: skip
        PolicyClient("127.0.0.1", port, timeout_s=5)
    assert isinstance(caught.value, ConnectionError) and time.monotonic() - start < 2
    for bad in (0, -1.0, float("inf"), "1"):
        with pytest.raises(ValueError, match="timeout_s must be a finite number"):
            PolicyClient("127.0.0.1", port, timeout_s=bad)


def test_a_server_now_serving_another_policy_is_refused(fresh, serve):
    first = serve("cot")
    port = first.port
    client = PolicyClient("127.0.0.1", port, timeout_s=20)
    first.close()
    serve("short", port=port)
    with pytest.raises(PolicyServerError, match=r"now serves another policy .* horizon 4"):
        client.predict_chunks(windows())
    client.close()


def test_the_client_refuses_another_protocol_and_requests_over_the_servers_limit(fresh):
    with PolicyServer(fresh("cot"), port=0, max_message_bytes=2000).start() as server:
        client = PolicyClient("127.0.0.1", server.port, timeout_s=20)
        assert client.predict_chunks(windows()).shape == (8, 2)  # 1 window: under the limit
        with pytest.raises(PolicyRequestError, match="more than the server's max_message_bytes"):
            client.predict_chunks(windows(8))
        assert client.connected  # refused before sending: the connection is intact
        client.close()
        server.spec = dataclasses.replace(server.spec, protocol=2)
        with pytest.raises(PolicyServerError, match="speaks protocol 2; this client speaks 1"):
            PolicyClient("127.0.0.1", server.port, timeout_s=20)


def test_several_clients_are_served(serve, fresh):
    server = serve("cot")
    clients = [PolicyClient("127.0.0.1", server.port, timeout_s=20) for _ in range(3)]
    results: dict[int, np.ndarray] = {}

    def request(i: int) -> None:
        results[i] = clients[i].predict_chunks(windows(), True)

    threads = [threading.Thread(target=request, args=(i,)) for i in range(len(clients))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    expected = fresh("cot").predict_chunks(windows(), True)
    assert sorted(results) == [0, 1, 2]
    for chunk in results.values():
        np.testing.assert_array_equal(chunk, expected)
    for client in clients:
        client.close()


# ------------------------------------------------------------- `cot-gym serve`, a process


class ServeProcess:
    """``cot-gym serve`` in a subprocess; `port` is the one it prints."""

    def __init__(self, model: str, port: int, log: Path) -> None:
        self.log = log.open("w")
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        command = [sys.executable, "-m", "cot_gym.cli", "serve", "--model", model,
                   "--port", str(port)]  # fmt: skip
        self.process = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=self.log, text=True, env=env
        )
        lines: queue.Queue[str] = queue.Queue()
        reader = threading.Thread(target=lambda: lines.put(self.process.stdout.readline()))
        reader.daemon = True
        reader.start()
        try:
            self.first_line = lines.get(timeout=STARTUP_S)
        except queue.Empty:
            self.stop()
            pytest.fail(f"cot-gym serve printed nothing in {STARTUP_S} s; log: {log.read_text()}")
        match = re.search(r"on ws://127\.0\.0\.1:(\d+)$", self.first_line.strip())
        assert match, f"{self.first_line!r}; log: {log.read_text()}"
        self.port = int(match.group(1))

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=30)
        self.log.close()


@pytest.fixture
def serve_process(tmp_path, tmp_path_factory):
    started: list[ServeProcess] = []

    def start(kind: str, port: int = 0) -> ServeProcess:
        model = saved_agent(kind, str(tmp_path_factory.getbasetemp()))
        started.append(ServeProcess(model, port, tmp_path / f"serve{len(started)}.log"))
        return started[-1]

    yield start
    for process in started:
        process.stop()


def test_cot_gym_serve_answers_and_stops_on_sigterm(serve_process, fresh):
    server = serve_process("pixels")
    assert re.match(r"serving cot \w+ NFE \d+ \(", server.first_line), server.first_line
    assert "horizon 8, 2 observed steps, obs ['agent_pos', 'pixels']" in server.first_line
    with PolicyClient("127.0.0.1", server.port, timeout_s=20) as client:
        assert client.spec.label.startswith("cot ")
        remote = client.predict_chunks(pixel_windows(), deterministic=True)
        local = fresh("pixels").predict_chunks(pixel_windows(), deterministic=True)
        # The CLI's default backend may pick ONNX Runtime or TorchScript: equal within 1e-5.
        np.testing.assert_allclose(remote, local, rtol=0, atol=1e-5)
        server.process.send_signal(signal.SIGTERM)
        assert server.process.wait(timeout=30) == 0
        with pytest.raises(ServerConnectionError):
            client.predict_chunks(pixel_windows())


def test_a_killed_server_raises_within_the_timeout_and_the_client_reconnects(serve_process, fresh):
    server = serve_process("cot")
    client = PolicyClient("127.0.0.1", server.port, timeout_s=5)
    local = fresh("cot")
    for seed in range(3):  # mid-episode
        np.testing.assert_allclose(client.predict_chunks(windows(seed=seed)),
                                   local.predict_chunks(windows(seed=seed)), atol=1e-5)  # fmt: skip
    server.process.kill()
    server.process.wait(timeout=30)
    start = time.monotonic()
    with pytest.raises(ServerConnectionError, match=f"ws://127.0.0.1:{server.port}"):
        client.predict_chunks(windows())
    assert time.monotonic() - start < client.timeout_s
    with pytest.raises(ServerConnectionError, match="cannot reach the policy server"):
        client.predict_chunks(windows())  # still down: each call tries again, and says so
    serve_process("cot", port=server.port)
    chunk = client.predict_chunks(windows(), deterministic=True)
    np.testing.assert_allclose(chunk, local.predict_chunks(windows(), True), rtol=0, atol=1e-5)
    assert client.connected
    client.close()


def test_a_frozen_server_times_out_sending_and_connecting_then_serves_again(serve_process):
    server = serve_process("pixels")
    client = PolicyClient("127.0.0.1", server.port, timeout_s=1.0)
    assert client.predict_chunks(pixel_windows()).shape == (8, 2)
    # 15 MB: more than the socket buffers hold, so the send itself waits for the server.
    large = pixel_windows(10_000)
    server.process.send_signal(signal.SIGSTOP)
    try:
        for call, stage in [
            (lambda: client.predict_chunks(large), "did not take the predict_chunks request"),
            (lambda: client.predict_chunks(pixel_windows()), "did not accept a connection"),
        ]:
            start = time.monotonic()
            with pytest.raises(ServerTimeoutError, match=stage):
                call()
            assert time.monotonic() - start < client.timeout_s + 0.5
    finally:
        server.process.send_signal(signal.SIGCONT)
    assert client.predict_chunks(pixel_windows()).shape == (8, 2)
    client.close()
