"""Training-free inpainting guidance: sample a chunk whose rows agree with given ones.

Real-Time Chunking (Black, Galliker and Levine, 2025) freezes the actions a robot executes
while the next chunk is computed and inpaints the rest of that chunk to agree with them. At
every solver step the network's velocity ``v`` gives a guess of the final chunk,
``x1_hat = x + (1 - t) v``; its weighted error against the target rows,
``e = W * (Y - x1_hat)``, is pulled back through the network as the vector-Jacobian product
``g = e^T d x1_hat / d x`` (pseudo-inverse guidance, PiGDM) and added to the velocity:

    v_guided = v + min(beta, (1 - t) / (t r_t^2)) g,   r_t^2 = (1 - t)^2 / (t^2 + (1 - t)^2)

``W`` (one weight per row, in [0, 1]) is 1 on the frozen rows, decays over the rest of the
overlap with the previous chunk and is 0 after it; ``beta`` caps the weight near t = 0, where
it diverges. Each guided evaluation costs one forward and one backward pass of the network.

For Diffusion Policy's DDIM the same correction is applied to its predicted clean chunk
``x0_hat``: DDIM's ``x_t = sqrt(a) x0 + sqrt(1 - a) eps`` is the flow's ``x_t`` scaled by
``sqrt(a) + sqrt(1 - a)`` at flow time ``t = sqrt(a) / (sqrt(a) + sqrt(1 - a))``.

Targets and weights live in the agent's normalised action space, ``(B, horizon, A)`` and
``(B, horizon)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from agents.diffusion_scheduler import DiffusionScheduler, EpsModel

#: RTC's cap on the guidance weight (its ``beta``).
MAX_GUIDANCE = 5.0

VelocityField = Callable[[Tensor, Tensor], Tensor]


def guidance_weight(t: Tensor, max_guidance: float) -> Tensor:
    """``min(beta, (1 - t) / (t r_t^2))`` per row of ``t`` ``(B,)``; 0 at t = 1 (no error left)."""
    t = t.double()
    r2 = (1 - t) ** 2 / (t**2 + (1 - t) ** 2)
    raw = (1 - t) / (t * r2)  # inf at t = 0, capped below
    weight = torch.where(t >= 1, torch.zeros_like(t), raw.clamp(max=max_guidance))
    return weight.float()


def step_capped(max_guidance: float, n_steps: int) -> float:
    """The guidance cap for a sampler of ``n_steps`` steps: ``min(beta, 2 * n_steps)``.

    RTC chose beta = 5 for five denoising steps; at one or two steps that weight moves the
    guessed chunk past its target (on a 2-D reaching toy, midpoint NFE 2 with beta = 5
    ended further from the target than without guidance), so fewer steps get a lower cap.
    """
    return float(min(max_guidance, 2 * n_steps))


def _check(target: Tensor, weights: Tensor, max_guidance: float) -> None:
    if weights.shape != target.shape[:2]:
        raise ValueError(
            f"weights must be (B, horizon) = {tuple(target.shape[:2])}, got {tuple(weights.shape)}"
        )
    if not 0 <= max_guidance < math.inf:
        raise ValueError(f"max_guidance must be a finite number >= 0, got {max_guidance}")


def guided_field(
    field: VelocityField, target: Tensor, weights: Tensor, max_guidance: float = MAX_GUIDANCE
) -> VelocityField:
    """``field`` with RTC's inpainting guidance towards ``target`` (see the module docstring).

    Args:
        field: ``v(x, t)``, ``x`` ``(B, horizon, A)``, ``t`` ``(B,)`` in [0, 1].
        target: The rows to agree with, ``(B, horizon, A)`` (rows of weight 0 are ignored).
        weights: ``(B, horizon)`` in [0, 1].
        max_guidance: ``beta``.
    """
    _check(target, weights, max_guidance)
    w = weights[..., None].to(target.dtype)

    def guided(x: Tensor, t: Tensor) -> Tensor:
        with torch.enable_grad():
            x_in = x.detach().requires_grad_(True)
            velocity = field(x_in, t)
            remaining = (1 - t).reshape(-1, *([1] * (x.ndim - 1)))
            x1_hat = x_in + remaining * velocity
            (pull,) = torch.autograd.grad(x1_hat, x_in, w * (target - x1_hat.detach()))
        scale = guidance_weight(t, max_guidance).reshape(-1, *([1] * (x.ndim - 1)))
        return velocity.detach() + scale.to(x.dtype) * pull

    return guided


def guided_ddim_sample(
    scheduler: DiffusionScheduler,
    model: EpsModel,
    noise: Tensor,
    nfe: int,
    target: Tensor,
    weights: Tensor,
    max_guidance: float = MAX_GUIDANCE,
) -> Tensor:
    """Deterministic DDIM (``eta = 0``) from ``noise`` with the inpainting guidance.

    As `DiffusionScheduler.ddim_sample` with exactly ``nfe`` calls ``model(x_t, t)``; at each
    step the predicted clean chunk moves by the flow's correction ``(1 - t) w(t) g`` (``g``
    taken with respect to the flow's ``x_t``) and the step uses the noise consistent with it.
    """
    _check(target, weights, max_guidance)
    w = weights[..., None].to(target.dtype)
    steps = scheduler.ddim_timesteps(nfe).tolist()
    x = noise
    for step, prev in zip(steps, [*steps[1:], -1], strict=True):
        a = float(scheduler.alphas_cumprod[step])
        root_a, root_1a = math.sqrt(a), math.sqrt(1 - a)
        t_batch = torch.full((x.shape[0],), step, dtype=torch.long, device=x.device)
        with torch.enable_grad():
            x_in = x.detach().requires_grad_(True)
            eps = model(x_in, t_batch)
            x0_hat = (x_in - root_1a * eps) / root_a
            (pull,) = torch.autograd.grad(x0_hat, x_in, w * (target - x0_hat.detach()))
        flow_t = root_a / (root_a + root_1a)
        # d/dx_flow = (sqrt(a) + sqrt(1 - a)) d/dx_ddim: the flow's pull, in DDIM's x.
        scale = (
            (1 - flow_t)
            * float(guidance_weight(torch.tensor([flow_t]), max_guidance)[0])
            * (root_a + root_1a)
        )
        x0_guided = x0_hat.detach() + scale * pull
        eps_guided = (x - root_a * x0_guided) / root_1a
        x = scheduler.ddim_step(eps_guided, step, prev, x)
    return x


__all__ = ["MAX_GUIDANCE", "guidance_weight", "guided_ddim_sample", "guided_field", "step_capped"]
