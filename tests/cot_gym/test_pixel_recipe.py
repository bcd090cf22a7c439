"""push-T's image recipe on a CPU: what `cot-gym train --obs pixels_agent_pos` builds."""

from __future__ import annotations

from cot_gym.tasks import PUSHT_PIXEL_CPU_RECIPE, get_task
from cot_gym.train import TrainSettings, make_agent


def test_pusht_pixels_on_a_cpu_train_the_small_cnn_recipe() -> None:
    config = make_agent(TrainSettings(obs_mode="pixels_agent_pos", device="cpu")).config
    assert config.policy == "CnnUnetPolicy"
    assert config.policy_kwargs == {
        "preset": "small", "obs_encoder_kwargs": {"backbone": "small-cnn"},
    }  # fmt: skip
    assert (config.batch_size, config.learning_rate) == (64, 5e-4)
    # Given settings still win over the recipe.
    given = TrainSettings(obs_mode="pixels", device="cpu", preset="tiny", batch_size=8)
    config = make_agent(given).config
    assert (config.policy_kwargs["preset"], config.batch_size) == ("tiny", 8)


def test_the_cpu_recipe_is_not_used_off_the_cpu() -> None:
    # A GPU run keeps Diffusion Policy's ResNet-18 (the agents' defaults).
    settings = get_task("pusht").agent_settings("pixels_agent_pos")
    assert settings["policy"] == "CnnUnetPolicy" and "policy_kwargs" not in settings
    cpu = get_task("pusht").agent_settings("pixels_agent_pos", cpu=True)
    cpu["policy_kwargs"]["edited"] = True  # a copy: the recipe itself is untouched
    assert "edited" not in PUSHT_PIXEL_CPU_RECIPE["policy_kwargs"]
    # Tasks without a CPU image recipe keep the defaults on a CPU too.
    assert "policy_kwargs" not in get_task("fetch-push").agent_settings("pixels", cpu=True)


def test_meta_world_pixels_on_a_cpu_crop_inside_the_suites_frames() -> None:
    # The small CNN with a random crop strictly inside Meta-World's 84x84 frames: a crop of
    # the whole frame would train without augmentation.
    settings = make_agent(TrainSettings(task="mw-push", obs_mode="pixels_agent_pos",
                                        device="cpu")).config  # fmt: skip
    encoder = settings.policy_kwargs["obs_encoder_kwargs"]
    assert encoder["backbone"] == "small-cnn"
    frame = get_task("mw-push").make_env(obs_mode="pixels_agent_pos")
    height, width = frame.observation_space["pixels"].shape[:2]
    frame.close()
    assert encoder["crop_shape"][0] < height and encoder["crop_shape"][1] < width
