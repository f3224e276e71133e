"""`chorus simulate`: table, JSON and CSV outputs, and errors for bad arguments."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from clients.sim import cli as simulate_cli
from clients.sim.baselines import rbc_chorus
from clients.sim.costs import ratio_of_sums_score
from clients.sim.vec_env import VecBatteryEnv


def chorus(*argv: str) -> int:
    """Run `chorus simulate ...` in-process through the same parser as the console script."""
    parser = argparse.ArgumentParser(prog="chorus")
    simulate_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["simulate", *argv])
    code: int = args.func(args)
    return code


def test_table_lists_buildings_and_the_ratio_of_sums(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--buildings", "6-7", "--split", "train", "--policy", "rbc_tou") == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "policy rbc_tou, split train"
    assert [line.split()[0] for line in lines[2:5]] == ["6", "7", "total"]
    price = [float(line.split()[1]) for line in lines[2:5]]
    assert price[2] == pytest.approx(price[0] + price[1], abs=0.011)
    assert "ratio-of-sums score of the 2 buildings" in lines[-1]


def test_json_matches_the_simulator(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--buildings", "3,1", "--split", "train", "--policy", "rbc_chorus", "--json") == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["building"] for r in rows] == [3, 1]
    assert set(rows[0]) == {
        "building",
        "price_cost",
        "emission_cost",
        "noop_price_cost",
        "noop_emission_cost",
        "score",
    }
    env = VecBatteryEnv([3, 1], "train")
    obs, done = env.reset(), False
    while not done:
        step = env.step(rbc_chorus(obs))
        obs, done = step.obs, step.done
    costs = env.costs()
    np.testing.assert_allclose([r["score"] for r in rows], costs.score)
    assert ratio_of_sums_score(costs) < 1.0


def test_out_writes_one_line_per_row_and_building(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "run" / "trajectory.csv"  # the folder is created, as `chorus drive --out`
    assert (
        chorus("--buildings", "2,5", "--split", "train", "--out", str(path.parent), "--json") == 0
    )
    summary = json.loads(capsys.readouterr().out)
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 2 * 3673
    assert rows[0]["row"] == "0" and rows[0]["action"] == "0"  # the uncontrolled hour
    for building, result in zip((2, 5), summary, strict=True):
        own = [r for r in rows if r["building"] == str(building)]
        assert sum(float(r["price_cost"]) for r in own) == pytest.approx(
            result["price_cost"], rel=1e-5
        )


def test_unwritable_out_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    code = chorus("--buildings", "2", "--split", "train", "--out", str(tmp_path / "file"))
    assert code == 1
    assert "cannot write" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--buildings", "6-99"], "building 18 is outside"),
        (["--split", "dev"], "invalid choice: 'dev'"),
        (["--policy", "sac"], "invalid choice: 'sac'"),
    ],
)
def test_bad_arguments_exit_with_a_message(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        chorus(*argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_sdp_is_fitted_on_the_fit_buildings(capsys: pytest.CaptureFixture[str]) -> None:
    from clients.sim.rollout import run_policy
    from clients.sim.sdp import default_policy, fit_on

    assert chorus("--buildings", "7", "--policy", "sdp", "--json") == 0
    default = json.loads(capsys.readouterr().out)[0]["score"]
    expected = run_policy(VecBatteryEnv([7], "test"), default_policy()).score[0]
    assert default == pytest.approx(expected, abs=1e-12)
    assert chorus("--buildings", "7", "--policy", "sdp", "--fit-buildings", "11,13", "--json") == 0
    other = json.loads(capsys.readouterr().out)[0]["score"]
    fitted = fit_on([11, 13], "train")
    assert other == pytest.approx(run_policy(VecBatteryEnv([7], "test"), fitted).score[0])
    assert other != default
    assert chorus("--buildings", "7", "--policy", "sdp") == 0
    assert capsys.readouterr().out.startswith(
        "policy sdp (fitted on buildings 1,2,3,4,5, train split), split test"
    )


def test_fit_buildings_needs_the_sdp(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--policy", "rbc_chorus", "--fit-buildings", "1-5") == 2
    assert "--fit-buildings applies to --policy sdp only" in capsys.readouterr().err
