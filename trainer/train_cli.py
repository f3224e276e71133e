"""``chorus train``, ``chorus export`` and ``chorus evaluate`` (docs/design.md §5.1).

Nothing here imports torch: ``register`` must work with only the ``serve`` extra installed. The
training options are generated from the torch-free config class of the chosen algorithm
(``trainer.algorithms.CONFIGS``: one option per field, help from the docstring under it), so
``chorus train [--algorithm NAME] --help`` documents every hyperparameter; ``run_*`` import the
training code and say which extra to install when it is missing.

argparse must know the algorithm before it can build ``train``'s options, so ``chorus`` reads
``--algorithm`` from the command line first (:func:`requested_algorithm`) and ``register`` adds that
algorithm's options only: ``--diversity-lambda`` with ``--algorithm td3`` is an unknown option,
not a silently ignored one.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import json
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from clients.cli_options import add_model_options
from trainer.algorithms import CONFIGS, DEFAULT_ALGORITHM
from trainer.config import SACConfig, field_docs
from trainer.extras import install_hint
from trainer.zeroshot.engines import CLUSTER_EXTRA_HINT, ENGINES, EngineError

TRAIN_EXTRA_HINT = install_hint("train")
"""What to install when a training command finds torch (or scipy, matplotlib, tqdm) missing."""

DEFAULT_RUN_DIR = Path("runs/train")
DEFAULT_PROTOCOL_DIR = Path("runs/protocol")
DEFAULT_RESULTS_DIR = Path("research/training")

PROTOCOL_FIELDS = frozenset({"seed", "fold", "members", "diversity_lambda"})
"""Config fields that ``chorus evaluate`` sets itself for each run."""

CITYLEARN_ENV = "citylearn"
"""``--env``'s default: the CityLearn battery task of every ``--algorithm``."""

GYM_OPTIONS = "action_ensemble"
"""What :func:`requested_algorithm` returns for ``--env <Gymnasium id>``: ``train`` then takes
seed 001's action-ensemble options (``trainer.member_specs.ActionEnsembleConfig``)."""

GYM_EXCLUDED = frozenset({"env_id"})
"""ActionEnsembleConfig fields set from other options (``--env``)."""


def _parse_bool(text: str) -> bool:
    """``true``/``false`` (also ``1``/``0``, ``yes``/``no``) for boolean config options."""
    value = text.strip().lower()
    if value in ("true", "1", "yes"):
        return True
    if value in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _option_type(annotation: Any) -> tuple[Callable[[str], Any], str | int | None]:
    """The argparse ``type`` and ``nargs`` of a config field's type.

    ``tuple[int, ...]`` takes one or more values; ``tuple[str, ...]`` zero or more (an empty list
    of ignored observations is meaningful); a fixed-length ``tuple[float, float]`` exactly two.
    An optional ``float | None`` takes one value and stays None when the option is not given.
    """
    optional = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(optional) == 1:
        return _option_type(optional[0])
    if typing.get_origin(annotation) is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0], "*" if args[0] is str else "+"
        if len(set(args)) == 1:
            return args[0], len(args)
    if annotation is bool:
        return _parse_bool, None
    if annotation in (int, float, str):
        return annotation, None
    raise TypeError(f"no command-line option for a config field of type {annotation!r}")


def add_config_options(
    parser: argparse.ArgumentParser,
    config_cls: type = SACConfig,
    exclude: frozenset[str] = frozenset(),
) -> None:
    """Add one ``--option`` per field of ``config_cls`` (``--hidden-sizes 256 256``)."""
    group = parser.add_argument_group(
        f"training hyperparameters ({config_cls.__module__}.{config_cls.__name__})"
    )
    hints = typing.get_type_hints(config_cls)
    docs = field_docs(config_cls)
    for field in dataclasses.fields(config_cls):
        if field.name in exclude:
            continue
        kind, nargs = _option_type(hints[field.name])
        default = list(field.default) if isinstance(field.default, tuple) else field.default
        group.add_argument(
            f"--{field.name.replace('_', '-')}",
            dest=field.name,
            type=kind,
            nargs=nargs,
            default=default,
            metavar=getattr(kind, "__name__", "bool").removeprefix("_parse_").upper(),
            # argparse %-formats help strings; a literal % in a docstring must be doubled.
            help=f"{docs[field.name]} (default: {field.default})".replace("%", "%%"),
        )


def config_kwargs(
    args: argparse.Namespace,
    config_cls: type = SACConfig,
    exclude: frozenset[str] = frozenset(),
) -> dict[str, Any]:
    """The parsed options of ``config_cls``'s fields as its keyword arguments."""
    values = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(config_cls)
        if f.name not in exclude
    }
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


ALGORITHM_HELP: dict[str, str] = {
    "sac": "SAC actors with one shared critic and DvD diversity (paper 000)",
    "td3": "independent TD3 members (seed 001's settings)",
    "ddpg": "independent DDPG members (seed 001's settings)",
    "ppo": "independent PPO members (RLlib's defaults, seed 002)",
}


def requested_algorithm(argv: Sequence[str] | None = None) -> str:
    """The ``--algorithm`` of a ``chorus train`` command line (``argv`` None: ``sys.argv``).

    The default for any other command line, or when the option is absent; an unknown name is
    left for the real parser to refuse (it lists the choices).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    # The root parser takes no option with a value, so the first positional is the command.
    command = next((i for i, a in enumerate(args) if not a.startswith("-")), None)
    if command is None or args[command] != "train":
        return DEFAULT_ALGORITHM
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algorithm", default=DEFAULT_ALGORITHM)
    pre.add_argument("--env", default=CITYLEARN_ENV)
    known, _ = pre.parse_known_args(args[command + 1 :])
    if known.env != CITYLEARN_ENV:
        return GYM_OPTIONS
    return known.algorithm if known.algorithm in CONFIGS else DEFAULT_ALGORITHM


def register(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    algorithm: str = DEFAULT_ALGORITHM,
) -> None:
    """Add ``train`` (with ``algorithm``'s options), ``export`` and ``evaluate`` to ``chorus``."""
    fmt = argparse.RawDescriptionHelpFormatter
    choices = "\n".join(f"  {name:5} {text}" for name, text in ALGORITHM_HELP.items())
    train = sub.add_parser(
        "train",
        formatter_class=fmt,
        help="train an ensemble (SAC+DvD, TD3, DDPG or PPO) and export it",
        description="Train an N-member ensemble on a fold's 5 source buildings, test it "
        "zero-shot on the other 10\nafter every pass and checkpoint it (rerun to resume), "
        f"then export the bundle.\n\n--algorithm picks the trainer:\n{choices}\n\n"
        f"The hyperparameter options below are {algorithm}'s; each algorithm has its own\n"
        "(`chorus train --algorithm td3 --help` lists TD3's).",
    )
    train.add_argument(
        "--algorithm",
        choices=sorted(CONFIGS),
        default=DEFAULT_ALGORITHM,
        help=f"the trainer; it decides which hyperparameter options exist "
        f"(default: {DEFAULT_ALGORITHM})",
    )
    train.add_argument(
        "--env",
        default=CITYLEARN_ENV,
        help="citylearn, or a Gymnasium env id with a continuous action space (Pendulum-v1): "
        "then DDPG members of seed 001 (trainer.action_ensemble) in --mode independent, "
        "alternately_persistent or online, and these options are that trainer's "
        f"(default: {CITYLEARN_ENV})",
    )
    if algorithm == GYM_OPTIONS:
        from trainer.member_specs import ActionEnsembleConfig

        add_config_options(train, ActionEnsembleConfig, exclude=GYM_EXCLUDED)
        train.set_defaults(algorithm="ddpg")  # the only members seed 001 ensembles
        train.add_argument("--members", type=int, default=4, help="N alike members (default: 4)")
        train.add_argument(
            "--specs",
            type=Path,
            default=None,
            help="JSON list of member specs (trainer.member_specs.MemberSpec fields), or an "
            'object with a "specs" list (a research/seed001 run); overrides --members',
        )
    else:
        add_config_options(train, CONFIGS[algorithm])
    train.add_argument(
        "--run-dir",
        type=Path,
        default=DEFAULT_RUN_DIR,
        help=f"checkpoint and history directory; resumed if it holds a checkpoint "
        f"(default: {DEFAULT_RUN_DIR})",
    )
    _add_bundle_options(train, required_out=False)
    train.set_defaults(func=run_train, options_of=algorithm)

    export = sub.add_parser(
        "export",
        help="export a training checkpoint as a model bundle",
        description="Convert a checkpoint's members (any --algorithm: the checkpoint names "
        "its own) to one ONNX graph, check it (onnx.checker, onnxruntime vs torch ≤ 1e-5) "
        "and write the bundle.",
    )
    export.add_argument(
        "--checkpoint", type=Path, required=True, help="checkpoint.pt written by chorus train"
    )
    _add_bundle_options(export, required_out=True)
    export.set_defaults(func=run_export)

    evaluate = sub.add_parser(
        "evaluate",
        help="run the paper's protocol: folds × trials × methods",
        description="Train and evaluate every (method, fold, trial) run in parallel "
        "processes, resuming unfinished runs, then write the results table "
        "(paper Tables 1–2, Mann–Whitney U p-values) and figures.",
    )
    evaluate.add_argument(
        "--folds", type=int, nargs="+", default=[1, 2, 3], help="folds 1–3 (default: 1 2 3)"
    )
    evaluate.add_argument(
        "--trials", type=int, default=5, help="seeds per fold and method (default: 5)"
    )
    evaluate.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help="single, non_diverse, diverse_<λ>, randomised (diverse_0.4 with randomised load "
        "and PV) (SAC), td3, ddpg, ppo (N=4 each), specialised "
        "(one TD3 member per source building), heterogeneous (diverse_0.4 + td3 + ppo "
        "composed), gated (a selection model over diverse_0.4); the runs a method is built "
        "from are trained first (default: single non_diverse diverse_0.2 diverse_0.4 "
        "diverse_0.6 diverse_0.8)",
    )
    evaluate.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs trained at the same time (default: 1); with --engine ray and no "
        "--ray-address, the local Ray instance's CPUs (a cluster's own CPUs decide there)",
    )
    evaluate.add_argument(
        "--engine",
        choices=ENGINES,
        default="local",
        help="local: processes on this machine; ray: one Ray task per run (its torch_threads "
        f"CPUs), for clusters ({CLUSTER_EXTRA_HINT}; --runs-dir must then be on a filesystem "
        "every Ray node sees, at the same path, and every node needs the same chorus install) "
        "(default: local)",
    )
    evaluate.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="with --engine ray: 'auto' (this machine is a node of a running cluster) or "
        "ray://HEAD:10001 (Ray client) to use a cluster (default: start a local Ray instance)",
    )
    evaluate.add_argument(
        "--runs-dir",
        type=Path,
        default=DEFAULT_PROTOCOL_DIR,
        help=f"per-run checkpoints and histories (default: {DEFAULT_PROTOCOL_DIR})",
    )
    evaluate.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_RESULTS_DIR,
        help=f"where results.md, results.json and the figures go (default: {DEFAULT_RESULTS_DIR})",
    )
    evaluate.add_argument(
        "--report-only",
        action="store_true",
        help="do not train; write the report from the finished runs in --runs-dir",
    )
    evaluate.add_argument(
        "--bound",
        action="store_true",
        help="also report the hindsight bound of each fold's targets and every method's share of "
        "achievable savings, (1 - score) / (1 - bound) (10 LPs per fold, ~5 s each fold)",
    )
    add_config_options(evaluate, exclude=PROTOCOL_FIELDS)
    evaluate.set_defaults(func=run_evaluate)


def _add_bundle_options(parser: argparse.ArgumentParser, required_out: bool) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        required=required_out,
        default=None,
        help="bundle directory to write" + ("" if required_out else " (default: RUN_DIR/bundle)"),
    )
    add_model_options(
        parser,
        default="default",
        name_help="model (bundle) name in the manifest, as the server and `chorus drive --model` "
        "call it (default: default)",
        version_help="model (bundle) version (default: today's date, YYYY-MM-DD.1)",
    )


def _training_imports_missing() -> str | None:
    for module in ("torch", "scipy", "matplotlib", "tqdm"):
        if importlib.util.find_spec(module) is None:
            return module
    return None


def _require_training_extra() -> bool:
    missing = _training_imports_missing()
    if missing is not None:
        print(
            f"chorus: this command needs {missing!r} (train extra): {TRAIN_EXTRA_HINT}",
            file=sys.stderr,
        )
        return False
    return True


def _version(args: argparse.Namespace) -> str:
    return args.version or f"{datetime.datetime.now(datetime.UTC).date().isoformat()}.1"


def run_train(args: argparse.Namespace) -> int:
    """``chorus train``: train (resuming), then export the bundle."""
    if not _require_training_extra():
        return 2
    from tqdm import tqdm

    from trainer import algorithms
    from trainer.checkpoint import CHECKPOINT_NAME, CheckpointError

    if args.options_of == GYM_OPTIONS:
        return run_train_gym(args)
    if args.algorithm != args.options_of:  # only if the pre-parse misread the command line
        print(
            f"chorus train: options were built for {args.options_of}, not {args.algorithm}; "
            "spell --algorithm out in full",
            file=sys.stderr,
        )
        return 2
    config_cls = CONFIGS[args.algorithm]
    try:
        config = config_cls(**config_kwargs(args, config_cls))
        _check_resumable(args.run_dir / CHECKPOINT_NAME, args.algorithm)
    except (ValueError, CheckpointError) as exc:
        print(f"chorus train: {exc}", file=sys.stderr)
        return 2
    with tqdm(total=config.total_passes, desc=f"{args.algorithm} passes") as bar:

        def on_pass(record: dict[str, Any]) -> None:
            bar.update(record["pass"] - bar.n)  # a resumed run starts past 0
            tested = [k for k in record if k.startswith("charts/test_cost/")]
            if tested:  # the first strategy: sigma_weighted, or mean for deterministic members
                bar.set_postfix(episodes=record["episodes"], test=f"{record[tested[0]]:.4f}")

        try:
            result = algorithms.train(config, args.run_dir, on_pass=on_pass)
        except CheckpointError as exc:  # the run dir's checkpoint is not one to resume from
            print(f"chorus train: {exc}", file=sys.stderr)
            return 2
    (args.run_dir / "history.json").write_text(json.dumps(result.history) + "\n")
    out = args.out or args.run_dir / "bundle"
    algorithms.export(
        result, out, name=args.name, version=_version(args), training=reached_costs(result.history)
    )
    print(f"checkpoint {args.run_dir / CHECKPOINT_NAME}; bundle written to {out}")
    return 0


def run_train_gym(args: argparse.Namespace) -> int:
    """``chorus train --env <Gymnasium id>``: seed 001's DDPG action ensemble, then its bundle."""
    from trainer.action_ensemble import ActionEnsembleTrainer, export_bundle
    from trainer.member_specs import ActionEnsembleConfig, MemberSpec

    if args.algorithm != "ddpg":
        print(f"chorus train: --env {args.env} trains DDPG members only", file=sys.stderr)
        return 2
    try:
        config = ActionEnsembleConfig(
            env_id=args.env, **config_kwargs(args, ActionEnsembleConfig, GYM_EXCLUDED)
        )
        if args.specs is None:
            specs = [MemberSpec()] * args.members
        else:
            data = json.loads(args.specs.read_text())
            entries = data["specs"] if isinstance(data, dict) else data
            specs = [MemberSpec.from_dict(entry) for entry in entries]
        trainer = ActionEnsembleTrainer(config, specs)
    except (ValueError, TypeError, KeyError, OSError) as exc:
        print(f"chorus train: {exc}", file=sys.stderr)
        return 2
    history = trainer.train(
        on_episode=lambda r: print(f"episode {r['episode']}: {r['test_return']}")
    )
    args.run_dir.mkdir(parents=True, exist_ok=True)
    (args.run_dir / "history.json").write_text(json.dumps(history) + "\n")
    out = args.out or args.run_dir / "bundle"
    export_bundle(
        trainer, out, name=args.name, version=_version(args), default_strategy="data_center"
    )
    print(f"history {args.run_dir / 'history.json'}; bundle written to {out}")
    return 0


def _check_resumable(checkpoint: Path, algorithm: str) -> None:
    """Refuse to resume another algorithm's run, naming both (before any training starts).

    Raises:
        CheckpointError: ``checkpoint`` exists and was written by another algorithm's trainer.
    """
    if not checkpoint.exists():
        return
    from trainer.algorithms import checkpoint_algorithm
    from trainer.checkpoint import CheckpointError, load_checkpoint

    written_by = checkpoint_algorithm(load_checkpoint(checkpoint, required=("config",)), checkpoint)
    if written_by != algorithm:
        raise CheckpointError(
            f"{checkpoint} is a {written_by} run; resume it with --algorithm {written_by} "
            "or pass another --run-dir"
        )


def reached_costs(history: list[dict[str, Any]]) -> dict[str, Any]:
    """Manifest provenance: the final pass's test and train costs."""
    final = history[-1]
    keys = [k for k in final if k.startswith("charts/test_cost/") or k == "charts/train_cost"]
    return {
        "episodes_completed": final["episodes"],
        "test_split": "test",
        **{k: final[k] for k in keys},
    }


def run_export(args: argparse.Namespace) -> int:
    """``chorus export``: checkpoint → bundle."""
    if not _require_training_extra():
        return 2
    from trainer import algorithms
    from trainer.checkpoint import CheckpointError
    from trainer.validation import one_line

    if not args.checkpoint.is_file():
        print(f"chorus export: no checkpoint at {args.checkpoint}", file=sys.stderr)
        return 2
    try:
        result = algorithms.result_from_checkpoint(args.checkpoint)
    except CheckpointError as exc:
        print(f"chorus export: {exc}", file=sys.stderr)
        return 2
    training = reached_costs(result.history) if result.history else {}
    try:
        algorithms.export(
            result, args.out, name=args.name, version=_version(args), training=training
        )
    except ValueError as exc:  # e.g. a --model name the manifest refuses
        print(f"chorus export: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"chorus export: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"bundle written to {args.out}")
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    """``chorus evaluate``: the protocol, then the report."""
    if not _require_training_extra():
        return 2
    from trainer.zeroshot import report, runs

    try:
        methods = args.methods or list(runs.DEFAULT_METHODS)
        specs = runs.run_specs(methods, args.folds, args.trials)
        base = SACConfig(**config_kwargs(args, exclude=PROTOCOL_FIELDS))
    except ValueError as exc:
        print(f"chorus evaluate: {exc}", file=sys.stderr)
        return 2
    if args.ray_address is not None and args.engine != "ray":
        print("chorus evaluate: --ray-address needs --engine ray", file=sys.stderr)
        return 2
    if not args.report_only:
        try:
            runs.run_protocol(
                specs,
                base,
                args.runs_dir,
                jobs=args.jobs,
                engine=args.engine,
                ray_address=args.ray_address,
            )
        except EngineError as exc:
            print(f"chorus evaluate: {exc}", file=sys.stderr)
            return 2
    try:
        written = report.write_report(args.runs_dir, args.out, args.folds, bound=args.bound)
    except ValueError as exc:
        print(f"chorus evaluate: {exc}", file=sys.stderr)
        return 2
    print(f"report written to {written}")
    return 0
