"""cot-gym: the Gymnasium side (environments, experts, demo collection, wrappers, evaluation)."""

from gymnasium.envs.registration import register, registry

# Importing the package makes the environments available to `gymnasium.make`.
if "cot_gym/PushT-v0" not in registry:
    register(
        id="cot_gym/PushT-v0",
        entry_point="cot_gym.envs.pusht:PushTEnv",
        max_episode_steps=300,
        kwargs={"obs_type": "state"},
    )
