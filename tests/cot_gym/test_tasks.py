"""The task registry: every task builds, steps and is solved by its expert; names fail clearly."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec

from cot_gym.experts.maze import sample_shortest_path
from cot_gym.tasks import UnknownTaskError, get_task, list_tasks, make_env

ALL_TASKS = [*list_tasks(), "mw-reach"]  # mw-reach: a Meta-World task resolved by name only


def _needs_pusht(name: str) -> None:
    if name == "pusht":
        pytest.importorskip("cot_gym.experts.pusht", reason="push-T expert not built yet")


@pytest.mark.parametrize("name", ALL_TASKS)
def test_task_builds_steps_and_its_expert_solves_one_episode(name):
    _needs_pusht(name)
    spec = get_task(name)
    env = spec.make_env()
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert not spec.is_success(info)
    expert = spec.make_expert(env, seed=0)
    expert.reset(obs, info)
    for _ in range(spec.max_episode_steps):
        action = expert.act(obs)
        assert env.action_space.contains(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert spec.is_success(info), f"{name}: the expert failed seed 0"
    env.close()


def test_unknown_task_error_lists_the_known_tasks():
    with pytest.raises(UnknownTaskError) as err:
        get_task("push-t")
    message = str(err.value)
    assert "push-t" in message
    assert all(name in message for name in list_tasks())


def test_unknown_metaworld_task_lists_the_metaworld_tasks():
    with pytest.raises(UnknownTaskError, match="mw-basketball"):
        get_task("mw-not-a-task")


def test_bad_obs_mode_names_the_modes():
    with pytest.raises(ValueError, match="'state', 'dict'"):
        make_env("fetch-reach", obs_mode="rgb")


@pytest.mark.parametrize(
    ("name", "mode"),
    [
        ("pointmaze-medium", "dict"),
        ("fetch-push", "dict"),
        ("fetch-push", "pixels_agent_pos"),
        ("pointmaze-large", "pixels"),
        ("mw-push", "pixels"),
    ],
)
def test_obs_modes_match_their_spaces(name, mode, request):
    if mode.startswith("pixels"):
        request.getfixturevalue("mujoco_rendering")
    env = make_env(name, obs_mode=mode, width=32, height=24)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    if mode == "dict":
        assert set(obs) >= set(get_task(name).obs_keys)
    if mode.startswith("pixels"):
        image = obs if mode == "pixels" else obs["pixels"]
        assert image.shape == (24, 32, 3) and image.dtype == np.uint8 and image.std() > 0
    env.close()


def test_metaworld_pixels_are_its_render_flipped_upright(mujoco_rendering):
    # The table fills the bottom of the corner camera's view once flipped; Meta-World
    # renders it at the top.
    image = make_env("mw-push", obs_mode="pixels").reset(seed=0)[0].astype(np.float64)
    raw = make_env("mw-push", render_mode="rgb_array", width=84, height=84)
    raw.reset(seed=0)
    np.testing.assert_array_equal(image, raw.render()[::-1])


@pytest.mark.parametrize("name", ["pointmaze-medium", "fetch-pick-place", "mw-door-open"])
def test_env_spec_is_json_and_rebuilds_the_same_env(name):
    # Minari stores env.spec as JSON; Meta-World's own callable entry point cannot be.
    env = make_env(name)
    rebuilt = gym.make(EnvSpec.from_json(env.spec.to_json()))
    np.testing.assert_array_equal(env.reset(seed=3)[0], rebuilt.reset(seed=3)[0])


@pytest.mark.parametrize("name", ["pointmaze-medium", "fetch-push", "mw-pick-place"])
def test_reset_seed_reproduces_the_episode_start(name):
    env = make_env(name)
    first, again, other = (env.reset(seed=s)[0] for s in (7, 7, 8))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


@pytest.mark.parametrize("name", ["pointmaze-medium", "pointmaze-large"])
def test_pointmaze_start_goal_pair_has_two_distinct_shortest_routes(name):
    env = make_env(name)
    env.reset(seed=0)
    maze = env.unwrapped.maze
    start, goal = (
        tuple(maze.cell_xy_to_rowcol(p)) for p in (env.unwrapped.reset_pos, env.unwrapped.goal)
    )
    rng = np.random.default_rng(0)
    paths = {tuple(sample_shortest_path(maze.maze_map, start, goal, rng)) for _ in range(200)}
    assert len({len(p) for p in paths}) == 1  # all shortest
    # Genuinely different routes pass on either side of a wall island: at least 4 cells of
    # one are not on the other (a one-cell tie at a corner does not count).
    cells = [set(p) for p in paths]
    assert max(len(a - b) for a in cells for b in cells) >= 4


def test_agent_settings_pick_an_image_policy_for_pixels():
    spec = get_task("pointmaze-medium")
    assert spec.agent_settings("state")["policy"] == "MlpPolicy"
    assert spec.agent_settings("pixels")["policy"] == "CnnUnetPolicy"
    assert {"horizon", "n_obs_steps", "n_action_steps"} <= set(spec.agent_settings())


def test_pusht_trains_with_its_recipe_and_another_network_with_the_agents_defaults():
    from agents.config import TrainConfig
    from cot_gym.tasks import PUSHT_RECIPE
    from cot_gym.train import TrainSettings, make_agent

    recipe = make_agent(TrainSettings(task="pusht")).config
    assert (recipe.policy, recipe.policy_kwargs) == ("UnetPolicy", {"preset": "small"})
    assert recipe.batch_size == PUSHT_RECIPE["batch_size"]
    assert recipe.learning_rate == PUSHT_RECIPE["learning_rate"]
    mlp = make_agent(TrainSettings(task="pusht", policy="MlpPolicy")).config
    assert (mlp.policy_kwargs, mlp.batch_size, mlp.learning_rate) == (
        {}, TrainConfig.batch_size, TrainConfig.learning_rate,
    )  # fmt: skip
    # Explicit settings win over the recipe; a preset inside policy_kwargs over --preset.
    given = make_agent(TrainSettings(task="pusht", preset="tiny", batch_size=8, learning_rate=0.01))
    assert (given.config.policy_kwargs, given.config.batch_size) == ({"preset": "tiny"}, 8)
    assert given.config.learning_rate == 0.01
    both = TrainSettings(task="pusht", preset="cpu", policy_kwargs={"preset": "tiny"})
    assert make_agent(both).config.policy_kwargs == {"preset": "tiny"}
    # The recipe belongs to the low-dim network: image modes keep the agents' defaults.
    pixels = get_task("pusht").agent_settings("pixels")
    assert pixels["policy"] == "CnnUnetPolicy" and not {"batch_size", "policy_kwargs"} & set(pixels)
    pixels["policy_kwargs"] = {"edited": True}
    assert get_task("pusht").agent_settings()["policy_kwargs"] == {"preset": "small"}


def test_tasks_without_a_recipe_train_the_mlp_at_its_learning_rate():
    from cot_gym.tasks import STATE_LEARNING_RATE
    from cot_gym.train import TrainSettings, make_agent

    config = make_agent(TrainSettings(task="pointmaze-medium")).config
    assert (config.policy, config.learning_rate) == ("MlpPolicy", STATE_LEARNING_RATE)
    unet = make_agent(TrainSettings(task="pointmaze-medium", policy="UnetPolicy")).config
    assert unet.policy_kwargs == {"preset": "cpu"}
