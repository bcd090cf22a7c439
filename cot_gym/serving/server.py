"""`PolicyServer`: a trained agent's chunks served over websockets to other processes and
machines (`cot_gym.serving.PolicyClient` on the other side; ``cot-gym serve`` runs one).

Several clients may be connected at once, each in its own thread; their requests run one at
a time (the agent's network and noise generator are shared), so a second client's requests
add to the first's delay. A client that disconnects mid-request (e.g. on its timeout) costs
the server the rest of that request, which runs to its end before the next one, and the answer
it cannot send. Requests are checked before the agent sees them: a bad frame or an
observation of the wrong dtype, and then the agent's own checks of keys, shapes and values,
is answered with an ``invalid_request`` error naming the problem, and the server goes on.

There is no authentication and no encryption: serve on ``127.0.0.1`` (the default), or on a
network you trust.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from cot_gym.serving.encoding import decode, encode
from cot_gym.serving.protocol import PolicySpec, check_dtypes, split_windows

__all__ = ["DEFAULT_PORT", "MAX_MESSAGE_BYTES", "PolicyServer"]

DEFAULT_PORT = 8765
#: The largest request frame accepted by default: 256 windows of push-T's 2 x 96 x 96 x 3.
MAX_MESSAGE_BYTES = 16 * 2**20
#: Seconds `PolicyServer.close` waits for the serving thread (after the request in flight).
JOIN_TIMEOUT_S = 10.0

logger = logging.getLogger(__name__)


class PolicyServer:
    """Serve ``agent``'s ``predict_chunks`` and ``predict_inpainted`` on ``ws://host:port``.

    Args:
        agent: A trained `agents.CotAgent` or `agents.DiffusionAgent`, set up as it should
            predict (device, backend, solver and NFE): the server calls it as it is.
        host: The interface to listen on (``"127.0.0.1"``: this machine only).
        port: The TCP port; 0 picks a free one (see `port`).
        label: How the spec names the policy (default: the agent's class name).
        max_message_bytes: The largest request frame accepted (a larger one closes the
            connection with websocket code 1009); clients check it before sending.

    Example:
        >>> with PolicyServer(agent, port=0).start() as server:  # doctest: +SKIP
        ...     client = PolicyClient("127.0.0.1", server.port)
    """

    def __init__(
        self,
        agent: Any,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        label: str | None = None,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
    ) -> None:
        if getattr(agent, "policy", None) is None:
            raise ValueError("the agent has no network yet: train or load it before serving it")
        self.agent = agent
        self.spec = PolicySpec.of(agent, label or type(agent).__name__, max_message_bytes)
        self._policy_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._serving = False
        # Per-message deflate would cost more than the whole round trip on a camera frame.
        self._server = serve(self._handle, host, port, compression=None,
                             max_size=max_message_bytes)  # fmt: skip
        self._address = self._server.socket.getsockname()[:2]

    @property
    def host(self) -> str:
        return self._address[0]

    @property
    def port(self) -> int:
        """The port listened on (the one picked when constructed with ``port=0``)."""
        return self._address[1]

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def warm_up(self) -> None:
        """One deterministic chunk of a zero observation window, so that the first client's
        call does not pay for building the agent's fast path (seconds for a traced U-Net).

        Deterministic calls draw no noise from the agent's generator: the chunks served
        afterwards are those a fresh agent gives.
        """
        window = {
            key: np.zeros((self.spec.n_obs_steps, *o.shape), np.uint8 if o.image else np.float32)
            for key, o in self.spec.observations.items()
        }
        with self._policy_lock:
            self.agent.predict_chunks(window, deterministic=True)

    def serve_forever(self) -> None:
        """Answer clients until `close` is called (from another thread or a signal handler)."""
        self._serving = True
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve in a background (daemon) thread; returns ``self``."""
        if self._thread is not None:
            raise RuntimeError(f"the server at {self.url} is already running")
        self._serving = True
        self._thread = threading.Thread(target=self.serve_forever, name="cot-gym-policy-server",
                                        daemon=True)  # fmt: skip
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop listening and close every connection (code 1001, going away), after the
        request in flight; idempotent."""
        if not self._serving:  # the library's shutdown would wait for serve_forever to end
            self._server.socket.close()
            return
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT_S)

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def answer(self, frame: bytes) -> bytes:
        """The reply frame to one request frame (`cot_gym.serving.protocol` lists them)."""
        request_id = None
        try:
            header, arrays = decode(frame)
            request_id = header.get("id")
            op = header.get("op")
            if op == "spec":
                return encode({"op": "spec", "id": request_id, "spec": self.spec.to_json()})
            if op not in ("predict_chunks", "predict_inpainted", "predict_prefixed"):
                raise ValueError(f"unknown op {op!r}; expected 'spec', 'predict_chunks', "
                                 "'predict_inpainted' or 'predict_prefixed'")  # fmt: skip
            begin = time.perf_counter()
            chunks = self._predict(op, header, arrays)
            compute_ms = 1e3 * (time.perf_counter() - begin)
            return encode({"op": "chunks", "id": request_id, "compute_ms": compute_ms},
                          {"chunks": chunks})  # fmt: skip
        except (ValueError, KeyError) as err:
            # str(KeyError) quotes its message; its first argument is the message itself.
            text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
            return encode({"op": "error", "id": request_id, "kind": "invalid_request",
                           "message": text})  # fmt: skip
        except Exception as err:
            logger.exception("policy server: the request failed")
            return encode({"op": "error", "id": request_id, "kind": "server_error",
                           "message": f"{type(err).__name__}: {err}"})  # fmt: skip

    def _predict(self, op: str, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> Any:
        windows = split_windows(arrays)
        check_dtypes(windows, self.spec)
        deterministic = header.get("deterministic")
        if not isinstance(deterministic, bool):
            raise ValueError(f"deterministic must be true or false, got {deterministic!r}")
        if op == "predict_chunks":
            with self._policy_lock:
                return self.agent.predict_chunks(windows, deterministic)
        if op == "predict_prefixed":
            prefix, n_known = _needed(op, arrays, "prefix", "n_known")
            if n_known.dtype.kind not in "iu":
                raise ValueError(f"n_known must be integers, got {n_known.dtype}")
            known = int(n_known) if n_known.ndim == 0 else n_known
            with self._policy_lock:
                return self.agent.predict_prefixed(windows, prefix, known, deterministic)
        guidance = header.get("max_guidance")
        if (
            isinstance(guidance, bool)
            or not isinstance(guidance, (int, float))
            or not (math.isfinite(guidance) and guidance >= 0)
        ):
            raise ValueError(f"max_guidance must be a finite number >= 0, got {guidance!r}")
        target, weights = _needed(op, arrays, "target", "weights")
        with self._policy_lock:
            return self.agent.predict_inpainted(windows, target, weights, deterministic,
                                                float(guidance))  # fmt: skip

    def _handle(self, connection: ServerConnection) -> None:
        try:
            peer = connection.remote_address
        except OSError:  # the client left before the handler started
            return
        logger.info("policy server: client %s connected", peer)
        try:
            for frame in connection:
                connection.send(self.answer(frame))
        except ConnectionClosed as closed:
            # A client that timed out or was stopped mid-request: nothing to answer.
            logger.info("policy server: client %s left mid-request (%s)", peer, closed)
        logger.info("policy server: client %s disconnected", peer)


def _needed(op: str, arrays: dict[str, np.ndarray], *names: str) -> list[np.ndarray]:
    """``arrays[name]`` for each of ``names``; a ValueError naming those missing."""
    missing = [name for name in names if name not in arrays]
    if missing:
        raise ValueError(f"{op} needs the arrays {list(names)}; {missing} missing")
    return [arrays[name] for name in names]
