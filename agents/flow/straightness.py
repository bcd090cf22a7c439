"""How straight a trained flow is: its few-step chunk against the adaptive reference.

A flow whose paths from noise to chunk are straight lines is integrated exactly by one
Euler step; the further a one-step chunk lands from where the adaptive Dormand-Prince
solver (`agents.flow.sampling`, "infinite NFE") takes the same noise, the more curved the
learned flow is there. `chunk_straightness` measures that distance for a `CotAgent` over
observation windows, from the same noise for both solvers, in the agent's normalised action
units (each action dimension min-max scaled to [-1, 1] on the training set).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.common.observations import check_obs, normalize_obs
from agents.flow.sampling import VelocityField, integrate

if TYPE_CHECKING:
    from agents.cot_agent import CotAgent


@dataclass(frozen=True)
class Straightness:
    """The few-step sampler's distance from the reference, normalised action units.

    Attributes:
        distance: Mean over windows of the root-mean-square difference per chunk entry,
            ``||x_few - x_ref||_2 / sqrt(horizon * A)``.
        per_dimension: ``(A,)``: the same, per action dimension (RMS over the chunk rows).
        reference_nfe: Network evaluations the reference spent per window batch, mean.
        windows: Windows measured.
    """

    distance: float
    per_dimension: np.ndarray
    reference_nfe: float
    windows: int


def deviation(
    field: VelocityField,
    noise: torch.Tensor,
    solver: str = "euler",
    nfe: int = 1,
    rtol: float = 1e-5,
    atol: float = 1e-5,
) -> tuple[torch.Tensor, int]:
    """``(x_few - x_ref, reference NFE)`` for noise ``(B, ...)``: the ``solver`` / ``nfe``
    endpoint minus the dopri5 endpoint of the same field from the same noise."""
    few, _ = integrate(field, noise, solver, nfe)
    reference, spent = integrate(field, noise, "dopri5", None, rtol, atol)
    return few - reference, spent


def chunk_straightness(
    agent: CotAgent,
    windows: np.ndarray | dict[str, np.ndarray],
    solver: str = "euler",
    nfe: int = 1,
    seed: int = 0,
    batch_size: int = 64,
    rtol: float = 1e-5,
    atol: float = 1e-5,
) -> Straightness:
    """The agent's ``solver`` / ``nfe`` chunks against dopri5 chunks (`Straightness`).

    Args:
        agent: A trained `CotAgent`; its EMA network (`inference_model`) is measured.
        windows: Observation windows ``(N, n_obs_steps, *obs_shape)`` in env units (per key
            for dict observations), as `predict_chunks` takes them.
        solver, nfe: The few-step sampler (default Euler, one network evaluation).
        seed: Seeds the one noise draw both samplers start from, ``(N, horizon, A)``.
        batch_size: Windows integrated together (dopri5 adapts its steps to a whole batch).
        rtol, atol: The reference's tolerances.
    """
    if agent.policy is None:
        raise RuntimeError("the agent has no network yet: call learn() or load() first")
    obs, _ = check_obs(windows, agent.obs_shapes, agent.n_obs_steps)
    n = next(iter(obs.values())).shape[0]
    model = agent.inference_model
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn((n, agent.horizon, agent.action_dim), generator=generator)
    squared, spent = [], []
    with torch.no_grad():
        for lo in range(0, n, batch_size):
            part = {k: v[lo : lo + batch_size] for k, v in obs.items()}
            normalized = normalize_obs(part, agent.obs_normalizers, agent.image_keys, agent.device)
            global_cond = model.encode(normalized)

            def field(x: torch.Tensor, t: torch.Tensor, cond=global_cond) -> torch.Tensor:
                return model(x, t * agent.time_scale, cond)

            x0 = noise[lo : lo + batch_size].to(agent.device)
            diff, calls = deviation(field, x0, solver, nfe, rtol, atol)
            squared.append(diff.double().pow(2).cpu().numpy())
            spent.append(calls)
    squared_all = np.concatenate(squared)  # (N, horizon, A)
    return Straightness(
        distance=float(np.sqrt(squared_all.mean(axis=(1, 2))).mean()),
        per_dimension=np.sqrt(squared_all.mean(axis=1)).mean(axis=0),
        reference_nfe=float(np.mean(spent)),
        windows=n,
    )
