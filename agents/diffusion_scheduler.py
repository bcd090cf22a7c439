"""DDPM noise schedule and DDIM sampler for the Diffusion Policy baseline.

Conventions (Ho et al., 2020; Song et al., 2021): integer steps ``t in [0, T)``,
``alpha_bar_t = prod_{s <= t} (1 - beta_s)`` and the forward process
``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps``. The network predicts ``eps``
from ``(x_t, t)``; the raw step index ``t`` is what it is given as time.

Sampling with ``nfe`` evaluations uses the steps ``t_k = k * (T // nfe)``, ``k = nfe-1..0``
("leading" spacing, as Diffusion Policy's DDIM does; ``spacing="trailing"`` spreads them from
``T - 1`` down to 0 instead), and the last update jumps to the clean sample
(``alpha_bar = 1`` before step 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

#: ``(x_t (B, ...), t (B,) int64) -> predicted eps (B, ...)``.
EpsModel = Callable[[Tensor, Tensor], Tensor]
#: How a DDIM grid of ``nfe`` steps is laid over the ``T`` training steps.
SPACINGS = ("leading", "trailing")


def squaredcos_cap_v2_betas(num_train_timesteps: int, max_beta: float = 0.999) -> Tensor:
    """The cosine schedule of Nichol & Dhariwal (2021), ``(T,)`` float64.

    ``beta_t = min(1 - f((t + 1) / T) / f(t / T), max_beta)`` with
    ``f(u) = cos((u + 0.008) / 1.008 * pi / 2) ** 2``; the cap keeps the last step, where
    ``f(1) ~ 0``, from being pure noise with an infinite ``eps -> x0`` ratio.
    """
    u = torch.arange(num_train_timesteps + 1, dtype=torch.float64) / num_train_timesteps
    f = torch.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=max_beta)


class DiffusionScheduler:
    """Noise schedule for epsilon-prediction training and DDIM sampling.

    Args:
        num_train_timesteps: ``T``.
        clip_sample: clamp each step's predicted ``x0`` to ``[-clip_range, clip_range]``
            (actions are normalised to ``[-1, 1]``, so this only removes overshoot).
        clip_range: see ``clip_sample``.
        spacing: ``"leading"`` (``k * (T // nfe)``: the first of 10 steps of 100 is 90) or
            ``"trailing"`` (``round(linspace(T - 1, 0, nfe))``: every grid starts at ``T - 1``).
    """

    def __init__(
        self,
        num_train_timesteps: int = 100,
        clip_sample: bool = True,
        clip_range: float = 1.0,
        spacing: str = "leading",
    ) -> None:
        if num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        if spacing not in SPACINGS:
            raise ValueError(f"spacing must be one of {SPACINGS}, got {spacing!r}")
        self.spacing = spacing
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.clip_range = clip_range
        self.betas = squaredcos_cap_v2_betas(num_train_timesteps)
        self.alphas_cumprod = torch.cumprod(1 - self.betas, dim=0)

    def _alpha_bar(self, t: int) -> float:
        """``alpha_bar_t`` of one step; 1 before the first (``t < 0``: the clean sample)."""
        return 1.0 if t < 0 else float(self.alphas_cumprod[t])

    def sample_timesteps(
        self,
        batch: int,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
    ) -> Tensor:
        """Training steps ``(batch,)`` int64, uniform on ``[0, T)``."""
        t = torch.randint(0, self.num_train_timesteps, (batch,), generator=generator)
        return t.to(device)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Forward process: ``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise``.

        ``x0`` and ``noise`` are ``(B, ...)``; ``t`` is ``(B,)`` integer steps.
        """
        # Index on the data's device so a CUDA training step needs no host sync.
        a = self.alphas_cumprod.to(x0.device, x0.dtype)[t.to(x0.device)]
        a = a.reshape(-1, *([1] * (x0.ndim - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def training_pair(self, x0: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Network input ``x_t`` and its epsilon-prediction target (the added ``noise``)."""
        return self.add_noise(x0, noise, t), noise

    def ddim_timesteps(self, nfe: int) -> Tensor:
        """The ``nfe`` steps a DDIM sample visits, descending, ``(nfe,)`` int64."""
        if not 1 <= nfe <= self.num_train_timesteps:
            raise ValueError(f"nfe must be in [1, {self.num_train_timesteps}], got {nfe}")
        if self.spacing == "trailing":
            top = self.num_train_timesteps - 1
            return torch.round(torch.linspace(top, 0, nfe, dtype=torch.float64)).long()
        stride = self.num_train_timesteps // nfe
        return torch.arange(nfe - 1, -1, -1, dtype=torch.long) * stride

    def ddim_step(
        self,
        eps: Tensor,
        t: int,
        prev_t: int,
        x_t: Tensor,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One DDIM update ``x_t -> x_{prev_t}`` from the predicted noise ``eps``.

        ``x_{prev} = sqrt(a_prev) x0_hat + sqrt(1 - a_prev - sigma^2) eps + sigma z`` with
        ``sigma = eta * sqrt((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev))``; ``eta=0`` is
        deterministic and ``eta=1`` is DDPM's ancestral step (posterior mean and variance).
        ``prev_t = -1`` means the clean sample.
        """
        if not 0 <= eta <= 1:
            raise ValueError(f"eta must be in [0, 1], got {eta}")
        a_t, a_prev = self._alpha_bar(t), self._alpha_bar(prev_t)
        x0_hat = (x_t - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        if self.clip_sample:
            x0_hat = x0_hat.clamp(-self.clip_range, self.clip_range)
        if eta == 0:
            return math.sqrt(a_prev) * x0_hat + math.sqrt(1 - a_prev) * eps
        var = eta**2 * (1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)
        z = torch.randn(x_t.shape, generator=generator, dtype=x_t.dtype, device=x_t.device)
        # max(): at eta = 1 the eps share is 0 up to rounding, which may make it negative.
        eps_scale = math.sqrt(max(1 - a_prev - var, 0.0))
        return math.sqrt(a_prev) * x0_hat + eps_scale * eps + math.sqrt(var) * z

    def ddim_sample(
        self,
        model: EpsModel,
        noise: Tensor,
        nfe: int,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Denoise ``noise (B, ...)`` with exactly ``nfe`` calls ``model(x_t, t)``.

        ``t`` is passed as a ``(B,)`` int64 tensor on ``noise``'s device. With ``eta=0`` the
        result is a deterministic function of ``noise``; with ``eta > 0`` the extra noise
        comes from ``generator``.
        """
        steps = self.ddim_timesteps(nfe).tolist()
        x = noise
        for t, prev_t in zip(steps, [*steps[1:], -1], strict=True):
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            x = self.ddim_step(model(x, t_batch), t, prev_t, x, eta=eta, generator=generator)
        return x
