"""Evaluate an SB3-style policy on seeded episodes, vectorised over subprocesses.

>>> from cot_gym.evaluate import evaluate
>>> result = evaluate(agent, "pointmaze-medium", n_episodes=50, n_envs=2)
>>> print(result.table()); result.save_json("eval.json")

Each episode i runs from ``reset(seed=seeds[i])`` and its result depends only on that seed
and the policy, not on which sub-env ran it or on ``n_envs``: a vectorised run gives the
same per-seed results as a sequential one (for a policy whose action for one env does not
depend on the other rows of the batch, as with ``deterministic=True``). The trajectories
whose variance is reported are the actions the envs received: a chunk env (``ActionChunk``)
reports them in ``info["executed_actions"]``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from cot_gym.eval_results import EpisodeResult, EvalResult, results_table
from cot_gym.suites.rendering import render_frame
from cot_gym.tasks import TaskSpec, default_is_success, get_task
from cot_gym.trajectory_variance import normalize_actions, trajectory_variance
from cot_gym.wrappers.async_chunk import AsyncExecution
from cot_gym.wrappers.runtimes import SimulatedRuntime

__all__ = ["EpisodeResult", "EvalResult", "Policy", "evaluate", "results_table"]


class Policy(Protocol):
    """Anything with Stable-Baselines3's ``predict``: ``CotAgent``, SB3 models, adapters."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]: ...


def evaluate(
    policy: Policy,
    task: str | TaskSpec | Callable[[], gym.Env],
    n_episodes: int = 50,
    seeds: Sequence[int] | None = None,
    n_envs: int = 2,
    *,
    obs_mode: str | None = None,
    deterministic: bool = False,
    success_fn: Callable[[dict[str, Any]], bool] | None = None,
    score_name: str | None = None,
    video_path: str | Path | None = None,
    n_video_episodes: int = 3,
    video_fps: int = 10,
    tv_max_iter: int = 50,
    vectorization: str = "async",
    context: str | None = "forkserver",
    name: str | None = None,
    delay: int | str | None = None,
    execution: AsyncExecution | None = None,
    control_hz: float | None = None,
    weak_policy: Any = None,
) -> EvalResult:
    """Run one episode per seed with ``policy`` and summarise them.

    Args:
        policy: Has SB3's ``predict(obs, state, episode_start, deterministic)``; it gets the
            batched observations of all ``n_envs`` sub-envs and ``episode_start`` true for
            those just reset (so it can clear per-env history kept in ``state``).
        task: A registry name, a `TaskSpec`, or a zero-argument env factory (e.g. one
            returning an ``ActionChunk``-wrapped env; it must pickle for subprocesses).
        n_episodes: Episodes to run; ignored when ``seeds`` is given.
        seeds: One reset seed per episode (default ``0 .. n_episodes - 1``).
        n_envs: Sub-envs stepped in parallel (1: sequential, in this process).
        obs_mode: The task's observation mode (registry tasks only).
        deterministic: Passed to ``predict``; the default, False, draws fresh (seeded) noise
            for every chunk, as Diffusion Policy evaluates.
        success_fn: ``info -> bool`` for a successful step; default: the task's rule, or
            `cot_gym.tasks.default_is_success` for a factory.
        score_name: An ``info`` entry whose per-episode max is reported (default: the task's
            ``score_key``, e.g. push-T's ``"coverage"``).
        video_path: If given, the first ``n_video_episodes`` episodes are rendered
            (``env.render()`` frames after every step) and written there; ``.gif`` needs
            only Pillow, ``.mp4`` needs ``imageio-ffmpeg``.
        n_video_episodes: Episodes in the video.
        video_fps: Frames per second of the video.
        tv_max_iter: DBA iterations for the trajectory variance; 0 skips it (None in the
            result: its first call in a process compiles the DTW code, minutes on a CPU).
        vectorization: ``"async"`` (subprocesses, one per sub-env) or ``"sync"``.
        context: Multiprocessing start method of the subprocesses. The default,
            ``"forkserver"``, starts them clean: a forked child inherits the parent's OpenGL
            (MuJoCo rendering) and OpenMP (torch) state and can hang on its first render.
        name: The label of the result (default: the task name, or the factory's name).
        delay: None (the default): synchronous, the env waits for every ``predict``. Else
            the env keeps stepping while a chunk is computed (`cot_gym.wrappers.runtimes`):
            an int is the delay in control steps (deterministic for a fixed seed list;
            0 with the default ``execution`` gives the synchronous result exactly), and
            ``"measured"`` converts each call's wall time at ``control_hz``. The policy
            must return chunks from windows (``predict_chunks``, as `agents.CotAgent`) and
            the env must be the raw one (one action per step).
        execution: With ``delay``: how chunks are requested and joined
            (`cot_gym.wrappers.AsyncExecution`; default: ``join="switch"``).
        control_hz: Control steps per second for ``delay="measured"`` (default: the
            task's ``control_hz``).
        weak_policy: With ``delay`` and ``execution.join="bid"``: Bidirectional Decoding's
            weak policy (`cot_gym.wrappers.SimulatedRuntime`).

    Raises:
        ValueError: If ``policy.predict`` returns NaN or inf (or not one action per
            sub-env): no score is computed from such a run.
    """
    for label, value in (("n_episodes", n_episodes), ("n_envs", n_envs)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
            raise ValueError(f"{label} must be an integer >= 1, got {value!r}")
    seeds = list(range(n_episodes)) if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise ValueError("nothing to evaluate: no seeds / n_episodes = 0")
    if n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs}")
    if vectorization not in ("async", "sync"):
        raise ValueError(f"vectorization must be 'async' or 'sync', got {vectorization!r}")
    record = video_path is not None and n_video_episodes > 0
    runtime = None
    if delay is not None:
        if isinstance(task, TaskSpec | str) and control_hz is None:
            control_hz = (get_task(task) if isinstance(task, str) else task).control_hz
        policy = runtime = SimulatedRuntime(
            policy, delay, execution, control_hz, weak_policy=weak_policy
        )
    elif execution is not None or weak_policy is not None:
        raise ValueError("execution and weak_policy apply to asynchronous runs: give a delay too")
    factory, success_fn, score_name, name = _resolve_task(
        task, obs_mode, record, success_fn, score_name, name
    )
    envs = _vector_env(factory, min(n_envs, len(seeds)), vectorization, context)
    try:
        if runtime is not None and len(envs.single_action_space.shape) != 1:
            raise ValueError(
                "delay needs the raw env (one action per step), got the action space "
                f"{envs.single_action_space}: pass the task, not an ActionChunk-wrapped env"
            )
        run = _Rollouts(envs, policy, seeds, success_fn, score_name, deterministic, record,
                        n_video_episodes)  # fmt: skip
        start = time.perf_counter()
        run.run()
        wall_s = time.perf_counter() - start
    finally:
        envs.close()
    if record:
        video_path = str(_write_video(video_path, run.video_frames(), video_fps))
    result = _summarise(
        run, envs, name, score_name, wall_s, tv_max_iter, video_path if record else None
    )
    if runtime is None:
        return result
    return dataclasses.replace(result, realtime=realtime_record(runtime))


def realtime_record(runtime: SimulatedRuntime) -> dict[str, Any]:
    """What an asynchronous evaluation used: its delay setting, joining (and ``bid``'s weak
    policy: its type and training steps), and every chunk call's latency (ms) and delay
    (control steps)."""
    execution, weak = runtime.execution, runtime.weak_policy
    return {
        "delay": runtime.delay,
        "control_hz": runtime.control_hz,
        "execution": dataclasses.asdict(execution),
        "weak_policy": None
        if weak is None
        else {"type": type(weak).__name__, "steps": getattr(weak, "num_timesteps", None)},
        "latencies_ms": [round(v, 3) for v in runtime.latencies_ms],
        "delays": list(runtime.delays),
    }


def _resolve_task(
    task: str | TaskSpec | Callable[[], gym.Env],
    obs_mode: str | None,
    record: bool,
    success_fn: Callable[[dict[str, Any]], bool] | None,
    score_name: str | None,
    name: str | None,
) -> tuple[Callable[[], gym.Env], Callable[[dict[str, Any]], bool], str | None, str]:
    """The env factory, success rule, score name and label of ``task``."""
    if isinstance(task, str):
        task = get_task(task)
    if isinstance(task, TaskSpec):
        factory = task.env_factory(obs_mode, render_mode="rgb_array" if record else None)
        return (
            factory,
            success_fn or task.is_success,
            score_name or task.score_key,
            name or task.name,
        )
    if callable(task):
        if obs_mode is not None:
            raise ValueError("obs_mode applies to registry tasks; build it into the env factory")
        return (
            task,
            success_fn or default_is_success,
            score_name,
            name or getattr(task, "__name__", "env"),
        )
    raise TypeError(f"task must be a task name, a TaskSpec or an env factory, got {task!r}")


def _vector_env(
    factory: Callable[[], gym.Env], n_envs: int, vectorization: str, context: str | None
) -> gym.vector.VectorEnv:
    if vectorization == "async" and n_envs > 1:
        return AsyncVectorEnv(
            [factory] * n_envs, autoreset_mode=AutoresetMode.DISABLED, context=context
        )
    return SyncVectorEnv([factory] * n_envs, autoreset_mode=AutoresetMode.DISABLED)


def _summarise(
    run: _Rollouts,
    envs: gym.vector.VectorEnv,
    name: str,
    score_name: str | None,
    wall_s: float,
    tv_max_iter: int,
    video_path: str | None,
) -> EvalResult:
    episodes = tuple(run.results[i] for i in range(len(run.seeds)))
    low, high = _action_bounds(envs.single_action_space)
    trajectories = [normalize_actions(a, low, high) for a in run.actions]
    measure_tv = len(trajectories) > 1 and tv_max_iter > 0
    tv = trajectory_variance(trajectories, tv_max_iter) if measure_tv else None
    call_ms, step_ms = np.array(run.call_ms), np.array(run.step_ms)
    return EvalResult(
        task=name,
        n_episodes=len(episodes),
        success_rate=float(np.mean([e.success for e in episodes])),
        mean_max_reward=float(np.mean([e.max_reward for e in episodes])),
        mean_length=float(np.mean([e.length for e in episodes])),
        trajectory_variance=tv,
        predict_ms_median=float(np.median(call_ms)),
        predict_ms_p95=float(np.percentile(call_ms, 95)),
        predict_ms_per_env_step_median=float(np.median(step_ms)),
        predict_ms_per_env_step_p95=float(np.percentile(step_ms, 95)),
        predict_batch_size=envs.num_envs,
        wall_s=wall_s,
        score_name=score_name,
        mean_score=_mean_or_none([e.score for e in episodes]),
        video_path=video_path,
        episodes=episodes,
    )


class _Rollouts:
    """The episode loop: hands seeds to sub-envs as they free up and records each episode.

    Sub-envs never auto-reset; a finished one is reset with the next seed. Once the seeds
    run out, finished sub-envs replay a seed as padding (the vector env steps all of them
    together) and their results are dropped.
    """

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        policy: Policy,
        seeds: list[int],
        success_fn: Callable[[dict[str, Any]], bool],
        score_name: str | None,
        deterministic: bool,
        record: bool,
        n_video_episodes: int,
    ):
        self.envs, self.policy, self.seeds = envs, policy, seeds
        self.success_fn, self.score_name, self.deterministic = success_fn, score_name, deterministic
        self.n_record = n_video_episodes if record else 0
        self.results: dict[int, EpisodeResult] = {}
        self.actions: list[np.ndarray] = [np.zeros((0, 0))] * len(seeds)
        self.frames: dict[int, list[np.ndarray]] = {}
        self.call_ms: list[float] = []
        self.step_ms: list[float] = []
        self._next = 0
        self._episode: list[int | None] = [None] * envs.num_envs
        self._stats: list[dict[str, Any]] = [{} for _ in range(envs.num_envs)]

    def _assign(self, slot: int) -> int:
        """Give ``slot`` the next episode (or padding) and return the seed to reset it with."""
        if self._next < len(self.seeds):
            self._episode[slot], self._next = self._next, self._next + 1
            seed = self.seeds[self._episode[slot]]
        else:
            self._episode[slot], seed = None, self.seeds[-1]
        self._stats[slot] = {"reward": 0.0, "max_reward": -np.inf, "score": -np.inf,
                             "success": False, "actions": []}  # fmt: skip
        return seed

    def run(self) -> None:
        n = self.envs.num_envs
        obs, _ = self.envs.reset(seed=[self._assign(i) for i in range(n)])
        episode_start = np.ones(n, dtype=bool)
        state = None
        self._record_frames(np.ones(n, dtype=bool))
        while any(e is not None for e in self._episode):
            start = time.perf_counter()
            actions, state = self.policy.predict(
                obs, state=state, episode_start=episode_start, deterministic=self.deterministic
            )
            elapsed_ms = 1e3 * (time.perf_counter() - start)
            actions = self._checked(actions)
            obs, rewards, terminated, truncated, infos = self.envs.step(actions)
            done = terminated | truncated
            env_steps = 0
            for i in range(n):
                info = _info_at(infos, i)
                executed = self._executed(actions[i], info)
                env_steps += len(executed)
                if self._episode[i] is not None:
                    self._update(i, executed, float(rewards[i]), info)
                    if done[i]:
                        self._finish(i)
            self.call_ms.append(elapsed_ms)
            self.step_ms.append(elapsed_ms / max(env_steps, 1))
            self._record_frames(np.ones(n, dtype=bool))
            episode_start = done.copy()
            if done.any():
                reset_seeds = [self._assign(i) if done[i] else None for i in range(n)]
                obs, _ = self.envs.reset(seed=reset_seeds, options={"reset_mask": done.copy()})
                self._record_frames(done)

    def _checked(self, actions: Any) -> np.ndarray:
        """``predict``'s actions as an array, one row per sub-env, all finite numbers."""
        actions = np.asarray(actions)
        n = self.envs.num_envs
        if actions.dtype.kind not in "biuf" or actions.ndim == 0 or actions.shape[0] != n:
            raise ValueError(
                f"policy.predict must return one numeric action per sub-env, (n_envs={n}, ...),"
                f" got an array of shape {actions.shape} and dtype {actions.dtype}"
            )
        bad = ~np.isfinite(actions.reshape(n, -1)).all(axis=1)
        if bad.any():
            slots = np.flatnonzero(bad).tolist()
            seeds = [self.seeds[e] for e in (self._episode[i] for i in slots) if e is not None]
            raise ValueError(
                f"policy.predict returned NaN or inf actions for sub-env(s) {slots} (episode "
                f"seeds {seeds}); a policy must return finite actions, no score is reported"
            )
        return actions

    @staticmethod
    def _executed(action: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """The ``(k, act_dim)`` env actions one vector step executed in a sub-env."""
        if "executed_actions" in info:
            executed = np.asarray(info["executed_actions"], dtype=np.float64)
            return executed.reshape(-1, action.shape[-1])
        if action.ndim == 1:
            return action[None].astype(np.float64)
        raise ValueError(
            "a chunk env must report the actions it ran in info['executed_actions'] "
            "(cot_gym.wrappers.ActionChunk does)"
        )

    def _update(self, slot: int, executed: np.ndarray, reward: float, info: dict[str, Any]) -> None:
        s = self._stats[slot]
        s["actions"].append(executed)
        s["reward"] += reward
        s["max_reward"] = max(s["max_reward"], float(info.get("reward_max", reward)))
        if self.score_name is not None and self.score_name in info:
            s["score"] = max(s["score"], float(info[self.score_name]))
        s["success"] = s["success"] or self.success_fn(info)

    def _finish(self, slot: int) -> None:
        episode, s = self._episode[slot], self._stats[slot]
        actions = np.concatenate(s["actions"])
        self.actions[episode] = actions
        self.results[episode] = EpisodeResult(
            seed=self.seeds[episode],
            success=bool(s["success"]),
            length=len(actions),
            total_reward=s["reward"],
            max_reward=s["max_reward"],
            score=s["score"] if np.isfinite(s["score"]) else None,
        )

    def _record_frames(self, mask: np.ndarray) -> None:
        slots = [i for i in range(len(mask)) if mask[i] and _below(self._episode[i], self.n_record)]
        if not slots:
            return
        if isinstance(self.envs, gym.vector.SyncVectorEnv):
            # Render only the recorded envs: a frame costs more than a step.
            frames = {i: render_frame(self.envs.envs[i]) for i in slots}
        else:
            frames = dict(enumerate(self.envs.call("render")))
        for i in slots:
            self.frames.setdefault(self._episode[i], []).append(np.asarray(frames[i]))

    def video_frames(self) -> list[np.ndarray]:
        return [f for episode in sorted(self.frames) for f in self.frames[episode]]


def _mean_or_none(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def _below(episode: int | None, limit: int) -> bool:
    return episode is not None and episode < limit


def _info_at(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s entries of a vector env's batched ``info`` dict."""
    out = {}
    for key, value in infos.items():
        if key.startswith("_"):
            continue
        mask = infos.get(f"_{key}")
        if mask is not None and not mask[i]:
            continue
        out[key] = _info_at(value, i) if isinstance(value, dict) else value[i]
    return out


def _action_bounds(space: gym.Space) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension ``(low, high)`` of an action Box, or of one row of a chunk Box."""
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"trajectory variance needs a Box action space, got {space}")
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    return low.reshape(-1, low.shape[-1])[0], high.reshape(-1, high.shape[-1])[0]


def _write_video(path: str | Path, frames: list[np.ndarray], fps: int) -> Path:
    import imageio.v3 as iio
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        # Pillow's default RGB -> palette conversion (median cut) costs ~0.1 s a 680x680
        # push-T frame, most of a quickstart GIF's time; the fast octree one, a fifth of that.
        images = [
            Image.fromarray(f).quantize(256, method=Image.Quantize.FASTOCTREE) for f in frames
        ]
        images[0].save(path, save_all=True, append_images=images[1:], duration=1000 / fps, loop=0)
    else:
        try:
            iio.imwrite(path, np.stack(frames), fps=fps)
        except (ImportError, OSError, ValueError) as err:
            raise RuntimeError(
                f"writing {path.suffix} video needs imageio-ffmpeg ({err}); use a .gif path"
            ) from err
    return path
