"""``predict``: observations in, actions (or whole chunks) out, Stable-Baselines3 style.

With ``agent.fast_predict`` (the default) a fixed-NFE sampler runs as one graph, built on the
first `predict` of each (solver, NFE, batch size) and kept until one of those, the network or
the normalisers change; ``agent.fast_predict = False`` runs the eager path. The graph runs on
``agent.predict_backend``:

- ``"auto"`` (default): ``"onnxruntime"`` on the CPU, where it is the fastest path, provided its
  first result for each graph equals the eager sampler's within `AUTO_ONNX_TOLERANCE`
  normalised action units (checked when the graph is built; otherwise ``"torchscript"``, with
  a warning); ``"torchscript"`` on other devices. Seeded predictions are reproducible per
  backend, not across them.
- ``"torchscript"``: the sampler traced to one TorchScript graph
  (`agents.common.inference`), sharing the live weights; its results equal the eager path's
  bit for bit. Image policies on the CPU run it frozen and optimised for inference
  (`agents.common.inference.freeze_for_cpu`: oneDNN convolutions for the ResNet encoder),
  a copy of the weights rebuilt when they change, equal to the eager path within 1e-5.
- ``"onnxruntime"`` (CPU): the same graph exported to ONNX and run by
  ONNX Runtime (`agents.common.onnx_runtime`), faster on the U-Nets at batch 1; equal
  to the eager path within float rounding (1e-5), rebuilt when the weights change.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from agents.chunking import executed_rows
from agents.common.inference import (
    ChunkSampler,
    check_exportable,
    example_inputs,
    example_prefix,
    export_policy,
    freeze_for_cpu,
    policy_metadata,
    trace_sampler,
)
from agents.common.observations import check_obs, flatten_obs, normalize_obs
from agents.common.onnx_runtime import (
    OnnxSampler,
    export_onnx,
    onnx_bytes,
    require_onnx,
    weight_tensors,
    weights_version,
)
from agents.common.predict_state import PredictState, check_predict_inputs
from agents.common.resize import resize_observation
from agents.common.threads import PREDICT_THREADS, predict_threads_for, torch_threads
from agents.guidance import MAX_GUIDANCE
from agents.policies import ChunkPolicy

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent


#: Where the fast path's graph runs (see the module docstring).
PREDICT_BACKENDS = ("auto", "torchscript", "onnxruntime")

#: How far ``"auto"`` lets ONNX Runtime's first chunks stray from the eager sampler's, in
#: normalised action units (the demos' action range spans 2): 1e-3 is 0.05 % of the range,
#: far below any controller's resolution, and above float32 rounding through a deep network.
AUTO_ONNX_TOLERANCE = 1e-3

#: Suffixes `PredictionMixin.export` writes: TorchScript ones, then ONNX.
TORCHSCRIPT_SUFFIXES = (".pt", ".pth", ".torchscript")
EXPORT_SUFFIXES = (*TORCHSCRIPT_SUFFIXES, ".onnx")


@dataclass
class _FastSampler:
    """A `ChunkSampler` graph, what it was built from, and the NFE one call spends."""

    graph: Callable[[dict[str, torch.Tensor], torch.Tensor], torch.Tensor]
    built_from: tuple[Any, ...]
    nfe: int | None
    #: For a graph holding a copy of the weights: the tensors copied and their version then.
    weights: list[torch.Tensor] | None = None
    version: int | None = None

    @classmethod
    def holding_copy(
        cls, graph: Callable[..., Any], built_from: tuple[Any, ...], agent: Any, model: Any
    ) -> _FastSampler:
        """A graph that copied ``model``'s weights: their tensors and version as of now."""
        weights = weight_tensors(model)
        nfe = getattr(agent, "last_nfe", None)
        return cls(graph, built_from, nfe, weights, weights_version(weights))


def onnxruntime_available() -> bool:
    """Whether ONNX Runtime and the ONNX exporter's ``onnx`` package can be imported."""
    try:
        require_onnx()
    except ImportError:
        return False
    return True


def _agrees(
    agent: BaseAgent,
    graph: OnnxSampler,
    sampler: ChunkSampler,
    obs: dict[str, torch.Tensor],
    noise: torch.Tensor,
    prefixed: tuple[torch.Tensor, ...] = (),
) -> bool:
    """Whether the ONNX graph's chunks match the eager sampler's on these inputs.

    Compared in normalised action units, so the test means the same for actions in metres or
    in pixels.
    """
    with torch.no_grad():
        eager = sampler(obs, noise, *prefixed).cpu().numpy()
    fast = graph(
        {k: v.cpu().numpy() for k, v in obs.items()},
        noise.cpu().numpy(),
        *(t.cpu().numpy() for t in prefixed),
    )
    normalize = agent.action_normalizer.normalize
    return bool(np.max(np.abs(normalize(fast) - normalize(eager))) <= AUTO_ONNX_TOLERANCE)


class PredictionMixin:
    """`predict` and the chunk sampler behind it; mixed into `BaseAgent`."""

    #: Run a fixed-NFE sampler as one traced graph (see the module docstring).
    fast_predict: bool = True
    #: Where the fast path runs: "auto", "torchscript" or "onnxruntime" (module docstring).
    predict_backend: str = "auto"
    #: Threads `predict` runs with: ``"auto"`` (per network), a count, or None (torch's
    #: setting); see `agents.common.threads`. Torch's threads are only ever lowered to it.
    predict_threads: int | str | None = PREDICT_THREADS

    @property
    def resolved_predict_backend(self: BaseAgent) -> str:
        """The backend the fast path runs on now: ``predict_backend`` with ``"auto"`` decided."""
        backend = self.predict_backend
        if backend not in PREDICT_BACKENDS:
            raise ValueError(f"predict_backend must be one of {PREDICT_BACKENDS}, got {backend!r}")
        if backend == "auto":
            on_cpu = self.device.type == "cpu"
            exact = not getattr(self, "_onnx_inexact", False)
            return "onnxruntime" if on_cpu and exact and onnxruntime_available() else "torchscript"
        if backend == "onnxruntime" and self.device.type != "cpu":
            raise ValueError(
                f"predict_backend 'onnxruntime' runs on the CPU; this agent is on {self.device}"
                " (use 'torchscript', or load the agent with device='cpu')"
            )
        return backend

    @property
    def inference_model(self: BaseAgent) -> ChunkPolicy:
        """The EMA network when EMA is on, else the trained one (in eval mode)."""
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        model = self.ema.averaged if self.ema is not None else self.policy
        # eval() walks every submodule: on a U-Net that costs as much as a forward.
        return model.eval() if model.training else model

    def predict(
        self: BaseAgent,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PredictState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PredictState | None]:
        """Actions for observations, Stable-Baselines3's signature and batching rules.

        On raw env observations (one step, ``(*obs_shape)`` or ``(n_envs, *obs_shape)``) the
        agent keeps each env's observation history and queued actions in ``state`` (reset
        where ``episode_start`` is true) and returns one action per env: ``(A,)`` or
        ``(n_envs, A)``. After ``set_env`` with a chunk env (`ActionChunk`) it takes obs
        windows ``(n_obs_steps, *obs_shape)`` (optionally batched) and returns whole chunks
        ``(horizon, A)`` (or ``(n_envs, horizon, A)``) in env units.

        Args:
            observation: As above; an array or a (nested) dict of arrays.
            state: What the previous call returned (raw observations only).
            episode_start: Per env, whether its episode just began.
            deterministic: Draw the initial noise from a fixed generator: the same
                observation always gives the same action.

        Returns:
            The actions (or chunks) and the state to pass to the next call.
        """
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        window = self.n_obs_steps if self.chunked else None
        obs, batched = self._check_obs(observation, window)
        if self.chunked:
            chunks = self._predict_chunks(obs, deterministic)
            return (chunks if batched else chunks[0]), state
        n_envs = next(iter(obs.values())).shape[0]
        state, starts = check_predict_inputs(state, episode_start, n_envs)
        if state is None:
            state = PredictState.empty(n_envs, self.n_obs_steps)
        for i in range(n_envs):
            if starts[i]:
                state.reset(i)
            state.push_observation(i, {k: v[i] for k, v in obs.items()})
        need = [i for i in range(n_envs) if not state.action_queue[i]]
        if need:
            windows = {k: np.stack([state.window(i)[k] for i in need]) for k in obs}
            chunks = self._predict_chunks(windows, deterministic)
            for row, i in enumerate(need):
                rows = executed_rows(chunks[row], self.n_obs_steps, self.n_action_steps)
                state.action_queue[i].extend(rows)
        actions = np.stack([state.action_queue[i].popleft() for i in range(n_envs)])
        return (actions if batched else actions[0]), state

    def seed_noise(self: BaseAgent, seed: int | None = None) -> None:
        """Restart the noise stream of `predict` (``deterministic=False``), `predict_chunks`,
        `predict_prefixed` and `predict_inpainted` from ``seed`` (None: the agent's own
        ``seed``): what follows no longer depends on what was predicted before."""
        self._predict_rng.manual_seed(self.seed if seed is None else int(seed))

    def predict_chunks(
        self: BaseAgent, windows: np.ndarray | dict[str, np.ndarray], deterministic: bool = False
    ) -> np.ndarray:
        """Whole chunks for observation windows, whatever env the agent was given.

        Args:
            windows: ``(n_obs_steps, *obs_shape)`` or a batch ``(B, n_obs_steps, ...)``
                (per key for dict observations), oldest frame first, in env units.
            deterministic: As in `predict`.

        Returns:
            ``(horizon, A)`` or ``(B, horizon, A)`` chunks in env units, aligned as in
            `agents.chunking` (row ``n_obs_steps - 1`` is the action for the window's last step).
        """
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        obs, batched = self._check_obs(windows, self.n_obs_steps)
        chunks = self._predict_chunks(obs, deterministic)
        return chunks if batched else chunks[0]

    def predict_inpainted(
        self: BaseAgent,
        windows: np.ndarray | dict[str, np.ndarray],
        target: np.ndarray,
        weights: np.ndarray,
        deterministic: bool = False,
        max_guidance: float = MAX_GUIDANCE,
    ) -> np.ndarray:
        """Chunks that agree with ``target`` where ``weights`` is high (Real-Time Chunking).

        The agent's own sampler (solver and NFE, or DDIM steps) runs with the training-free
        inpainting guidance of `agents.guidance`, eagerly (it needs gradients with respect
        to the sample): each network call costs a forward and a backward pass.

        Args:
            windows: Observation windows, as `predict_chunks` takes them (batch B or none).
            target: ``(horizon, A)`` or ``(B, horizon, A)`` rows to agree with, env units.
            weights: ``(horizon,)`` or ``(B, horizon)`` in [0, 1]: 1 freezes a row, 0 leaves
                it free.
            deterministic: As in `predict`.
            max_guidance: The cap on the guidance weight (RTC's beta).

        Returns:
            Chunks in env units, batched as ``windows``.
        """
        obs, batched, target_n = self._windows_and_target(windows, target)
        shape = tuple(target_n.shape)
        weights = np.asarray(weights, dtype=np.float32)
        if weights.shape not in ((self.horizon,), shape[:2]):
            raise ValueError(f"weights must be ({self.horizon},) or {shape[:2]}, got "
                             f"{weights.shape}")  # fmt: skip
        if not ((weights >= 0) & (weights <= 1)).all():
            raise ValueError(
                f"weights must be in [0, 1], got values in [{weights.min()}, {weights.max()}]"
            )
        model = self.inference_model
        noise = self._initial_noise(shape[0], deterministic)
        weights_t = torch.as_tensor(np.broadcast_to(weights, shape[:2]).copy(), device=self.device)
        with torch_threads(predict_threads_for(self.predict_threads, model)), torch.no_grad():
            normalized = normalize_obs(obs, self.obs_normalizers, self.image_keys, self.device)
            chunks = self._sample_guided(
                model, model.encode(normalized), noise, target_n, weights_t, max_guidance
            )
            chunks = self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()
        return chunks if batched else chunks[0]

    def predict_prefixed(
        self: BaseAgent,
        windows: np.ndarray | dict[str, np.ndarray],
        prefix: np.ndarray,
        n_known: int | np.ndarray,
        deterministic: bool = False,
    ) -> np.ndarray:
        """Chunks that continue a known prefix, for an agent trained with ``prefix_rows``.

        The first ``n_known`` rows are ``prefix``'s, as given; the rest are sampled by the
        agent's own sampler conditioned on them (`agents.prefix`), at the cost of a plain
        chunk and on the same path (the fast path's graph of its own, or eagerly).

        Args:
            windows: Observation windows, as `predict_chunks` takes them (batch B or none).
            prefix: ``(horizon, A)`` or ``(B, horizon, A)`` in env units; only its first
                ``n_known`` rows are read.
            n_known: Known rows, an int or ``(B,)`` ints in ``0 .. prefix_rows``.
            deterministic: As in `predict`.

        Returns:
            Chunks in env units, batched as ``windows``.
        """
        limit = self.config.prefix_rows
        if limit == 0:
            raise ValueError(
                "predict_prefixed needs an agent trained with prefix_rows > 0 (this one has "
                "0); use predict_inpainted (join='rtc') instead"
            )
        obs, batched, prefix_n = self._windows_and_target(windows, prefix, name="prefix")
        n = prefix_n.shape[0]
        known = np.broadcast_to(np.asarray(n_known), (n,))
        if known.dtype.kind not in "iu" or known.min() < 0 or known.max() > limit:
            raise ValueError(
                f"n_known must be ints in [0, prefix_rows = {limit}], got {np.asarray(n_known)!r}"
            )
        model = self.inference_model
        noise = self._initial_noise(n, deterministic)
        prefix = np.broadcast_to(np.asarray(prefix, dtype=np.float32), tuple(prefix_n.shape))
        n_known_t = torch.as_tensor(known.astype(np.int64), device=self.device)
        extra = (torch.as_tensor(prefix.copy(), device=self.device), n_known_t)

        @torch.no_grad()
        def eager() -> np.ndarray:
            normalized = normalize_obs(obs, self.obs_normalizers, self.image_keys, self.device)
            chunks = self._sample_prefixed(model, normalized, noise, prefix_n, n_known_t)
            return self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()

        chunks = self._sampled(obs, noise, eager, extra)
        # The known rows exactly as given (not through the normaliser's round trip).
        rows = np.arange(self.horizon)[None, :, None] < known[:, None, None]
        chunks = np.where(rows, prefix, chunks)
        return chunks if batched else chunks[0]

    def _windows_and_target(
        self: BaseAgent,
        windows: np.ndarray | dict[str, np.ndarray],
        target: np.ndarray,
        name: str = "target",
    ) -> tuple[dict[str, np.ndarray], bool, torch.Tensor]:
        """Checked windows, whether batched, and ``target`` normalised ``(B, horizon, A)``."""
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        obs, batched = self._check_obs(windows, self.n_obs_steps)
        n = next(iter(obs.values())).shape[0]
        shape = (n, self.horizon, self.action_dim)
        target = np.asarray(target, dtype=np.float32)
        if target.shape != shape and target.shape != shape[1:]:
            raise ValueError(f"{name} must be (horizon, A) = {shape[1:]} or {shape}, got "
                             f"{target.shape}")  # fmt: skip
        if not np.isfinite(target).all():
            raise ValueError(f"{name} must be finite")
        normalized = self.action_normalizer.normalize(np.broadcast_to(target, shape))
        return obs, batched, torch.as_tensor(normalized, device=self.device)

    def _check_obs(
        self: BaseAgent, observation: Any, window: int | None
    ) -> tuple[dict[str, np.ndarray], bool]:
        """`check_obs` against the trained shapes, after resizing the cameras trained on
        resized frames (``image_size``) from the dataset's size (`resize_observation`)."""
        if self.resized_from:
            flat = {k: np.asarray(v) for k, v in flatten_obs(observation).items()}
            observation = resize_observation(flat, self.obs_shapes, self.resized_from)
        return check_obs(observation, self.obs_shapes, window)

    def export(self: BaseAgent, path: str | Path, prefixed: bool = False) -> Path:
        """Write the policy at the current solver and NFE as a standalone file.

        ``.onnx``: an ONNX model (needs the ``onnx`` extra to write) that runs with
        ``onnxruntime`` and numpy alone: inputs ``obs.<key>`` (raw env units,
        ``(B, n_obs_steps, *shape)``) and ``noise`` ``(B, horizon, A)``, output ``chunks``
        ``(B, horizon, A)`` in env units, normalisation inside, the ``policy.json`` metadata
        in the model's metadata (`agents.common.onnx_runtime`).

        Camera inputs are at the size the agent trained on (``agent.obs_shapes``): an agent
        trained on resized frames (``image_size``) resizes them in `predict`, an exported
        file does not.

        ``.pt`` (or ``.pth``, ``.torchscript``): a TorchScript file that runs with plain
        torch (``torch.jit.load``), without this package: obs window dict in, chunk out;
        ``policy(obs, noise)`` with given initial noise, or ``policy(obs, seed=s)`` to draw it
        from a seeded generator. Its ``policy.json`` extra file records the shapes, solver
        and NFE.

        With ``prefixed`` (an agent trained with ``prefix_rows``), the file is
        `predict_prefixed`'s policy: the ONNX model also takes ``prefix`` ``(B, horizon, A)``
        in env units and ``n_known`` ``(B,)`` int64; the TorchScript one is
        ``policy(obs, prefix, n_known, noise=None, seed=0)``. The first ``n_known`` rows of
        each chunk are the prefix's.

        Args:
            path: The file to write (atomically).
            prefixed: Export the policy that continues a known prefix.

        Returns:
            The path written.

        Raises:
            ValueError: ``path`` has another suffix (the format would be a guess), or
                ``prefixed`` on an agent trained without ``prefix_rows``.
        """
        suffix = Path(path).suffix.lower()
        if suffix not in EXPORT_SUFFIXES:
            raise ValueError(
                f"export writes an .onnx (ONNX) or .pt (TorchScript; also "
                f"{', '.join(TORCHSCRIPT_SUFFIXES[1:])}) file, got {str(path)!r}"
            )
        if suffix == ".onnx":
            check_exportable(self, prefixed)
            sampler = ChunkSampler(self, torch.device("cpu"), prefixed)
            return export_onnx(
                sampler, *example_inputs(self), path, policy_metadata(self, prefixed),
                prefixed=example_prefix(self) if prefixed else (),
            )  # fmt: skip
        return export_policy(self, path, prefixed)

    def _sampler_settings(self: BaseAgent) -> tuple[Any, ...] | None:
        """What fixes the sampler's graph (e.g. solver and NFE); None when there is none."""
        return None

    def _fast_sampler(
        self: BaseAgent,
        windows: dict[str, np.ndarray],
        noise: torch.Tensor,
        prefixed: tuple[torch.Tensor, ...] = (),
    ) -> _FastSampler | None:
        """The fast path's graph for these inputs' batch size, built now if it must be
        (``prefixed``: a prefix sampler's ``prefix`` and ``n_known``, its own graph)."""
        settings = self._sampler_settings()
        if not self.fast_predict or settings is None:
            return None
        if prefixed:
            settings = (*settings, "prefixed")
        backend = self.resolved_predict_backend
        model = self.inference_model
        threads = predict_threads_for(
            self.predict_threads, model, onnxruntime=backend == "onnxruntime"
        )
        # Identity, not equality: a rebuilt network or refitted normaliser is a new object.
        # A traced graph is specialised to its batch size; the ONNX graph's batch is dynamic.
        built_from: tuple[Any, ...] = (
            settings,
            noise.shape[0] if backend == "torchscript" else None,
            backend,
            self.device,
            id(model),
            id(self.action_normalizer),
            tuple(id(n) for n in self.obs_normalizers.values()),
            threads,
        )
        cached = self._traced_samplers.get(built_from[:3])
        if cached is not None and cached.built_from == built_from:
            if cached.weights is None or cached.version == weights_version(cached.weights):
                return cached
        with torch_threads(predict_threads_for(self.predict_threads, model)):
            obs = {k: torch.as_tensor(v, device=self.device) for k, v in windows.items()}
            sampler = ChunkSampler(self, prefixed=bool(prefixed))
            if backend == "onnxruntime":
                # Each session holds a copy of the weights: keep only the newest one (of plain
                # and of prefixed sampling: the prefix join asks for both every episode), and
                # build a new one after every in-place change (training, EMA, load).
                for key in [
                    k for k in self._traced_samplers
                    if k[2] == "onnxruntime" and ("prefixed" in k[0]) == bool(prefixed)
                ]:  # fmt: skip
                    del self._traced_samplers[key]
                graph = OnnxSampler(
                    onnx_bytes(sampler, obs, noise, prefixed=prefixed),
                    sampler.obs_keys,
                    threads,
                    prefixed=bool(prefixed),
                )
                if self.predict_backend == "auto" and not _agrees(
                    self, graph, sampler, obs, noise, prefixed
                ):
                    warnings.warn(
                        "predict_backend='auto': ONNX Runtime's chunks differ from the eager "
                        f"sampler's by more than {AUTO_ONNX_TOLERANCE}; using TorchScript",
                        RuntimeWarning,
                        stacklevel=3,
                    )
                    self._onnx_inexact = True
                    return self._fast_sampler(windows, noise, prefixed)
                cached = _FastSampler.holding_copy(graph, built_from, self, model)
            elif self.image_keys and self.device.type == "cpu":
                # A frozen copy per batch size: drop those of older weights first.
                for key, old in list(self._traced_samplers.items()):
                    if old.weights is not None and old.version != weights_version(old.weights):
                        del self._traced_samplers[key]
                graph = freeze_for_cpu(trace_sampler(sampler, obs, noise, *prefixed))
                cached = _FastSampler.holding_copy(graph, built_from, self, model)
            else:
                graph = trace_sampler(sampler, obs, noise, *prefixed)
                cached = _FastSampler(graph, built_from, getattr(self, "last_nfe", None))
        self._traced_samplers[built_from[:3]] = cached
        return cached

    def _predict_chunks(
        self: BaseAgent, windows: dict[str, np.ndarray], deterministic: bool
    ) -> np.ndarray:
        """Obs windows ``(B, n_obs_steps, ...)`` -> chunks ``(B, horizon, A)`` in env units."""
        n = next(iter(windows.values())).shape[0]
        noise = self._initial_noise(n, deterministic)
        return self._sampled(windows, noise, lambda: self._predict_chunks_eager(windows, noise))

    def _sampled(
        self: BaseAgent,
        windows: dict[str, np.ndarray],
        noise: torch.Tensor,
        eager: Callable[[], np.ndarray],
        prefixed: tuple[torch.Tensor, ...] = (),
    ) -> np.ndarray:
        """Chunks in env units from the fast path's graph (`_fast_sampler`), or ``eager()``
        where there is none; ``prefixed``: a prefixed sampler's ``prefix`` and ``n_known``."""
        fast = self._fast_sampler(windows, noise, prefixed)
        if fast is not None and isinstance(fast.graph, OnnxSampler):
            # Numpy in and out, on the session's own threads: no torch on the way.
            self.last_nfe = fast.nfe
            return fast.graph(windows, noise.numpy(), *(t.numpy() for t in prefixed))
        with torch_threads(predict_threads_for(self.predict_threads, self.inference_model)):
            if fast is None:
                return eager()
            obs = {k: torch.as_tensor(v, device=self.device) for k, v in windows.items()}
            with torch.inference_mode():
                chunks = fast.graph(obs, noise, *prefixed)
            self.last_nfe = fast.nfe
            return chunks.cpu().numpy()

    def _initial_noise(self: BaseAgent, n: int, deterministic: bool) -> torch.Tensor:
        """Initial noise ``(n, horizon, A)`` on the agent's device."""
        shape = (self.horizon, self.action_dim)
        if deterministic:
            # One fixed noise for every row: an obs gets the same action whatever its batch
            # (torch.randn's values depend on the tensor size, so rows of one draw would not).
            noise = torch.randn((1, *shape), generator=torch.Generator().manual_seed(self.seed))
            noise = noise.expand(n, *shape).contiguous()
        else:
            noise = torch.randn((n, *shape), generator=self._predict_rng)
        return noise.to(self.device)

    @torch.no_grad()
    def _predict_chunks_eager(
        self: BaseAgent, windows: dict[str, np.ndarray], noise: torch.Tensor
    ) -> np.ndarray:
        """`_predict_chunks` step by step in Python (any solver, including adaptive ones)."""
        model = self.inference_model
        obs = normalize_obs(windows, self.obs_normalizers, self.image_keys, self.device)
        chunks = self._sample(model, model.encode(obs), noise)
        return self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()


__all__ = ["PredictionMixin"]
