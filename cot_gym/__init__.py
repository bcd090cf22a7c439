"""cot-gym: the Gymnasium side (environments, experts, demo collection, wrappers, evaluation)."""

# Importing the package makes the environments available to `gymnasium.make`.
import cot_gym.envs  # noqa: F401
