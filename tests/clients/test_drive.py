"""Tests for clients.drive and `chorus drive` against scripted HTTP servers.

The scripted server answers with fixed actions, so the expected closed-loop result can be computed
in-process with the simulator; the real server is exercised in tests/clients/test_e2e.py.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients import drive_cli, metrics
from clients.controller import CircuitBreaker, ControllerConfig
from clients.drive import DriveConfig, SimulatedClock, drive, simulate_policy
from clients.sim.rollout import rollout
from clients.sim.vec_env import VecBatteryEnv

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Reply, ScriptedServer, act_body  # noqa: E402
from tests.service_fixtures import free_port  # noqa: E402

HOURS = 48


def _constant_costs(buildings: list[int], actions: list[float], hours: int) -> np.ndarray:
    env = VecBatteryEnv(buildings, "test")
    env.reset()
    for _ in range(hours):
        env.step(np.array(actions))
    costs = env.costs()
    return np.stack([costs.price_cost, costs.emission_cost])


def _costs(result_buildings: tuple) -> np.ndarray:  # type: ignore[type-arg]
    return np.array(
        [[b.price_cost for b in result_buildings], [b.emission_cost for b in result_buildings]]
    )


def test_per_request_drive_applies_the_server_actions(scripted_server: ScriptedServer) -> None:
    scripted_server.script(default=Reply(200, act_body([0.1], action_std=0.02, sigma_cv=0.5)))
    result = drive(DriveConfig(url=scripted_server.url, buildings=(6, 7), hours=HOURS))
    assert len(scripted_server.received) == 2 * HOURS + 1  # + one GET of the manifest
    assert result.requests == 2 * HOURS
    assert result.trajectory.action.shape == (HOURS, 2)
    assert np.all(result.trajectory.action == 0.1) and result.trajectory.from_server.all()
    np.testing.assert_array_equal(
        _costs(result.buildings), _constant_costs([6, 7], [0.1] * 2, HOURS)
    )
    assert [b.fallbacks for b in result.buildings] == [0, 0]
    assert result.buildings[0].mean_action_std == pytest.approx(0.02)
    assert result.buildings[1].mean_sigma_cv == pytest.approx(0.5)
    assert result.requests_per_second > 0


def test_batch_drive_sends_one_call_per_hour(scripted_server: ScriptedServer) -> None:
    body = {
        "actions": [[0.2], [-0.3]],
        "strategy": "sigma_weighted",
        "model": {"name": "default", "version": "v1"},
        "diversity": {"action_std": [[0.0], [0.1]], "sigma_cv": None},
        "weights": None,
    }
    scripted_server.script(default=Reply(200, body))
    result = drive(DriveConfig(url=scripted_server.url, buildings=(8, 9), hours=HOURS, batch=True))
    batch_calls = [r for r in scripted_server.received if r.path.endswith("/act/batch")]
    assert len(batch_calls) == HOURS == result.requests
    assert len(batch_calls[0].body["observations"]) == 2
    np.testing.assert_array_equal(
        _costs(result.buildings), _constant_costs([8, 9], [0.2, -0.3], HOURS)
    )
    assert result.buildings[0].mean_sigma_cv is None


def test_trajectory_matches_an_open_loop_replay(scripted_server: ScriptedServer) -> None:
    scripted_server.script(default=Reply(200, act_body([0.3])))
    result = drive(DriveConfig(url=scripted_server.url, buildings=(6,), hours=HOURS))
    env = VecBatteryEnv([6], "test")
    actions = np.zeros(env.episode_length + 1)
    actions[1 : HOURS + 1] = result.trajectory.action[:, 0]
    replay = rollout(6, "test", actions)
    np.testing.assert_array_equal(result.trajectory.soc[:, 0], replay.soc[1 : HOURS + 1])
    np.testing.assert_array_equal(result.trajectory.net_kwh[:, 0], replay.net_kwh[1 : HOURS + 1])
    assert result.trajectory.data_row[0] == env.data_rows[1]


def test_a_dead_server_gives_exactly_the_fallback_rule(refused_url: str) -> None:
    config = DriveConfig(
        url=refused_url,
        buildings=(6, 10),
        hours=HOURS,
        controller=ControllerConfig(deadline_seconds=0.2),
    )
    result = drive(config)
    reference = simulate_policy((6, 10), "test", "rbc_tou", HOURS)
    np.testing.assert_array_equal([b.price_cost for b in result.buildings], reference.price_cost)
    np.testing.assert_array_equal([b.score for b in result.buildings], reference.score)
    assert [b.fallbacks for b in result.buildings] == [HOURS, HOURS]
    # On the simulated clock an hour outlasts the breaker's re-probe interval: every hour asks.
    assert result.buildings[0].fallback_reasons == {"connection": HOURS}
    assert result.requests == 2 * HOURS


def test_breaker_holds_calls_within_an_hour_and_probes_the_next() -> None:
    clock = SimulatedClock()
    breaker = CircuitBreaker(1, 1.0, 30.0, clock)
    breaker.record_failure()
    assert not breaker.allow()
    clock.advance_hour()
    assert breaker.allow()


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="chorus")
    drive_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["drive", *argv])
    code: int = args.func(args)
    return code


def test_cli_json_rows(scripted_server: ScriptedServer, capsys: pytest.CaptureFixture[str]) -> None:
    scripted_server.script(default=Reply(200, act_body([0.0])))
    code = _run_cli(["--url", scripted_server.url, "--buildings", "6-7", "--hours", "24", "--json"])
    assert code == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["building"] for r in rows] == [6, 7]
    expected = {
        "building", "price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost",
        "score", "fallbacks", "requests", "mean_action_std", "mean_sigma_cv",
    }  # fmt: skip
    assert expected <= set(rows[0]) and rows[0]["requests"] == 24


def test_cli_table_and_outputs(
    scripted_server: ScriptedServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scripted_server.script(default=Reply(200, act_body([0.05])))
    out = tmp_path / "drive"
    argv = ["--url", scripted_server.url, "--buildings", "6,7", "--hours", "200", "--out", str(out)]
    code = _run_cli([*argv, "--strategy", "mean,min_sigma", "--week", "1", "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "strategy mean" in printed and "strategy min_sigma" in printed
    for strategy in ("mean", "min_sigma"):
        folder = out / strategy
        with (folder / "trajectory.csv").open() as handle:
            lines = list(csv.DictReader(handle))
        assert len(lines) == 200 * 2 and lines[0]["source"] == "server"
        assert (folder / "week1_building6.png").stat().st_size > 0
        assert (folder / "scores.png").stat().st_size > 0
    summary = (out / "summary.md").read_text()
    assert "| mean |" in summary and "rbc_tou" in summary
    assert (out / "scores.png").exists()


def test_cli_refuses_bad_buildings(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run_cli(["--buildings", "6-99"]) == 2
    assert "99" in capsys.readouterr().err


def test_metrics_port_serves_the_controller_counters_during_the_drive(
    refused_url: str,
) -> None:
    port = free_port()
    scraped: list[str] = []

    def scrape(hour: int) -> None:
        if hour == 5:
            scraped.append(httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text)

    config = DriveConfig(
        url=refused_url,
        buildings=(6,),
        hours=10,
        controller=ControllerConfig(deadline_seconds=0.2),
    )
    with metrics.serving_metrics(port):
        drive(config, on_hour=scrape)
    assert 'chorus_controller_fallbacks_total{reason="connection"}' in scraped[0]
    assert 'chorus_controller_decisions_total{source="fallback"}' in scraped[0]
    with pytest.raises(httpx.ConnectError):  # nothing listens once the block is left
        httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5)


def test_cli_refuses_a_strategy_the_server_lacks(
    scripted_server: ScriptedServer, capsys: pytest.CaptureFixture[str]
) -> None:
    manifest = {
        "name": "default",
        "version": "v1",
        "observation": {"names": [f"obs_{i}" for i in range(28)]},
        "action": {"names": ["electrical_storage"], "low": [-1.0], "high": [1.0]},
        "members": [{"algorithm": "sac", "seed": 0, "stochastic": False}],
        "default_strategy": "mean",
    }
    scripted_server.script(Reply(200, {"manifest": manifest, "strategies": ["mean"]}))
    code = _run_cli(["--url", scripted_server.url, "--strategy", "min_sigma", "--hours", "5"])
    assert code == 2
    assert "does not support strategy 'min_sigma'; it supports: mean" in capsys.readouterr().err
    assert len(scripted_server.received) == 1  # nothing driven


def test_rbc_tou_reference_equals_chorus_simulate(capsys: pytest.CaptureFixture[str]) -> None:
    """The RBC_ToU column of the drive summary is what `chorus simulate` reports."""
    from clients.sim import cli as simulate_cli

    parser = argparse.ArgumentParser(prog="chorus")
    simulate_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["simulate", "--buildings", "7,16", "--policy", "rbc_tou", "--json"])
    assert args.func(args) == 0
    rows = json.loads(capsys.readouterr().out)
    reference = simulate_policy((7, 16), "test", "rbc_tou", None)
    assert [r["score"] for r in rows] == reference.score.tolist()
    assert [r["price_cost"] for r in rows] == reference.price_cost.tolist()


def test_drive_help_shows_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _run_cli(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for default in ("1.0", "6-11,13,14,16,17", "rbc_tou"):
        assert f"(default: {default})" in text
    assert "$CHORUS_URL" in text and "(default: None)" not in text


def test_progress_is_our_own_line_on_stderr(
    scripted_server: ScriptedServer, capsys: pytest.CaptureFixture[str]
) -> None:
    scripted_server.script(default=Reply(200, act_body([0.0])))
    assert _run_cli(["--url", scripted_server.url, "--buildings", "6", "--hours", "5"]) == 0
    assert capsys.readouterr().err.rstrip().endswith("default: 5/5 h")


def test_progress_redraws_at_most_every_interval() -> None:
    stream = io.StringIO()
    progress = drive_cli.Progress("mean", 1000, stream)
    for _ in range(1000):
        progress.update(1)
    progress.close()
    draws = stream.getvalue().split("\r")[1:]
    assert draws[-1] == "mean: 1000/1000 h\n" and len(draws) < 10


def test_bound_adds_the_hindsight_bound_and_share_of_savings(
    scripted_server: ScriptedServer,
) -> None:
    """Bound and share columns beside every score (a short drive; the share is the formula's)."""
    from clients.sim import oracle

    scripted_server.script(default=Reply(200, act_body([0.25])))
    result = drive(DriveConfig(url=scripted_server.url, buildings=(7,), hours=HOURS))
    bounds = oracle.hindsight_bounds([7], "test")
    assert bounds.set_score == pytest.approx(0.5136, abs=5e-5)  # research/oracle/README.md
    score = result.buildings[0].score
    share = (1.0 - score) / (1.0 - bounds.set_score)
    text = drive_cli.format_result(result, bounds)
    assert text.splitlines()[1].endswith(" bound  share")
    assert text.splitlines()[2].endswith(f" 0.5136 {share:>6.1%}")
    assert f"hindsight bound of the set: 0.5136; share of achievable savings: {share:.1%}" in text
    fields = drive_cli._bound_fields(bounds, 0, score)
    assert fields == {"hindsight_bound": bounds.set_score, "savings_share": pytest.approx(share)}
    assert drive_cli._bound_fields(None, 0, score) == {}
    assert "bound" not in drive_cli.format_result(result)


def test_bound_refuses_a_partial_split(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run_cli(["--buildings", "7", "--bound", "--hours", "5"]) == 2
    assert "--bound is the optimum of the whole split" in capsys.readouterr().err
