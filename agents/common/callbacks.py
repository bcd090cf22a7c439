"""Training callbacks for offline agents.

Stable-Baselines3's own callbacks work with `CotAgent` / `DiffusionAgent` where they only
need ``model.save`` or ``model.num_timesteps`` (e.g. ``CheckpointCallback``). Its
``EvalCallback`` assumes an online learner with a training env of the same kind as the eval
env; `EvalCallback` here is that callback for agents trained from demonstrations.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.callbacks import EvalCallback as SB3EvalCallback
from stable_baselines3.common.vec_env import VecEnv


class EvalCallback(SB3EvalCallback):
    """Every ``eval_freq`` gradient steps, run the agent in ``eval_env`` and keep the best.

    Runs ``stable_baselines3.common.evaluation.evaluate_policy(agent, eval_env,
    n_eval_episodes, deterministic=deterministic)``, logs ``eval/mean_reward``,
    ``eval/mean_ep_length`` (and ``eval/success_rate`` when the env reports ``is_success``),
    and when the mean reward is a new best saves the agent to
    ``best_model_save_path/best_model.zip`` (atomically, via ``agent.save``) and triggers
    ``callback_on_new_best``. To stop on a reward threshold, pass SB3's callback::

        EvalCallback(env, callback_on_new_best=StopTrainingOnRewardThreshold(-5.0), ...)

    The eval env may be a raw env (the agent then acts one step at a time, keeping its own
    observation history) or one whose action is a whole chunk (`cot_gym.wrappers.ActionChunk`);
    during each evaluation the agent takes the eval env's spaces, so ``agent.set_env`` is not
    needed, and its own env and spaces are restored afterwards. ``best_model.zip`` keeps the
    eval env's spaces, so it predicts the way it was evaluated.

    Args:
        eval_env: the env (or VecEnv) to evaluate in; a plain env is wrapped in a DummyVecEnv.
        callback_on_new_best: called when the mean reward improves (e.g. to stop training).
        callback_after_eval: called after every evaluation.
        n_eval_episodes: episodes per evaluation (over all envs of ``eval_env``).
        eval_freq: evaluate every this many gradient steps (calls of the callback).
        log_path: folder for ``evaluations.npz`` (rewards and lengths of every evaluation).
        best_model_save_path: folder for ``best_model.zip``; ``None`` saves nothing.
        deterministic: evaluate with ``deterministic=True`` (fixed initial noise).
        render: render the eval env.
        verbose: 0 silent, 1 print each evaluation.
        warn: let ``evaluate_policy`` warn when the env has no ``Monitor`` wrapper.
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 1000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
    ) -> None:
        if not isinstance(eval_freq, int) or eval_freq < 1:
            raise ValueError(f"eval_freq must be an integer >= 1, got {eval_freq!r}")
        if not isinstance(n_eval_episodes, int) or n_eval_episodes < 1:
            raise ValueError(f"n_eval_episodes must be an integer >= 1, got {n_eval_episodes!r}")
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )

    def _init_callback(self) -> None:
        # SB3's version asks for the training env (``model.get_env()``, None for an agent
        # trained from demonstrations) only to warn when it differs from the eval env; check
        # instead, before the first evaluation, that the agent can act in the eval env.
        with self._eval_spaces():
            agent = self.model
            shapes = {key: box.shape for key, box in agent._step_obs_spaces().items()}
            if shapes != agent.obs_shapes:
                raise ValueError(
                    f"eval env observations {shapes} do not match the agent's {agent.obs_shapes}"
                )
            if agent.action_space.shape[-1] != agent.action_dim:
                raise ValueError(
                    f"eval env actions have dim {agent.action_space.shape[-1]}, the agent's "
                    f"{agent.action_dim}"
                )
        if self.best_model_save_path is not None:
            os.makedirs(self.best_model_save_path, exist_ok=True)
        if self.log_path is not None:
            os.makedirs(os.path.dirname(self.log_path), exist_ok=True)
        if self.callback_on_new_best is not None:
            self.callback_on_new_best.init_callback(self.model)

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq:
            return True
        with self._eval_spaces():
            return super()._on_step()

    @contextmanager
    def _eval_spaces(self) -> Iterator[None]:
        """Give the agent the eval env's spaces (chunked or per-step predict), then restore."""
        agent = self.model
        saved = agent.env, agent.observation_space, agent.action_space
        try:
            agent.set_env(self.eval_env)
            yield
        finally:
            agent.env, agent.observation_space, agent.action_space = saved
