"""A policy served across processes and machines: `PolicyServer` (``cot-gym serve``) holds
the agent, `PolicyClient` is a `cot_gym.wrappers.runtimes.ChunkSource` that the runtimes and
`cot_gym.evaluate.evaluate` use as they use an agent. Transport: websockets; wire format:
`cot_gym.serving.encoding`; messages and errors: `cot_gym.serving.protocol`."""

from cot_gym.serving.client import PolicyClient
from cot_gym.serving.protocol import (
    PolicyRequestError,
    PolicyServerError,
    PolicySpec,
    ServerConnectionError,
    ServerTimeoutError,
    ServingError,
)
from cot_gym.serving.server import DEFAULT_PORT, PolicyServer

__all__ = [
    "DEFAULT_PORT",
    "PolicyClient",
    "PolicyRequestError",
    "PolicyServer",
    "PolicyServerError",
    "PolicySpec",
    "ServerConnectionError",
    "ServerTimeoutError",
    "ServingError",
]
