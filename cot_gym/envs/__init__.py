"""Custom environments; importing :mod:`cot_gym` registers them with Gymnasium."""

from cot_gym.envs.pusht import PushTEnv

__all__ = ["PushTEnv"]
