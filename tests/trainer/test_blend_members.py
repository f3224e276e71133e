"""The members fitted beside the price planner (trainer.blend_members): targets and the fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundles.aggregation import aggregate, blend_planner
from clients.sim.citylearn_data import OBSERVATION_NAMES
from trainer.blend_members import (
    FitConfig,
    blend_aware_targets,
    bootstrap_rows,
    fit_members,
    gaussian_nll,
    tracking_actions,
)
from trainer.networks import ensemble_members_fn


def test_tracking_actions_step_to_the_oracle_energy_as_fractions_of_capacity() -> None:
    # 6.4 kWh: from 1.0 to 4.2 kWh is +0.5; from 3.2 to 0.0 is −0.5; beyond ±C is clipped.
    actions = tracking_actions([1.0, 3.2, 0.0, 6.4], [4.2, 0.0, 6.4 * 1.5, 0.0], 6.4)
    np.testing.assert_allclose(actions, [0.5, -0.5, 1.0, -1.0])


def test_tracking_actions_refuse_a_bad_capacity_or_shape() -> None:
    with pytest.raises(ValueError, match="capacity"):
        tracking_actions([1.0], [2.0], 0.0)
    with pytest.raises(ValueError, match="shapes"):
        tracking_actions([1.0, 2.0], [2.0], 6.4)


def test_blend_aware_targets_serve_the_target_when_blended() -> None:
    # y = 0.3, p = 0.5 at β = 0.5: a = (0.3 − 0.25)/0.5 = 0.1, and 0.5·0.1 + 0.5·0.5 = 0.3.
    target = blend_aware_targets([0.3, -0.2, 0.9], [0.5, 0.0, -0.9], 0.5)
    np.testing.assert_allclose(target, [0.1, -0.4, 1.0])  # 2.7 is clipped to 1
    served = 0.5 * target[:2] + 0.5 * np.array([0.5, 0.0])
    np.testing.assert_allclose(served, [0.3, -0.2])
    np.testing.assert_allclose(blend_aware_targets([0.3], [0.9], 0.0), [0.3])  # β = 0: y itself


def test_blend_aware_targets_refuse_a_blend_of_one() -> None:
    with pytest.raises(ValueError, match="blend"):
        blend_aware_targets([0.3], [0.5], 1.0)


def test_bootstrap_rows_resample_whole_episodes() -> None:
    episode_of_row = np.repeat([7, 3, 9], [2, 3, 4])  # rows 0–1: 7, 2–4: 3, 5–8: 9
    pools = bootstrap_rows(episode_of_row, 4, np.random.default_rng(0))
    assert len(pools) == 4
    for pool in pools:
        assert set(episode_of_row[pool].tolist()) <= {3, 7, 9}
        for episode in np.unique(episode_of_row[pool]):  # an episode comes whole, k times
            count = int(np.sum(episode_of_row[pool] == episode))
            assert count % int(np.sum(episode_of_row == episode)) == 0


def test_gaussian_nll_by_hand() -> None:
    # z = 1, μ = 0, log σ = 0: ½; z = 0, μ = 0, log σ = ln 2: ln 2.
    value = gaussian_nll(
        torch.tensor([0.0, 0.0]), torch.tensor([0.0, float(np.log(2.0))]), torch.tensor([1.0, 0.0])
    )
    assert float(value) == pytest.approx((0.5 + np.log(2.0)) / 2)


def test_fit_members_learn_the_action_and_where_it_is_uncertain() -> None:
    rng = np.random.default_rng(1)
    rows = 4000
    obs = rng.normal(size=(rows, len(OBSERVATION_NAMES))).astype(np.float32)
    hour = OBSERVATION_NAMES.index("hour")
    # Target: 0.5·tanh(hour feature); noisy where the load feature is positive, exact elsewhere.
    load = OBSERVATION_NAMES.index("non_shiftable_load")
    noise = np.where(obs[:, load] > 0, 0.4, 0.0) * rng.normal(size=rows)
    target = np.clip(0.5 * np.tanh(obs[:, hour]) + noise, -1, 1)
    config = FitConfig(members=3, hidden_sizes=(32,), steps=600, batch_size=256)
    actor = fit_members(obs, target, np.arange(rows) // 100, config)
    actions, sigma = ensemble_members_fn(actor)(obs)
    assert actions.shape == (rows, 3, 1) and sigma.shape == (rows, 3, 1)
    quiet = obs[:, load] <= 0
    error = np.abs(actions[quiet, :, 0].mean(axis=1) - 0.5 * np.tanh(obs[quiet, hour]))
    assert error.mean() < 0.1
    assert np.median(sigma[~quiet]) > 2 * np.median(sigma[quiet])
    # The members serve through the bundle's own aggregation and planner blend, in bounds.
    bounds = (np.array([-1.0]), np.array([1.0]))
    for strategy in ("mean", "sigma_weighted", "min_sigma"):
        combined = aggregate(strategy, actions[:50], sigma[:50])
        served = blend_planner(combined, np.full((50, 1), 0.2), 0.5, bounds).action
        assert np.all(np.isfinite(served)) and np.all(np.abs(served) <= 1.0)


def test_fit_members_refuses_bad_inputs() -> None:
    obs = np.zeros((10, len(OBSERVATION_NAMES)), np.float32)
    with pytest.raises(ValueError, match="targets"):
        fit_members(obs, np.zeros(9), np.zeros(10, int))
    with pytest.raises(ValueError, match="finite"):
        fit_members(obs, np.full(10, np.nan), np.zeros(10, int))
    with pytest.raises(ValueError, match="episode"):
        fit_members(obs, np.zeros(10), np.zeros(9, int))


def test_fit_members_on_their_own_rows_make_specialists_and_a_generalist() -> None:
    # Two kinds of world: the right action is +0.6 in the first, −0.6 in the second, and nothing
    # in the observation tells them apart. Member 0 sees only the first, member 1 only the
    # second, member 2 both: the specialists learn their world's action, the generalist the mean.
    rng = np.random.default_rng(2)
    rows = 2000
    obs = rng.normal(size=(rows, len(OBSERVATION_NAMES))).astype(np.float32)
    first = np.arange(rows) < rows // 2
    target = np.where(first, 0.6, -0.6)
    config = FitConfig(members=3, hidden_sizes=(16,), steps=400, batch_size=128)
    member_rows = [np.flatnonzero(first), np.flatnonzero(~first), np.arange(rows)]
    actor = fit_members(obs, target, np.arange(rows) // 100, config, member_rows=member_rows)
    actions, _ = ensemble_members_fn(actor)(obs)
    means = actions[:, :, 0].mean(axis=0)
    assert means[0] == pytest.approx(0.6, abs=0.05)
    assert means[1] == pytest.approx(-0.6, abs=0.05)
    assert means[2] == pytest.approx(0.0, abs=0.1)


def test_fit_members_refuses_member_rows_that_do_not_fit() -> None:
    obs = np.zeros((10, len(OBSERVATION_NAMES)), np.float32)
    config = FitConfig(members=2, steps=1)
    bad: list[list[np.ndarray]] = [
        [np.arange(5)],
        [np.arange(5), np.array([], int)],
        [np.arange(5), np.array([10])],
    ]
    for member_rows in bad:
        with pytest.raises(ValueError, match="member_rows"):
            fit_members(obs, np.zeros(10), np.zeros(10, int), config, member_rows=member_rows)
