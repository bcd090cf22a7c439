"""Reflow: fine-tune a trained flow on the (noise, chunk) pairs its own ODE draws.

Rectified Flow's straightening stage (Liu, Gong & Liu 2023). A trained flow ``v_T`` maps
noise ``x0`` to a chunk ``x1 = ODE_T(x0 | o)``; those pairs are deterministic, so a flow
trained on them with the usual straight interpolation ``x_t = t x1 + (1 - t) x0`` (target
``x1 - x0``) has paths that cross less than the teacher's, and one Euler step from ``x0``
lands closer to the teacher's many-step chunk. Unlike distillation it changes nothing at
run time: the student is an ordinary `CotAgent` with the teacher's network, sampled with
any solver.

The pairs are drawn on line: every training row gets fresh noise and the teacher's chunk
for that row's observation (a frozen copy of its EMA weights, encoding as at inference:
no random crop), so no pair set is stored and no noise is reused. The extra cost of a step
is one teacher encoding and ``nfe`` teacher network evaluations, without gradients.

    >>> from agents import CotAgent
    >>> from agents.flow.reflow import reflow
    >>> teacher = CotAgent.load("runs/pusht-state-cot/model.zip")  # doctest: +SKIP
    >>> student = reflow(teacher, "cot_gym/pusht-state-v0", 2000)  # doctest: +SKIP
    >>> student.solver, student.nfe = "euler", 1  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from agents.common.ema import EMA
from agents.config import check_solver
from agents.flow.coupling import IndependentCoupling
from agents.flow.sampling import integrate
from agents.policies import ChunkPolicy

if TYPE_CHECKING:
    from agents.cot_agent import CotAgent
    from agents.data import DatasetLike


@dataclass
class ReflowTeacher:
    """The frozen teacher network and the sampler that draws its chunks.

    Attributes:
        network: The teacher's network, in eval mode, without gradients.
        solver: The teacher's ODE solver (``"euler"``, ``"midpoint"``, ``"rk4"``,
            ``"dopri5"``).
        nfe: Its network evaluations per chunk (None for dopri5).
        time_scale: The agents' flow-time scale (``CotAgent.time_scale``).
    """

    network: ChunkPolicy
    solver: str
    nfe: int | None
    time_scale: float

    @torch.no_grad()
    def chunks(self, obs: dict[str, torch.Tensor], noise: torch.Tensor) -> torch.Tensor:
        """The teacher's normalised chunks ``(B, horizon, action_dim)`` from ``noise``."""
        cond = self.network.encode(obs)

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.network(x, t * self.time_scale, cond)

        return integrate(field, noise, self.solver, self.nfe)[0]


def reflow(
    teacher: CotAgent,
    dataset: DatasetLike,
    n_steps: int,
    solver: str = "midpoint",
    nfe: int | None = 4,
    learning_rate: float | None = None,
    callback: Any = None,
    progress_bar: bool = False,
) -> CotAgent:
    """A student flow trained for ``n_steps`` on ``teacher``'s own (noise, chunk) pairs.

    The student starts from the teacher's EMA weights (its settings, normalisers and COT
    conditions too) with a fresh AdamW and EMA, and trains a new run of ``n_steps`` steps
    (warm-up and cosine decay over them) on ``dataset``'s observations; the dataset's
    actions are not used as targets. ``teacher`` is left unchanged.

    Args:
        teacher: A trained (or loaded) `CotAgent` without prefix conditioning.
        dataset: The observations to draw pairs at (what ``learn`` takes), normally the
            teacher's training set.
        n_steps: Optimiser steps of the student.
        solver: The teacher's solver for the pairs.
        nfe: Its network evaluations per chunk (None for dopri5).
        learning_rate: The student's peak learning rate (None: the teacher's).
        callback: As ``learn``'s.
        progress_bar: Show a tqdm bar.

    Returns:
        The student, ready to predict (set its ``solver`` and ``nfe``, e.g. Euler 1).

    Raises:
        ValueError: If the teacher is untrained, prefix-conditioned, or the solver and NFE
            do not fit together.
    """
    check_solver(solver, nfe)
    if teacher.policy is None:
        raise ValueError("reflow needs a trained teacher; train or load the agent first")
    if teacher.config.prefix_rows:
        raise ValueError(
            f"reflow draws whole chunks; the teacher is prefix-conditioned "
            f"(prefix_rows={teacher.config.prefix_rows})"
        )
    source = teacher.ema.averaged if teacher.ema is not None else teacher.policy
    frozen = copy.deepcopy(source).eval().requires_grad_(False)
    student = _copy_of(teacher)
    student.policy.load_state_dict(frozen.state_dict())
    student.config.lr_schedule_steps = None
    if learning_rate is not None:
        student.config.learning_rate = learning_rate
    student.optimizer = student._make_optimizer()
    student.ema = EMA(student.policy) if student.ema is not None else None
    # The teacher makes the pairs: the noise of each row is its own, no coupling needed.
    coupling, student.coupling = student.coupling, IndependentCoupling()
    student.reflow_teacher = ReflowTeacher(frozen, solver, nfe, teacher.time_scale)
    try:
        student.learn(dataset, n_steps, callback, progress_bar, reset_num_timesteps=True)
    finally:
        student.reflow_teacher, student.coupling = None, coupling
    return student


def _copy_of(agent: CotAgent) -> CotAgent:
    """An independent copy of ``agent`` (weights, normalisers, conditions, settings)."""
    with tempfile.TemporaryDirectory() as folder:
        path = agent.save(Path(folder) / "teacher.zip")
        return type(agent).load(path, device=agent.device)
