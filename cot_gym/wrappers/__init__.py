"""Gymnasium wrappers for chunked-action policies."""

from cot_gym.wrappers.action_chunk import ActionChunk

__all__ = ["ActionChunk"]
