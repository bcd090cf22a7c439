"""The policy server's messages, the policy description a client receives, and the errors.

A connection is a sequence of request / reply pairs, each one `cot_gym.serving.encoding`
frame, every request carrying an ``"id"`` its reply repeats:

- ``{"op": "spec"}`` -> ``{"op": "spec", "spec": PolicySpec.to_json()}``: sent first on
  every connection; the client checks :data:`PROTOCOL_VERSION` and the policy's shapes.
- ``{"op": "predict_chunks", "deterministic": bool}`` with arrays ``window/<key>``
  (``(n_obs_steps, *shape)`` or a batch ``(B, n_obs_steps, *shape)`` per flat observation
  key) -> ``{"op": "chunks", "compute_ms": float}`` with the array ``chunks``,
  ``(horizon, A)`` or ``(B, horizon, A)`` float32, in env units; ``compute_ms`` is the time
  the request took on the server (checks and the agent's call), in milliseconds.
- ``{"op": "predict_inpainted", "deterministic": bool, "max_guidance": float}`` with the
  windows and the arrays ``target`` and ``weights`` -> ``{"op": "chunks"}`` likewise.
- ``{"op": "predict_prefixed", "deterministic": bool}`` with the windows and the arrays
  ``prefix`` and ``n_known`` (an int, 0-d, or one per window) -> ``{"op": "chunks"}``
  likewise (an agent trained with ``prefix_rows``).
- Any request may instead get ``{"op": "error", "kind": "invalid_request" | "server_error",
  "message": str}``: the request was refused (bad observation, bad frame), or the policy
  failed on the server.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from agents.common.observations import step_obs_spaces

__all__ = [
    "PROTOCOL_VERSION",
    "ObservationSpec",
    "PolicyRequestError",
    "PolicyServerError",
    "PolicySpec",
    "ServerConnectionError",
    "ServerTimeoutError",
    "ServingError",
    "check_dtypes",
    "split_windows",
    "window_arrays",
]

PROTOCOL_VERSION = 1
#: The prefix of an observation window's arrays in a request (``window/pixels``).
WINDOW_PREFIX = "window/"


class ServingError(Exception):
    """Base of the errors a `cot_gym.serving.PolicyClient` raises."""


class ServerTimeoutError(ServingError, TimeoutError):
    """The server did not answer within the client's timeout."""


class ServerConnectionError(ServingError, ConnectionError):
    """The server cannot be reached, or closed the connection during a request."""


class PolicyRequestError(ServingError, ValueError):
    """The server refused the request (e.g. an observation of the wrong shape or dtype)."""


class PolicyServerError(ServingError, RuntimeError):
    """The policy failed on the server, or the server is not the one the client expects."""


@dataclasses.dataclass(frozen=True)
class ObservationSpec:
    """One flat observation key: its per-step ``shape`` and ``dtype`` (a numpy name, or
    None where the policy takes any integer or float dtype); images must be uint8."""

    shape: tuple[int, ...]
    dtype: str | None
    image: bool


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a client learns of the served policy on connecting.

    Attributes:
        agent: The agent's class name (``CotAgent``, ``DiffusionAgent``).
        label: Method, sampler and NFE, e.g. ``"cot midpoint NFE 2"``.
        horizon: Rows of a chunk.
        n_obs_steps: Frames of an observation window.
        n_action_steps: Rows executed per chunk.
        action_dim: Action size A.
        prefix_rows: Known leading rows the agent was trained to continue
            (``predict_prefixed``; 0: none).
        max_message_bytes: The largest request frame the server accepts.
        observations: Flat observation key (nested keys joined with ``/``, a plain array
            under ``"obs"``) -> its `ObservationSpec`.
        protocol: :data:`PROTOCOL_VERSION` of the server.
    """

    agent: str
    label: str
    horizon: int
    n_obs_steps: int
    n_action_steps: int
    action_dim: int
    prefix_rows: int
    max_message_bytes: int
    observations: dict[str, ObservationSpec]
    protocol: int = PROTOCOL_VERSION

    @classmethod
    def of(cls, agent: Any, label: str, max_message_bytes: int) -> PolicySpec:
        """The spec of a trained `agents.CotAgent` / `agents.DiffusionAgent`."""
        spaces = {}
        if agent.observation_space is not None:
            spaces = step_obs_spaces(
                agent.observation_space, agent.n_obs_steps if agent.chunked else None
            )
        observations = {}
        for key, shape in agent.obs_shapes.items():
            image = key in agent.image_keys
            space = spaces.get(key)
            dtype = "uint8" if image else (None if space is None else space.dtype.name)
            observations[key] = ObservationSpec(tuple(shape), dtype, image)
        return cls(type(agent).__name__, label, agent.horizon, agent.n_obs_steps,
                   agent.n_action_steps, agent.action_dim, agent.config.prefix_rows,
                   max_message_bytes, observations)  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> PolicySpec:
        fields = dict(data)
        fields["observations"] = {
            key: ObservationSpec(tuple(o["shape"]), o["dtype"], o["image"])
            for key, o in fields["observations"].items()
        }
        return cls(**fields)


def window_arrays(windows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flat observation windows as a request's arrays (``window/<key>``)."""
    return {WINDOW_PREFIX + key: value for key, value in windows.items()}


def split_windows(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A request's observation windows by flat key (the inverse of `window_arrays`)."""
    n = len(WINDOW_PREFIX)
    return {name[n:]: value for name, value in arrays.items() if name.startswith(WINDOW_PREFIX)}


def check_dtypes(windows: Mapping[str, np.ndarray], spec: PolicySpec) -> None:
    """Raise unless every window's dtype suits the policy: uint8 images, integer or float
    low-dimensional keys (which the agent casts to float32).

    Keys and shapes are the agent's to check (`agents.common.observations.check_obs`), with
    the messages an in-process call gives.

    Raises:
        ValueError: Naming the key, the dtype expected and the one received.
    """
    for key, value in windows.items():
        expected = spec.observations.get(key)
        if expected is None:
            continue
        if expected.image and value.dtype != np.uint8:
            raise ValueError(
                f"observation {key!r} is an image: the policy expects uint8, got {value.dtype}"
            )
        if not expected.image and value.dtype.kind not in "iuf":
            raise ValueError(
                f"observation {key!r} must be an integer or float array (the policy's space "
                f"is {expected.dtype or 'float'}), got {value.dtype}"
            )
