"""`PolicyClient`: a policy served by `cot_gym.serving.PolicyServer`, as a `ChunkSource`.

The client does the whole network round trip inside ``predict_chunks`` (and
``predict_inpainted``, ``predict_prefixed``), so the runtimes (`cot_gym.wrappers.SimulatedRuntime`,
`cot_gym.wrappers.ThreadedRuntime`), which time those calls, count the network in the
measured delay, and `cot_gym.evaluate.evaluate` takes the client wherever it takes an agent
with a ``delay``.

What each fault does:

- Every call finishes within ``timeout_s``, connecting and sending included, or raises
  `ServerTimeoutError` (a `TimeoutError`) naming the server and the timeout; the connection
  is then dropped, so a late answer can never be taken for the next call's.
- A server that is down, killed or restarted raises `ServerConnectionError` (a
  `ConnectionError`) at once, on the call in flight or the next one; each call after that
  tries to reconnect, and succeeds when the server is back (with the same policy: a server
  now serving another one raises `PolicyServerError`).
- A request the server refuses (an observation of the wrong shape or dtype) raises
  `PolicyRequestError` (a `ValueError`) with the server's message, which names the key,
  what the policy expects and what it got; a policy that fails on the server raises
  `PolicyServerError`. The connection stays usable after both.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.protocol import State
from websockets.sync.client import ClientConnection, connect

from agents.common.observations import flatten_obs
from agents.guidance import MAX_GUIDANCE
from cot_gym.serving.encoding import FrameError, decode, encode
from cot_gym.serving.protocol import (
    PROTOCOL_VERSION,
    PolicyRequestError,
    PolicyServerError,
    PolicySpec,
    ServerConnectionError,
    ServerTimeoutError,
    window_arrays,
)
from cot_gym.serving.server import DEFAULT_PORT

__all__ = ["PolicyClient"]

#: Seconds a dropped connection waits for the server's closing handshake.
CLOSE_TIMEOUT_S = 0.2
#: Request frames above this many bytes are sent under a watchdog (`PolicyClient._send`);
#: a push-T pixel window is 55 kB.
WATCHDOG_BYTES = 64 * 1024


class PolicyClient:
    """The chunks of a remote policy: ``horizon``, ``n_obs_steps``, ``n_action_steps``,
    ``prefix_rows`` and the observation keys come from the server when the client connects.

    Args:
        host: The server's address.
        port: The server's port.
        timeout_s: The most seconds any call takes, connecting and the round trip included.
        connect_timeout_s: The most seconds the first connection (in the constructor) takes
            (default: ``timeout_s``).

    Attributes:
        spec: The served policy (`cot_gym.serving.PolicySpec`).
        last_compute_ms: The time the last chunk call took on the server (checks and the
            agent's call), in milliseconds: the rest of its latency is the network, the
            encoding and the handing over between threads.

    Raises:
        ServerConnectionError: From the constructor, if the server cannot be reached.
        ServerTimeoutError: From the constructor, if it does not answer in time.

    Example:
        >>> client = PolicyClient("127.0.0.1", 8765, timeout_s=0.5)  # doctest: +SKIP
        >>> with ThreadedRuntime(client, "measured", control_hz=10.0, timeout_s=0.5) as rt:
        ...     action = rt.act(obs)
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        timeout_s: float = 5.0,
        connect_timeout_s: float | None = None,
    ) -> None:
        for name, value in (("timeout_s", timeout_s), ("connect_timeout_s", connect_timeout_s)):
            if value is not None and not (
                isinstance(value, (int, float)) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")
        self.url = f"ws://{host}:{port}"
        self.timeout_s = float(timeout_s)
        self._lock = threading.Lock()
        self._connection: ClientConnection | None = None
        self._closer = contextlib.ExitStack()
        self._next_id = 0
        self.last_compute_ms: float | None = None
        self.spec: PolicySpec | None = None
        with self._lock:
            self._connect(time.monotonic() + (connect_timeout_s or self.timeout_s))
        spec = self.spec
        self.horizon, self.n_obs_steps = spec.horizon, spec.n_obs_steps
        self.n_action_steps, self.action_dim = spec.n_action_steps, spec.action_dim
        self.prefix_rows = spec.prefix_rows

    @property
    def connected(self) -> bool:
        """Whether a connection is open now (a dropped one reopens on the next call)."""
        return self._connection is not None and self._connection.state is State.OPEN

    def predict_chunks(self, windows: Any, deterministic: bool = False) -> np.ndarray:
        """Chunks for observation windows, computed by the server's agent.

        Args:
            windows: ``(n_obs_steps, *obs_shape)`` or a batch ``(B, n_obs_steps, ...)``, an
                array or a (nested) dict of arrays, oldest frame first, in env units.
            deterministic: The agent's fixed initial noise (the same windows always give the
                same chunks), else its seeded noise stream (``agents.CotAgent.predict``).

        Returns:
            ``(horizon, A)`` or ``(B, horizon, A)`` float32 chunks, batched as ``windows``.
        """
        return self._chunks("predict_chunks", windows, {"deterministic": bool(deterministic)})

    def predict_inpainted(
        self,
        windows: Any,
        target: np.ndarray,
        weights: np.ndarray,
        deterministic: bool = False,
        max_guidance: float = MAX_GUIDANCE,
    ) -> np.ndarray:
        """Chunks guided to agree with ``target`` where ``weights`` is high (Real-Time
        Chunking), as `agents.CotAgent.predict_inpainted` computes them, on the server.

        Args:
            windows: As in `predict_chunks`.
            target: ``(horizon, A)`` or ``(B, horizon, A)`` rows to agree with, env units.
            weights: ``(horizon,)`` or ``(B, horizon)`` in [0, 1].
            deterministic: As in `predict_chunks`.
            max_guidance: The cap on the guidance weight.
        """
        fields = {"deterministic": bool(deterministic), "max_guidance": float(max_guidance)}
        extra = {"target": np.asarray(target), "weights": np.asarray(weights)}
        return self._chunks("predict_inpainted", windows, fields, extra)

    def predict_prefixed(
        self,
        windows: Any,
        prefix: np.ndarray,
        n_known: int | np.ndarray,
        deterministic: bool = False,
    ) -> np.ndarray:
        """Chunks continuing their first ``n_known`` rows of ``prefix``, as
        `agents.CotAgent.predict_prefixed` computes them (an agent trained with
        ``prefix_rows``; see `prefix_rows`), on the server.

        Args:
            windows: As in `predict_chunks`.
            prefix: ``(horizon, A)`` or ``(B, horizon, A)`` in env units.
            n_known: Known rows, an int or ``(B,)`` ints in ``0 .. prefix_rows``.
            deterministic: As in `predict_chunks`.
        """
        extra = {"prefix": np.asarray(prefix), "n_known": np.asarray(n_known)}
        return self._chunks("predict_prefixed", windows,
                            {"deterministic": bool(deterministic)}, extra)  # fmt: skip

    def close(self) -> None:
        """Close the connection (idempotent; a later call would reconnect)."""
        with self._lock:
            self._drop()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PolicyClient({self.url}, {self.spec.label}, timeout_s={self.timeout_s})"

    def _chunks(
        self,
        op: str,
        windows: Any,
        fields: dict[str, Any],
        extra: dict[str, np.ndarray] | None = None,
    ) -> np.ndarray:
        arrays = {**window_arrays(flatten_obs(windows)), **(extra or {})}
        header, answer = self._call({"op": op, **fields}, arrays)
        self.last_compute_ms = header.get("compute_ms")
        chunks = answer.get("chunks")
        tail = (self.horizon, self.action_dim)
        if chunks is None or chunks.ndim not in (2, 3) or chunks.shape[-2:] != tail:
            got = None if chunks is None else chunks.shape
            raise PolicyServerError(
                f"policy server {self.url} answered {op} with chunks of "
                f"shape {got}, expected {tail} or (B, *{tail})"
            )
        return chunks

    def _call(
        self, header: dict[str, Any], arrays: dict[str, np.ndarray]
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """One request / reply within ``timeout_s``; raises the server's error as ours."""
        deadline = time.monotonic() + self.timeout_s
        if not self._lock.acquire(timeout=self.timeout_s):
            raise ServerTimeoutError(
                f"policy server {self.url}: another call on this client held it for the whole "
                f"timeout_s={self.timeout_s:g} s"
            )
        try:
            if not self.connected:
                self._drop()
                self._connect(deadline)
            return self._exchange(header, arrays, deadline)
        finally:
            self._lock.release()

    def _exchange(
        self, header: dict[str, Any], arrays: dict[str, np.ndarray], deadline: float
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        op, request_id = header["op"], self._next_id
        self._next_id += 1
        frame = encode({**header, "id": request_id}, arrays)
        limit = self.spec.max_message_bytes if self.spec is not None else None
        if limit is not None and len(frame) > limit:
            raise PolicyRequestError(
                f"policy server {self.url}: the {op} request is {len(frame)} bytes, more than "
                f"the server's max_message_bytes={limit} (send fewer windows per call)"
            )
        try:
            self._send(frame, deadline)
            data = self._connection.recv(timeout=max(deadline - time.monotonic(), 0.0))
        except TimeoutError:
            self._drop()
            raise ServerTimeoutError(
                f"policy server {self.url} did not answer {op} within timeout_s="
                f"{self.timeout_s:g} s; the connection is dropped and the next call reconnects"
            ) from None
        except (ConnectionClosed, OSError) as err:
            self._drop()
            if time.monotonic() >= deadline:  # the watchdog of `_send` cut a stuck send
                raise ServerTimeoutError(
                    f"policy server {self.url} did not take the {op} request within "
                    f"timeout_s={self.timeout_s:g} s; the connection is dropped"
                ) from err
            raise ServerConnectionError(
                f"policy server {self.url} closed the connection during {op} ({err}): was it "
                "stopped or restarted? The next call reconnects"
            ) from err
        try:
            reply, reply_arrays = decode(data)
        except FrameError as err:
            self._drop()
            raise PolicyServerError(f"policy server {self.url} sent an unreadable reply to "
                                    f"{op}: {err}") from None  # fmt: skip
        if reply.get("id") != request_id:
            self._drop()
            raise PolicyServerError(f"policy server {self.url} answered request "
                                    f"{reply.get('id')!r} to {op} #{request_id}")  # fmt: skip
        if reply.get("op") == "error":
            message = reply.get("message")
            if reply.get("kind") == "invalid_request":
                raise PolicyRequestError(f"policy server {self.url} refused {op}: {message}")
            raise PolicyServerError(f"policy server {self.url} failed on {op}: {message}")
        return reply, reply_arrays

    def _send(self, frame: bytes, deadline: float) -> None:
        """Send ``frame``, shutting the socket down if that is not done by ``deadline``.

        The websocket library bounds only the receive. A frame of at most
        :data:`WATCHDOG_BYTES` fits the socket buffers and never waits for the peer; a larger
        one can, for a server that is frozen but not dead, so a timer cuts it at the deadline.
        """
        if len(frame) <= WATCHDOG_BYTES:
            self._connection.send(frame)
            return
        sock = self._connection.socket
        watchdog = threading.Timer(max(deadline - time.monotonic(), 0.0), _shut, (sock,))
        watchdog.start()
        try:
            self._connection.send(frame)
        finally:
            watchdog.cancel()

    def _connect(self, deadline: float) -> None:
        """Open a connection and fetch the spec by ``deadline`` (monotonic seconds)."""
        remaining = deadline - time.monotonic()
        try:
            self._connection = self._closer.enter_context(connect(
                self.url, open_timeout=max(remaining, 1e-3), close_timeout=CLOSE_TIMEOUT_S,
                compression=None, max_size=None, proxy=None,
            ))  # fmt: skip
        except TimeoutError:
            raise ServerTimeoutError(f"policy server {self.url} did not accept a connection "
                                     f"within {remaining:.3g} s") from None  # fmt: skip
        except (OSError, InvalidHandshake, InvalidURI) as err:
            raise ServerConnectionError(f"cannot reach the policy server at {self.url}: "
                                        f"{err}") from None  # fmt: skip
        reply, _ = self._exchange({"op": "spec"}, {}, deadline)
        data = reply.get("spec")
        protocol = data.get("protocol") if isinstance(data, dict) else None
        if protocol != PROTOCOL_VERSION:
            self._drop()
            raise PolicyServerError(f"policy server {self.url} speaks protocol {protocol!r}; "
                                    f"this client speaks {PROTOCOL_VERSION}")  # fmt: skip
        try:
            spec = PolicySpec.from_json(data)
        except (KeyError, TypeError, ValueError) as err:
            self._drop()
            raise PolicyServerError(f"policy server {self.url} sent a policy spec this client "
                                    f"cannot read: {err!r}") from None  # fmt: skip
        if self.spec is not None and spec != self.spec:
            self._drop()
            raise PolicyServerError(
                f"policy server {self.url} now serves another policy ({spec.label}, horizon "
                f"{spec.horizon}, obs {sorted(spec.observations)}) than this client was built "
                f"for ({self.spec.label}, horizon {self.spec.horizon}, obs "
                f"{sorted(self.spec.observations)}): make a new client"
            )
        self.spec = spec

    def _drop(self) -> None:
        self._connection = None
        self._closer.close()


def _shut(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):  # already closed
        sock.shutdown(socket.SHUT_RDWR)
