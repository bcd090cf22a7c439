"""DiffusionScheduler: cosine schedule, forward process, DDIM spacing and exactness."""

from __future__ import annotations

import math

import pytest
import torch

from agents.diffusion_scheduler import DiffusionScheduler, squaredcos_cap_v2_betas

T = 100


def f(u: float) -> float:
    """The cosine schedule's alpha_bar as a function of u = t / T."""
    return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2


def oracle(x0: torch.Tensor, sched: DiffusionScheduler, calls: list[int]):
    """The exact noise of ``x_t`` relative to a known ``x0``: a perfect epsilon network."""

    def model(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(int(t[0]))
        a = sched.alphas_cumprod[t].reshape(-1, 1, 1)
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()

    return model


def test_alphas_cumprod_follow_the_closed_form() -> None:
    sched = DiffusionScheduler(T)
    a = sched.alphas_cumprod
    assert a.shape == (T,) and a.dtype == torch.float64
    assert (a[1:] < a[:-1]).all() and (a > 0).all() and (a < 1).all()
    # The product telescopes to f((t+1)/T) / f(0), except that the last beta is capped.
    closed = torch.tensor([f((t + 1) / T) / f(0) for t in range(T - 1)], dtype=torch.float64)
    torch.testing.assert_close(a[:-1], closed, rtol=1e-12, atol=0)
    assert a[0].item() == pytest.approx(f(1 / T) / f(0), rel=1e-12)
    assert a[-1].item() == pytest.approx(f((T - 1) / T) / f(0) * (1 - 0.999), rel=1e-12)
    betas = squaredcos_cap_v2_betas(T)
    assert betas[-1].item() == 0.999 and (betas[:-1] < 0.999).all()


def test_add_noise_and_training_pair() -> None:
    sched = DiffusionScheduler(T)
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(3, 8, 2, generator=g), torch.randn(3, 8, 2, generator=g)
    t = torch.tensor([0, 50, 99])
    x_t, target = sched.training_pair(x0, noise, t)
    for i, step in enumerate(t.tolist()):
        a = sched.alphas_cumprod[step].item()
        expected = math.sqrt(a) * x0[i] + math.sqrt(1 - a) * noise[i]
        torch.testing.assert_close(x_t[i], expected)
    assert target is noise
    steps = sched.sample_timesteps(1000, generator=g)
    assert steps.dtype == torch.long and steps.min() >= 0 and steps.max() < T


@pytest.mark.parametrize(
    ("nfe", "expected"),
    [
        (1, [0]),
        (2, [50, 0]),
        (3, [66, 33, 0]),
        (4, [75, 50, 25, 0]),
        (100, list(range(99, -1, -1))),
    ],
)
def test_ddim_timesteps_use_leading_spacing(nfe: int, expected: list[int]) -> None:
    assert DiffusionScheduler(T).ddim_timesteps(nfe).tolist() == expected


@pytest.mark.parametrize(
    ("nfe", "expected"),
    [
        (1, [99]),
        (2, [99, 0]),
        (10, [99, 88, 77, 66, 55, 44, 33, 22, 11, 0]),
        (100, list(range(99, -1, -1))),
    ],
)
def test_trailing_spacing_starts_every_grid_at_the_last_training_step(nfe, expected) -> None:
    sched = DiffusionScheduler(T, spacing="trailing")
    assert sched.ddim_timesteps(nfe).tolist() == expected
    g = torch.Generator().manual_seed(nfe)
    x0 = torch.rand(4, 8, 2, generator=g, dtype=torch.float64) * 2 - 1
    noise = torch.randn(4, 8, 2, generator=g, dtype=torch.float64)
    calls: list[int] = []
    out = sched.ddim_sample(oracle(x0, sched, calls), noise, nfe)
    assert calls == expected
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-9)


def test_an_unknown_spacing_is_rejected() -> None:
    with pytest.raises(ValueError, match="spacing must be one of"):
        DiffusionScheduler(T, spacing="linear")


@pytest.mark.parametrize("nfe", [0, T + 1])
def test_bad_nfe_is_rejected(nfe: int) -> None:
    with pytest.raises(ValueError, match=rf"nfe must be in \[1, {T}\], got {nfe}"):
        DiffusionScheduler(T).ddim_timesteps(nfe)


@pytest.mark.parametrize("nfe", [1, 2, 3, 4, 20, 100])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_with_a_perfect_oracle_recovers_x0(nfe: int, eta: float) -> None:
    sched = DiffusionScheduler(T)
    g = torch.Generator().manual_seed(nfe)
    x0 = torch.rand(4, 8, 2, generator=g, dtype=torch.float64) * 2 - 1
    noise = torch.randn(4, 8, 2, generator=g, dtype=torch.float64)
    calls: list[int] = []
    out = sched.ddim_sample(oracle(x0, sched, calls), noise, nfe, eta=eta, generator=g)
    assert calls == sched.ddim_timesteps(nfe).tolist()  # exactly nfe network evaluations
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-9)


def test_clip_sample_clamps_the_predicted_x0() -> None:
    g = torch.Generator().manual_seed(0)
    x0 = 3 * torch.randn(2, 8, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(2, 8, 2, generator=g, dtype=torch.float64)
    for clip in (True, False):
        sched = DiffusionScheduler(T, clip_sample=clip)
        out = sched.ddim_sample(oracle(x0, sched, []), noise, nfe=4)
        torch.testing.assert_close(out, x0.clamp(-1, 1) if clip else x0, rtol=0, atol=1e-9)


def test_full_step_ddim_at_eta_one_is_the_ddpm_ancestral_step() -> None:
    # With sigma^2 = posterior variance, DDIM's update is DDPM's: posterior mean
    # mu(x_t, x0_hat) = c0 x0_hat + ct x_t plus sqrt(beta_tilde) z. (At eta = 0 it is not:
    # the deterministic step puts sqrt(1 - a_prev) of eps back, more than the mean's share.)
    sched = DiffusionScheduler(T, clip_sample=False)
    a, betas = sched.alphas_cumprod, sched.betas
    g = torch.Generator().manual_seed(0)
    x_t = torch.randn(3, 8, 2, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 8, 2, generator=g, dtype=torch.float64)
    for t in range(T - 1, 0, -1):
        a_t, a_prev, beta = a[t], a[t - 1], betas[t]
        x0_hat = (x_t - (1 - a_t).sqrt() * eps) / a_t.sqrt()
        mean = (a_prev.sqrt() * beta * x0_hat + (1 - beta).sqrt() * (1 - a_prev) * x_t) / (1 - a_t)
        var = (1 - a_prev) / (1 - a_t) * beta
        z = torch.randn(x_t.shape, generator=torch.Generator().manual_seed(t), dtype=x_t.dtype)
        out = sched.ddim_step(
            eps, t, t - 1, x_t, eta=1.0, generator=torch.Generator().manual_seed(t)
        )
        torch.testing.assert_close(out, mean + var.sqrt() * z, rtol=1e-10, atol=1e-10)


def test_sampling_is_deterministic_given_noise_and_generator() -> None:
    sched = DiffusionScheduler(T)

    def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) * (t.reshape(-1, 1, 1) / T)

    noise = torch.randn(2, 8, 2, generator=torch.Generator().manual_seed(0))
    first = sched.ddim_sample(model, noise, nfe=4)
    torch.testing.assert_close(sched.ddim_sample(model, noise, nfe=4), first, rtol=0, atol=0)

    def stochastic(seed: int) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed)
        return sched.ddim_sample(model, noise, nfe=4, eta=1.0, generator=gen)

    torch.testing.assert_close(stochastic(1), stochastic(1), rtol=0, atol=0)
    assert not torch.allclose(stochastic(1), stochastic(2))
    with pytest.raises(ValueError, match="eta must be in"):
        sched.ddim_sample(model, noise, nfe=4, eta=1.5)
