"""The embedded default bundle, chosen by the protocol's statistics (issue #14.3).

    PYTHONPATH=. .venv/bin/python docs/results/training/protocol_3folds/make_default.py [--write]

1. **Method and strategy**: among the protocol's SAC ensembles (``assemble.gather()``: every
   committed 40-episode run of every fold) that have runs on every fold reached so far, under
   σ-weighted and min-σ, the lowest mean test cost
   over all their runs, with its trial count per fold and the one-sided Mann–Whitney p that it is
   lower than the runner-up and than the paper's diverse σ-weighted ensemble.
2. **Which trial ships**: the default has always been a fold-1 model (trained on buildings 1–5),
   so the candidates are that method's fold-1 bundles; the one with the lowest cost on the
   *sources'* train split under the chosen strategy ships. No target score chooses it.
3. ``--write``: copy it to ``service/models/default`` as bundle ``default``, version
   :data:`VERSION`, default strategy the chosen one. Only ``name``, ``version`` and
   ``default_strategy`` of its manifest change (``ensemble.onnx`` and its hash do not), and the
   result is read back by the service's own manifest reader.

It then prints the shipped bundle's fold-1 test cost (the number ``chorus drive`` over HTTP must
reproduce), without and behind the controller's discharge guard (share 1.0, fixed before).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

from clients.sim.splits import sources, targets
from exporter.evaluation import bundle_members_fn, evaluate_ensemble
from exporter.protocol.runs import method
from exporter.significance import p_values
from service.bundle import read_manifest

HERE = Path(__file__).parent
ROOT = HERE.parents[3]
DEFAULT = ROOT / "service" / "models" / "default"
VERSION = "2026-12-18.2"
STRATEGIES = ("sigma_weighted", "min_sigma")
CANDIDATE_BUNDLES = {
    "randomised": sorted((HERE.parent / "domain_randomization").glob("bundle_trial*")),
}
"""Each method's committed fold-1 bundles (the unrandomised 40-episode diverse bundles of fold 1
were not kept but for two trials of issue #11's table, so that method could not ship one)."""


def _assemble() -> ModuleType:
    spec = importlib.util.spec_from_file_location("assemble", HERE / "assemble.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def choose_method() -> tuple[str, str]:
    """The (method, strategy) with the lowest pooled final test cost, printed with its rivals."""
    gathered = _assemble().gather()
    folds = {r.fold for r in gathered}
    # Candidates run on every fold the protocol has reached: the λ sweep's other λ (fold 1, one
    # trial each) cannot be chosen by statistics that have none of the other folds.
    covering = {
        m
        for m in {r.method for r in gathered}
        if {r.fold for r in gathered if r.method == m} == folds
    }
    results = [r for r in gathered if r.method in covering and method(r.method).members > 1]
    costs: dict[tuple[str, str], np.ndarray] = {}
    for name in sorted({r.method for r in results}):
        for strategy in STRATEGIES:
            costs[name, strategy] = np.array(
                [r.final(strategy) for r in results if r.method == name]
            )
    ranked = sorted(costs, key=lambda k: float(costs[k].mean()))
    print("| method | strategy | runs (fold 1/2/3) | mean test cost % |")
    print("|---|---|---|---|")
    for key in ranked:
        folds = [sum(r.method == key[0] and r.fold == f for r in results) for f in (1, 2, 3)]
        counts = "/".join(map(str, folds))
        print(f"| {key[0]} | {key[1]} | {counts} | {100 * costs[key].mean():.2f} |")
    best, runner_up = ranked[0], ranked[1]
    for other in (runner_up, ("diverse_0.4", "sigma_weighted")):
        p = float(p_values(costs[best], costs[other])[0, 0])
        print(f"one-sided Mann-Whitney U, {best} < {other}: p = {p:.4f}")
    return best


def choose_trial(name: str, strategy: str) -> Path:
    """``name``'s fold-1 bundle with the lowest sources' train-split cost under ``strategy``."""
    train = {}
    for bundle in CANDIDATE_BUNDLES[name]:
        evaluation = evaluate_ensemble(bundle_members_fn(bundle), sources(1), "train", [strategy])
        train[bundle] = evaluation.scores[strategy]
        print(f"{bundle.name}: sources' train split, {strategy}: {100 * train[bundle]:.2f} %")
    return min(train, key=lambda b: train[b])


def write_default(bundle: Path, strategy: str) -> None:
    """``bundle`` as the embedded default (name, version and default strategy changed only)."""
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest |= {"name": "default", "version": VERSION, "default_strategy": strategy}
    if DEFAULT.exists():
        shutil.rmtree(DEFAULT)
    shutil.copytree(bundle, DEFAULT)
    (DEFAULT / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    written = read_manifest(DEFAULT)
    assert (written.name, written.version, written.default_strategy) == (
        "default",
        VERSION,
        strategy,
    )


def main() -> None:
    name, strategy = choose_method()
    chosen = choose_trial(name, strategy)
    print(f"chosen: {name} {strategy}, {chosen.relative_to(ROOT)}")
    if "--write" in sys.argv:
        write_default(chosen, strategy)
        chosen = DEFAULT
        print(f"written: {DEFAULT.relative_to(ROOT)} ({VERSION})")
    for guard in (None, 1.0):
        evaluation = evaluate_ensemble(
            bundle_members_fn(chosen), targets(1), "test", list(STRATEGIES), discharge_guard=guard
        )
        scores = ", ".join(f"{s} {100 * evaluation.scores[s]:.2f} %" for s in STRATEGIES)
        print(f"fold 1 targets, test split, guard {guard}: {scores}")


if __name__ == "__main__":
    main()
