"""Gymnasium wrappers and runtimes for chunked-action policies."""

from cot_gym.wrappers.action_chunk import ActionChunk
from cot_gym.wrappers.async_chunk import JOINS, AsyncExecution, ChunkScheduler
from cot_gym.wrappers.clock import ControlClock
from cot_gym.wrappers.policy_call import PolicyCallError, PolicyTimeoutError
from cot_gym.wrappers.runtimes import RuntimeStats, SimulatedRuntime, ThreadedRuntime

__all__ = [
    "JOINS",
    "ActionChunk",
    "AsyncExecution",
    "ChunkScheduler",
    "ControlClock",
    "PolicyCallError",
    "PolicyTimeoutError",
    "RuntimeStats",
    "SimulatedRuntime",
    "ThreadedRuntime",
]
