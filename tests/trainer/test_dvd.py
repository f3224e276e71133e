"""DvD diversity term: kernel values, the log-determinant, its gradient, and λ = 0."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer import dvd

JITTER = 1e-4


def test_kernel_matches_hand_computed_squared_exponential() -> None:
    e = torch.tensor([[0.0, 0.0], [3.0, 4.0]])  # distance 5
    k = dvd.kernel_matrix(e)
    assert k.dtype == torch.float64
    np.testing.assert_allclose(
        k.numpy(), [[1.0, math.exp(-12.5)], [math.exp(-12.5), 1.0]], rtol=1e-12
    )


def test_two_member_loss_is_minus_log_of_the_2x2_determinant() -> None:
    e = torch.tensor([[0.0], [1.0]])
    k = math.exp(-0.5)
    expected = -math.log((1.0 + JITTER) ** 2 - k**2)
    assert dvd.diversity_loss(e, JITTER).item() == pytest.approx(expected, rel=1e-6)


def test_identical_members_give_large_finite_loss() -> None:
    loss = dvd.diversity_loss(torch.zeros(4, 20), JITTER)
    assert torch.isfinite(loss)
    assert loss.item() > 20.0  # three eigenvalues near ε: −log det ≈ −3·log ε ≈ 27.6


def test_gradient_pushes_nearly_identical_actors_apart() -> None:
    torch.manual_seed(0)
    e = (torch.zeros(4, 20) + 1e-3 * torch.randn(4, 20)).requires_grad_(True)
    spread_before = torch.pdist(e.detach()).min().item()
    optimizer = torch.optim.SGD([e], lr=1e-3)
    for _ in range(50):
        optimizer.zero_grad()
        dvd.diversity_loss(e, JITTER).backward()
        optimizer.step()
    assert torch.pdist(e.detach()).min().item() > 10 * spread_before


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="jitter"):
        dvd.diversity_loss(torch.zeros(2, 3), 0.0)
    with pytest.raises(ValueError, match="members, features"):
        dvd.kernel_matrix(torch.zeros(2, 3, 1))


embeddings = st.integers(2, 5).flatmap(
    lambda n: st.lists(st.lists(st.floats(-1, 1), min_size=6, max_size=6), min_size=n, max_size=n)
)


@settings(max_examples=40, deadline=None)
@given(embeddings, st.floats(-3, 3))
def test_loss_is_bounded_below_and_invariant_to_order_and_translation(
    rows: list[list[float]], shift: float
) -> None:
    e = torch.tensor(rows, dtype=torch.float64)
    loss = dvd.diversity_loss(e, JITTER).item()
    n = len(rows)
    assert loss >= -n * math.log(1.0 + JITTER) - 1e-9
    permuted = dvd.diversity_loss(e.flip(0), JITTER).item()
    shifted = dvd.diversity_loss(e + shift, JITTER).item()
    assert permuted == pytest.approx(loss, rel=1e-6, abs=1e-6)
    assert shifted == pytest.approx(loss, rel=1e-6, abs=1e-6)
