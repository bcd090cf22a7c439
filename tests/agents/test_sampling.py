"""Samplers: exactness to their order, exact NFE, clear errors."""

import math

import pytest
import torch

from agents.flow.sampling import EVALS_PER_STEP, check_solver, integrate


def time_polynomial(coeffs):
    """dx/dt = sum_k c_k t^k, whose exact solution from 0 to 1 adds sum_k c_k / (k + 1)."""

    def field(x, t):
        value = sum(c * t**k for k, c in enumerate(coeffs))
        return value[:, None].expand_as(x).to(x.dtype)

    return field, sum(c / (k + 1) for k, c in enumerate(coeffs))


@pytest.mark.parametrize(
    ("solver", "nfe", "degree"), [("euler", 1, 0), ("midpoint", 2, 1), ("rk4", 4, 3)]
)
def test_each_solver_is_exact_for_polynomials_up_to_its_degree(solver, nfe, degree):
    x0 = torch.randn(5, 3, dtype=torch.float64)
    coeffs = [1.5, -2.0, 0.7, 3.0][: degree + 1]
    field, increment = time_polynomial(coeffs)
    x1, spent = integrate(field, x0, solver, nfe)
    assert spent == nfe
    torch.testing.assert_close(x1, x0 + increment, rtol=0, atol=1e-12)
    # One degree higher, a single step is no longer exact.
    field, increment = time_polynomial([*coeffs, 1.0])
    x1, _ = integrate(field, x0, solver, nfe)
    assert (x1 - (x0 + increment)).abs().max() > 1e-3


@pytest.mark.parametrize(("solver", "order"), [("euler", 1), ("midpoint", 2), ("rk4", 4)])
def test_convergence_order_on_a_linear_field(solver, order):
    x0 = torch.ones(1, 1, dtype=torch.float64)

    def field(x, t):
        return -x

    per_step = EVALS_PER_STEP[solver]
    errors = [
        (integrate(field, x0, solver, per_step * n)[0] - math.exp(-1)).abs().item() for n in (8, 16)
    ]
    assert math.log2(errors[0] / errors[1]) == pytest.approx(order, abs=0.15)


@pytest.mark.parametrize(("solver", "nfe"), [("euler", 3), ("midpoint", 4), ("rk4", 8)])
def test_nfe_counts_network_evaluations_exactly(solver, nfe):
    calls = []

    def field(x, t):
        calls.append(t.clone())
        return torch.zeros_like(x)

    _, spent = integrate(field, torch.zeros(2, 4), solver, nfe)
    assert spent == len(calls) == nfe
    assert all(0.0 <= float(t[0]) <= 1.0 for t in calls)


def test_adaptive_reference_is_accurate():
    x0 = torch.ones(3, 2, dtype=torch.float64)
    x1, spent = integrate(lambda x, t: -x * (1 + t[:, None]), x0, "dopri5", None)
    torch.testing.assert_close(x1, x0 * math.exp(-1.5), rtol=1e-5, atol=1e-6)
    assert spent > 4


@pytest.mark.parametrize(
    ("solver", "nfe", "message"),
    [
        ("midpoint", 3, "positive multiple of 2"),
        ("rk4", 2, "positive multiple of 4"),
        ("euler", 0, "positive multiple of 1"),
        ("euler", 1.5, "positive multiple of 1"),
        ("heun", 2, "unknown solver 'heun'"),
    ],
)
def test_impossible_nfe_or_unknown_solver_is_rejected(solver, nfe, message):
    with pytest.raises(ValueError, match=message):
        check_solver(solver, nfe)
