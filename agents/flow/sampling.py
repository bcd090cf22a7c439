"""ODE samplers for ``dx/dt = v(x, t)`` from ``t = 0`` (noise) to ``t = 1`` (action).

Fixed-grid solvers spend an exact number of network evaluations (NFE): Euler 1 per step,
midpoint 2, RK4 4; ``nfe`` must be a positive multiple of that. ``"dopri5"`` is the adaptive
Dormand-Prince reference ("infinite NFE"); its NFE is whatever the tolerance needed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from agents.config import EVALS_PER_STEP, SOLVERS, check_solver

VelocityField = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``v(x, t)`` with ``x`` of shape ``(B, ...)`` and ``t`` of shape ``(B,)`` in [0, 1]."""

__all__ = ["EVALS_PER_STEP", "SOLVERS", "CountingField", "check_solver", "integrate"]


class CountingField:
    """Wraps a velocity field and counts its evaluations (the NFE actually spent)."""

    def __init__(self, field: VelocityField) -> None:
        self.field = field
        self.calls = 0

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.field(x, t)


def _step(field: VelocityField, solver: str, x: torch.Tensor, t: float, h: float) -> torch.Tensor:
    def at(s: float) -> torch.Tensor:
        return torch.full((x.shape[0],), s, dtype=x.dtype, device=x.device)

    if solver == "euler":
        return x + h * field(x, at(t))
    if solver == "midpoint":
        k1 = field(x, at(t))
        return x + h * field(x + 0.5 * h * k1, at(t + 0.5 * h))
    k1 = field(x, at(t))
    k2 = field(x + 0.5 * h * k1, at(t + 0.5 * h))
    k3 = field(x + 0.5 * h * k2, at(t + 0.5 * h))
    k4 = field(x + h * k3, at(t + h))
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@torch.no_grad()
def integrate(
    field: VelocityField,
    x0: torch.Tensor,
    solver: str = "midpoint",
    nfe: int | None = 2,
    rtol: float = 1e-5,
    atol: float = 1e-5,
) -> tuple[torch.Tensor, int]:
    """Integrate from ``x0`` at t=0 to t=1; returns ``(x1, evaluations spent)``.

    Fixed-grid solvers take ``nfe // EVALS_PER_STEP[solver]`` equal steps; ``"dopri5"``
    ignores ``nfe`` and adapts its steps to ``rtol``/``atol`` (scipy's RK45).
    """
    check_solver(solver, nfe)
    counted = CountingField(field)
    if solver == "dopri5":
        return _integrate_adaptive(counted, x0, rtol, atol), counted.calls
    n_steps = nfe // EVALS_PER_STEP[solver]
    h = 1.0 / n_steps
    x = x0
    for k in range(n_steps):
        x = _step(counted, solver, x, k * h, h)
    return x, counted.calls


def _integrate_adaptive(
    field: VelocityField, x0: torch.Tensor, rtol: float, atol: float
) -> torch.Tensor:
    from scipy.integrate import solve_ivp

    shape, dtype, device = x0.shape, x0.dtype, x0.device

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(y, dtype=dtype, device=device).reshape(shape)
        v = field(x, torch.full((shape[0],), t, dtype=dtype, device=device))
        return v.reshape(-1).double().cpu().numpy()

    y0 = x0.reshape(-1).double().cpu().numpy()
    solution = solve_ivp(rhs, (0.0, 1.0), y0, method="RK45", rtol=rtol, atol=atol)
    if not solution.success:
        raise RuntimeError(f"adaptive integration failed: {solution.message}")
    return torch.as_tensor(solution.y[:, -1], dtype=dtype, device=device).reshape(shape)
