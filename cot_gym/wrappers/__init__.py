"""Gymnasium wrappers and runtimes for chunked-action policies."""

from cot_gym.wrappers.action_chunk import ActionChunk
from cot_gym.wrappers.async_chunk import JOINS, AsyncExecution, ChunkScheduler
from cot_gym.wrappers.runtimes import SimulatedRuntime, ThreadedRuntime

__all__ = [
    "JOINS",
    "ActionChunk",
    "AsyncExecution",
    "ChunkScheduler",
    "SimulatedRuntime",
    "ThreadedRuntime",
]
