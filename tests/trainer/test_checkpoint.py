"""Checkpoints hold only data: a crafted one is refused before any of its code runs."""

from __future__ import annotations

import argparse
import pathlib
from pathlib import Path

import numpy as np
import pytest
import torch

from trainer import train_cli
from trainer.checkpoint import (
    CheckpointError,
    load_checkpoint,
    numpy_rng_state,
    restore_numpy_rng,
    save_checkpoint,
)


class WritesMarker:
    """Pickles as a call of ``Path.write_text(marker, "ran")``: it runs if the file is unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[Path, str]]:
        return (pathlib.Path.write_text, (self.marker, "ran"))


def _crafted_checkpoint(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "code_ran"
    path = tmp_path / "checkpoint.pt"
    torch.save({"config": {}, "learner": WritesMarker(marker)}, path)
    return path, marker


def test_a_checkpoint_carrying_code_is_refused_and_the_code_does_not_run(tmp_path: Path) -> None:
    path, marker = _crafted_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=r"refusing checkpoint .*code that would run") as info:
        load_checkpoint(path)
    assert "weights_only" not in str(info.value)  # no advice to load it unsafely
    assert not marker.exists()
    # The payload is real: an unrestricted load would have run it.
    torch.load(path, weights_only=False)
    assert marker.read_text() == "ran"


def test_chorus_export_refuses_a_crafted_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, marker = _crafted_checkpoint(tmp_path)
    parser = argparse.ArgumentParser(prog="chorus")
    train_cli.register(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "bundle"
    args = parser.parse_args(["export", "--checkpoint", str(path), "--out", str(out)])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "refusing checkpoint" in err and "nothing was run" in err
    assert not marker.exists() and not out.exists()


def test_save_refuses_what_would_not_load_and_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    with pytest.raises(TypeError, match=r"state\['history'\]\[0\]\['cost'\] is a numpy.float64"):
        save_checkpoint({"history": [{"cost": np.float64(0.5)}]}, path)
    assert not path.exists()


def test_plain_state_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "run" / "checkpoint.pt"
    state = {
        "weights": torch.arange(6.0).reshape(2, 3),
        "optimizer": {"state": {0: {"step": torch.tensor(3.0)}}, "param_groups": [{"lr": 1e-3}]},
        "counters": (1, 2.5, "x", None, True),
    }
    save_checkpoint(state, path)
    loaded = load_checkpoint(path, required=("weights", "counters"))
    torch.testing.assert_close(loaded["weights"], state["weights"])
    assert loaded["optimizer"]["state"][0]["step"].item() == 3.0
    assert loaded["counters"] == state["counters"]
    with pytest.raises(CheckpointError, match=r"lacks \['history'\]"):
        load_checkpoint(path, required=("history",))


def test_not_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
    torch.save([1, 2], path)
    with pytest.raises(CheckpointError, match="holds a list, not a dict"):
        load_checkpoint(path)


def test_numpy_rng_state_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    rng = np.random.default_rng(12345)
    rng.random(7)
    rng.integers(0, 10, 3)  # leaves a buffered 32-bit half (has_uint32) in some states
    path = tmp_path / "checkpoint.pt"
    save_checkpoint({"numpy_rng": numpy_rng_state(rng)}, path)
    expected = rng.random(5)
    restored = np.random.default_rng(0)
    restore_numpy_rng(restored, load_checkpoint(path)["numpy_rng"])
    np.testing.assert_array_equal(restored.random(5), expected)


def test_chorus_train_refuses_to_resume_from_a_crafted_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, marker = _crafted_checkpoint(tmp_path)
    parser = argparse.ArgumentParser(prog="chorus")
    train_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["train", "--run-dir", str(path.parent), "--max-pass-steps", "4"])
    assert args.func(args) == 2
    assert "refusing checkpoint" in capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "bundle").exists()
