"""Custom environments, registered with Gymnasium when this module is imported.

The registration lives here rather than in :mod:`cot_gym`'s ``__init__`` so that importing any
env-building module registers the ids: a spawned worker that unpickles ``cot_gym.tasks`` gets
them even where a ``cot_gym`` directory earlier on ``sys.path`` (a test tree's) shadows the
package's ``__init__``.
"""

from gymnasium.envs.registration import register, registry

from cot_gym.envs.pusht import PushTEnv

if "cot_gym/PushT-v0" not in registry:
    register(
        id="cot_gym/PushT-v0",
        entry_point="cot_gym.envs.pusht:PushTEnv",
        max_episode_steps=300,
        kwargs={"obs_type": "state"},
    )

__all__ = ["PushTEnv"]
