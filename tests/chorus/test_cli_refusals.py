"""Hostile input to the command line gets exit 2 and one line naming the problem, never a traceback.

`chorus compose` with malformed specs (every field's type, unreadable files, FIFOs, non-UTF-8,
NaN, deep nesting), `chorus export` with hostile checkpoints, `python -m trainer.sdp_actor
--history` with hostile CSVs, and the commands that need an extra the README's `make serve` install
lacks (issues #28 item 16 and #32 item 8). A missing extra is made real in a subprocess by
``sys.modules[name] = None``: the import then raises the very ``ModuleNotFoundError`` an install
without that package raises.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import subprocess
import sys
import tomllib
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper

from chorus.cli import main
from clients.sim.sdp import HISTORY_FIELDS
from tests import REPO_ROOT
from tests.service_fixtures import build_test_bundle
from trainer.extras import EXTRA_OF_MODULE, install_hint

REPO = REPO_ROOT
TRAIN_HINT = install_hint("train")
SUBPROCESS_TIMEOUT_S = 120
"""Generous: a subprocess imports numpy, torch and onnx on a shared machine; a FIFO read that
blocks is what the timeout catches."""


def assert_refused(code: int | None, err: str, *fragments: str) -> None:
    """Exit 2, one line on stderr, no traceback, every fragment in that line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def run_module(
    module: str, *args: str, blocked: Sequence[str] = ()
) -> subprocess.CompletedProcess[str]:
    """``python -m module args`` from the repository, with ``blocked`` imports made missing."""
    code = (
        "import runpy, sys\n"
        f"for name in {list(blocked)!r}:\n"
        "    sys.modules[name] = None  # import name -> ModuleNotFoundError, as if not installed\n"
        f"sys.argv = [{module!r}, *sys.argv[1:]]\n"
        f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT_S,
        check=False,
    )


def compose_exit(
    spec: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str], *, raw: bytes | None = None
) -> tuple[int, str]:
    """``chorus compose`` of ``spec`` (JSON) or of the bytes ``raw``: (exit code, stderr)."""
    path = tmp_path / "spec.json"
    path.write_bytes(raw if raw is not None else json.dumps(spec).encode())
    code = main(["compose", str(path), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()
    return code, capsys.readouterr().err


# --- chorus compose -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small format 1 bundle (2 deterministic members, 28 observations)."""
    return build_test_bundle(tmp_path_factory.mktemp("b"), "small", members=2, stochastic=False)


@pytest.fixture(scope="module")
def text_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A file that is neither ONNX nor a checkpoint (what /etc/passwd was in the report)."""
    path = tmp_path_factory.mktemp("t") / "passwd"
    path.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1::/usr/sbin:/bin/false\n")
    return path


SPEC_REFUSALS: list[tuple[str, Callable[[str, str], Any], tuple[str, ...]]] = [
    # (case, spec from (bundle, text file), fragments of the one line)
    (
        "onnx_not_onnx",
        lambda b, t: {"version": "1", "sources": [{"onnx": t}]},
        ("not a valid ONNX",),
    ),
    ("no_version", lambda b, t: {"sources": [{"bundle": b}]}, ("version: Field required",)),
    ("source_int", lambda b, t: {"version": "1", "sources": [1]}, ("sources[0]: a source is",)),
    ("source_null", lambda b, t: {"version": "1", "sources": [None]}, ("sources[0]",)),
    (
        "sources_object",
        lambda b, t: {"version": "1", "sources": {"bundle": b}},
        ("sources: Input should be a valid list",),
    ),
    (
        "bundle_int",
        lambda b, t: {"version": "1", "sources": [{"bundle": 5}]},
        ("sources[0].bundle: Input should be a valid string, got 5",),
    ),
    (
        "training_list",
        lambda b, t: {"version": "1", "sources": [{"bundle": b}], "training": [1]},
        ("training: Input should be a valid dictionary",),
    ),
    (
        "version_list",
        lambda b, t: {"version": [1], "sources": [{"bundle": b}]},
        ("version: Input should be a valid string",),
    ),
    (
        "members_bool",  # was taken as member 1
        lambda b, t: {"version": "1", "sources": [{"bundle": b, "members": [True]}]},
        ("sources[0].members[0]: Input should be a valid integer, got True",),
    ),
    (
        "members_string",  # was taken as members [0, 1]
        lambda b, t: {"version": "1", "sources": [{"bundle": b, "members": "01"}]},
        ("sources[0].members: Input should be a valid list",),
    ),
    (
        "members_float",  # was taken as member 0
        lambda b, t: {"version": "1", "sources": [{"bundle": b, "members": [0.5]}]},
        ("sources[0].members[0]: Input should be a valid integer, got 0.5",),
    ),
    (
        "unknown_key",  # was ignored
        lambda b, t: {"version": "1", "sources": [{"bundle": b, "member": [0]}]},
        ("sources[0]: unknown keys ['member']",),
    ),
    (
        "planner_label_int",  # was written as "3"
        lambda b, t: {
            "version": "1",
            "sources": [{"bundle": b}],
            "planner": {"bundle": b, "blend": 0.5, "label": 3},
        },
        ("planner.label: Input should be a valid string, got 3",),
    ),
    (
        "declaration_type",
        lambda b, t: {"version": "1", "sources": [{"onnx": t, "obs_mean": "x"}]},
        ("sources[0].obs_mean: Input should be a valid list",),
    ),
    (
        "checkpoint_not_torch",
        lambda b, t: {"version": "1", "sources": [{"checkpoint": t}]},
        ("cannot read checkpoint", "not a torch checkpoint"),
    ),
    (
        "bad_name",  # a pydantic traceback of four lines
        lambda b, t: {"name": "../x", "version": "1", "sources": [{"bundle": b}]},
        ("the composed manifest is invalid: name: bundle name '../x' must match",),
    ),
    (
        "bad_strategy",
        lambda b, t: {"version": "1", "default_strategy": "bogus", "sources": [{"bundle": b}]},
        ("default_strategy 'bogus' is not supported",),
    ),
    (
        "two_bad_sources",  # every malformed field is named, not only the first
        lambda b, t: {"version": "1", "sources": [{"bundle": 1}, {"onnx": t, "output": 2}]},
        ("sources[0].bundle", "sources[1].output"),
    ),
]


@pytest.mark.parametrize(
    ("make", "fragments"),
    [case[1:] for case in SPEC_REFUSALS],
    ids=[case[0] for case in SPEC_REFUSALS],
)
def test_compose_refuses_a_malformed_spec_in_one_line(
    make: Callable[[str, str], Any],
    fragments: tuple[str, ...],
    bundle: Path,
    text_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, err = compose_exit(make(str(bundle), str(text_file)), tmp_path, capsys)
    assert_refused(code, err, "chorus compose: ", *fragments)


@pytest.mark.parametrize(
    ("raw", "fragment"),
    [
        (b"[" * 100_000, "maximum recursion depth"),
        (b'{"version": "\xff", "sources": []}', "not a readable JSON compose spec: 'utf-8'"),
        (b'{"version": "1", "sources": [], "training": {"x": NaN}}', "NaN is not a JSON number"),
    ],
    ids=["deep_nesting", "not_utf8", "nan"],
)
def test_compose_refuses_an_unreadable_spec_file_naming_it(
    raw: bytes, fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = compose_exit(None, tmp_path, capsys, raw=raw)
    assert_refused(code, err, str(tmp_path / "spec.json"), fragment)


def test_compose_refuses_inverted_action_bounds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.bundles.test_heterogeneous import SB3_INPUTS, export_sb3_actor

    actor = tmp_path / "actor.onnx"
    export_sb3_actor(actor, metadata={"observation_names": list(SB3_INPUTS)})
    spec = {
        "version": "1",
        "sources": [{"onnx": str(actor), "action_low": [1.0], "action_high": [-1.0]}],
    }
    code, err = compose_exit(spec, tmp_path, capsys)
    assert_refused(code, err, f"{actor}: action_low [1.0] must lie below action_high")


def test_compose_refuses_an_output_that_is_a_file(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"version": "1", "sources": [{"bundle": str(bundle)}]}))
    (tmp_path / "file").write_text("")
    code = main(["compose", str(spec), "--out", str(tmp_path / "file")])
    assert_refused(code, capsys.readouterr().err, f"cannot write {tmp_path / 'file'}")


def _with_graph(tmp_path: Path, name: str, graph: bytes, members: int = 2) -> Path:
    """A bundle whose ensemble.onnx is ``graph``, its manifest's hash (and member count) fitting."""
    bundle = build_test_bundle(tmp_path / name, name, members=members, stochastic=False)
    (bundle / "ensemble.onnx").write_bytes(graph)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["ensemble.onnx"] = hashlib.sha256(graph).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    return bundle


def _identity_graph(opset: int | None = None) -> bytes:
    """observation [batch, 28] -> action [batch, 28]: no bundle's graph."""
    graph = helper.make_graph(
        [helper.make_node("Identity", ["observation"], ["action"])],
        "identity",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", 28])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 28])],
    )
    opsets = None if opset is None else [helper.make_opsetid("", opset)]
    return helper.make_model(graph, opset_imports=opsets).SerializeToString()


@pytest.mark.parametrize(
    ("role", "graph", "fragment"),
    [
        ("source", b"\x08\x01not a graph\xff", "ensemble.onnx is not an ONNX graph"),
        ("source", _identity_graph(17), "ensemble.onnx is not a format 1 stacked graph"),
        ("planner", _identity_graph(), "the composed bundle (its graph or planner): "),
    ],
    ids=["source_garbage", "source_not_stacked", "planner_onnxruntime_refuses"],
)
def test_compose_refuses_a_bundle_whose_graph_is_not_one(
    role: str,
    graph: bytes,
    fragment: str,
    bundle: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The hash fits (the manifest was written for this file): the graph itself is wrong."""
    odd = _with_graph(tmp_path, "odd", graph, members=1 if role == "planner" else 2)
    spec: dict[str, Any] = {"version": "1", "sources": [{"bundle": str(odd)}]}
    if role == "planner":
        spec = {"version": "1", "sources": [{"bundle": str(bundle)}]}
        spec["planner"] = {"bundle": str(odd), "blend": 0.5}
    code, err = compose_exit(spec, tmp_path, capsys)
    assert_refused(code, err, fragment)


# --- chorus export --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real TD3 checkpoint of one tiny member (seconds)."""
    from trainer.algorithms import train
    from trainer.config import TD3Config

    config = TD3Config(
        members=1,
        episodes=1,
        buildings=(1,),
        observation_steps=40,
        max_pass_steps=120,
        hidden_sizes=(16, 16),
        critic_hidden_sizes=(16, 16),
        batch_size=16,
    )
    run_dir = tmp_path_factory.mktemp("td3")
    train(config, run_dir)
    return run_dir / "checkpoint.pt"


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"algorithm": ["td3"]}, "was written by algorithm ['td3']"),
        ({"history": [1]}, "history must be a list of pass records"),
        ({"history": [{}]}, "history must be a list of pass records"),
    ],
    ids=["algorithm_list", "history_of_ints", "history_without_episodes"],
)
def test_export_refuses_a_hostile_checkpoint(
    change: dict[str, Any],
    fragment: str,
    checkpoint: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    hostile = tmp_path / "checkpoint.pt"
    torch.save(torch.load(checkpoint, weights_only=True) | change, hostile)
    code = main(["export", "--checkpoint", str(hostile), "--out", str(tmp_path / "out")])
    assert_refused(code, capsys.readouterr().err, "chorus export: ", str(hostile), fragment)
    assert not (tmp_path / "out").exists()


def test_export_names_a_config_field_of_the_wrong_type(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = torch.load(checkpoint, weights_only=True)
    state["config"] = state["config"] | {"members": "2", "hidden_sizes": ["16"]}
    torch.save(state, tmp_path / "checkpoint.pt")
    argv = ["export", "--checkpoint", str(tmp_path / "checkpoint.pt"), "--out", str(tmp_path / "o")]
    assert_refused(
        main(argv),
        capsys.readouterr().err,
        "TD3Config: members: Input should be a valid integer, got '2'",
        "hidden_sizes[0]: Input should be a valid integer, got '16'",
    )


def test_export_refuses_a_file_that_is_no_checkpoint(
    text_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["export", "--checkpoint", str(text_file), "--out", str(tmp_path / "out")])
    assert_refused(code, capsys.readouterr().err, f"cannot read checkpoint {text_file}")


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        (["--model", "../x"], "name: bundle name '../x' must match"),
        (["--out", "{file}"], "cannot write"),
    ],
    ids=["bad_model_name", "out_is_a_file"],
)
def test_export_refuses_what_it_cannot_write(
    options: list[str],
    fragment: str,
    checkpoint: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "file").write_text("")
    argv = ["export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "out")]
    argv += [o.format(file=tmp_path / "file") for o in options]
    assert_refused(main(argv), capsys.readouterr().err, "chorus export: ", fragment)


# --- FIFOs: a read that would block forever is refused ------------------------------------------


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / "fifo"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("kind", ["spec", "onnx", "checkpoint"])
def test_compose_refuses_a_fifo(kind: str, fifo: Path, tmp_path: Path) -> None:
    spec = fifo
    if kind != "spec":
        spec = tmp_path / "spec.json"
        spec.write_text(json.dumps({"version": "1", "sources": [{kind: str(fifo)}]}))
    result = run_module("chorus.cli", "compose", str(spec), "--out", str(tmp_path / "out"))
    assert_refused(result.returncode, result.stderr, str(fifo), "no regular file")


def test_the_actor_command_refuses_a_fifo_history(fifo: Path, tmp_path: Path) -> None:
    result = run_module(
        "trainer.sdp_actor", "--out", str(tmp_path / "x.onnx"), "--history", str(fifo)
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"--history: {fifo}: no regular file there" in result.stderr


# --- python -m trainer.sdp_actor --history -------------------------------------------------------


def _write_history(path: Path, rows: int, encoding: str = "utf-8") -> None:
    """``hour`` first: a byte order mark sticks to the first column's name."""
    assert HISTORY_FIELDS[0] == "hour"
    with path.open("w", newline="", encoding=encoding) as handle:
        writer = csv.writer(handle)
        writer.writerow(HISTORY_FIELDS)
        for i in range(rows):
            writer.writerow([i % 24 + 1, 0.5 + 0.01 * i, 0.1, 0.22, 0.4])


def test_a_history_with_a_byte_order_mark_reads_as_without(tmp_path: Path) -> None:
    from trainer.sdp_actor import read_history

    _write_history(tmp_path / "plain.csv", 30)
    _write_history(tmp_path / "bom.csv", 30, encoding="utf-8-sig")
    assert (tmp_path / "bom.csv").read_bytes().startswith(b"\xef\xbb\xbf")
    plain = read_history(tmp_path / "plain.csv")
    np.testing.assert_array_equal(read_history(tmp_path / "bom.csv"), plain)
    assert plain.shape[0] == 30 and np.isfinite(plain).sum() == 30 * len(HISTORY_FIELDS)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (
            ",".join(HISTORY_FIELDS).encode() + b"\n1," + b"9" * 140_000 + b",0,0,0\n",
            "line 2: not CSV: field larger than field limit",
        ),
        (",".join(HISTORY_FIELDS).encode() + b"\n1,\xe9,0,0,0\n", "not UTF-8 text"),
    ],
    ids=["field_over_the_csv_limit", "latin1"],
)
def test_the_actor_command_refuses_an_unreadable_history(
    content: bytes, fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trainer.sdp_actor import main as actor_main

    history = tmp_path / "home.csv"
    history.write_bytes(content)
    with pytest.raises(SystemExit) as exit_info:
        actor_main(["--out", str(tmp_path / "x.onnx"), "--history", str(history)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"--history: {history}" in err and fragment in err
    assert not (tmp_path / "x.onnx").exists()


@pytest.mark.parametrize(
    ("out", "fragment"),
    [("{tmp}", "is a directory"), ("{tmp}/file/x.onnx", "cannot write")],
    ids=["a_directory", "under_a_file"],
)
def test_the_actor_command_refuses_an_out_it_cannot_write(
    out: str, fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trainer.sdp_actor import main as actor_main

    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as exit_info:
        actor_main(["--out", out.format(tmp=tmp_path)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--out: " in err and str(tmp_path) in err
    assert fragment in err and "Traceback" not in err


# --- the extras a command needs (the README's `make serve` installs `serve` only) ----------------


def test_the_oracle_without_scipy_names_the_extra(tmp_path: Path) -> None:
    result = run_module(
        "chorus.cli", "simulate", "--policy", "oracle", "--buildings", "6", blocked=["scipy"]
    )
    assert_refused(result.returncode, result.stderr, "chorus simulate: ", "scipy", TRAIN_HINT)


def test_the_bound_without_scipy_is_a_note_not_a_traceback() -> None:
    result = run_module(
        "chorus.cli",
        "simulate",
        "--bound",
        "--buildings",
        "6",
        "--split",
        "train",
        blocked=["scipy"],
    )
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    assert "no share of achievable savings" in result.stderr and TRAIN_HINT in result.stderr
    assert "ratio-of-sums score" in result.stdout


@pytest.mark.parametrize("missing", ["onnx", "torch"])
def test_the_actor_command_without_the_train_extra_names_it(missing: str, tmp_path: Path) -> None:
    result = run_module("trainer.sdp_actor", "--out", str(tmp_path / "x.onnx"), blocked=[missing])
    assert_refused(
        result.returncode,
        result.stderr,
        f"python -m trainer.sdp_actor: needs {missing!r} (train extra): {TRAIN_HINT}",
    )
    assert not (tmp_path / "x.onnx").exists()


def test_a_command_without_its_own_check_still_names_the_extra(
    checkpoint: Path, tmp_path: Path
) -> None:
    """`chorus compose` of a checkpoint imports torch late, past its onnx check: `chorus`'s
    entry point turns the ModuleNotFoundError into the one-line refusal."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"version": "1", "sources": [{"checkpoint": str(checkpoint)}]}))
    result = run_module(
        "chorus.cli", "compose", str(spec), "--out", str(tmp_path / "out"), blocked=["torch"]
    )
    assert_refused(
        result.returncode,
        result.stderr,
        f"chorus compose: needs 'torch' (train extra): {TRAIN_HINT}",
    )


def test_each_module_is_named_with_the_extra_that_installs_it() -> None:
    """`trainer.extras.EXTRA_OF_MODULE` against pyproject.toml: the distribution of each module
    is a direct requirement of the extra the message names."""
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    distributions = metadata.packages_distributions()

    def name(requirement: str) -> str:
        for stop in "[<>=! ;":
            requirement = requirement.split(stop)[0]
        return requirement.strip().lower().replace("_", "-")

    for module, extra in EXTRA_OF_MODULE.items():
        provided = {d.lower().replace("_", "-") for d in distributions.get(module, [])}
        assert provided, f"{module} is not installed in the dev environment"
        assert provided & {name(r) for r in extras[extra]}, (module, extra, provided)
