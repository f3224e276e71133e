"""Fold 1 at 40 episodes: trials 0-1 (protocol_40ep_buffer1m/results.json) + the newer trials here.

    .venv/bin/python research/training/protocol_40ep_5trials/combine.py

Both sets keep every transition (buffer 2^20 there, 2^22 here: a 40-episode run stores fewer than
2^20), so they are the same configuration; trials are seeds. Prints the final test cost of every run
and paper 000's one-sided Mann-Whitney p-values (trainer.significance) for the §5.2 / Table 1-2
comparisons that these runs allow.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from trainer.significance import p_values

HERE = Path(__file__).parent
EARLIER = HERE.parent / "protocol_40ep_buffer1m" / "results.json"
STRATEGIES = ("sigma_weighted", "mean", "min_sigma")


def final_costs() -> dict[tuple[str, str], dict[int, float]]:
    """(method, strategy) -> {trial: final test cost}."""
    costs: dict[tuple[str, str], dict[int, float]] = {}
    for run in json.loads(EARLIER.read_text())["runs"]:
        for s in STRATEGIES:
            costs.setdefault((run["method"], s), {})[int(run["trial"])] = run["test_cost"][s][-1]
    for path in sorted(HERE.glob("runs/*/fold1/trial*/history.json")):
        payload = json.loads(path.read_text())
        last = [r for r in payload["history"] if "charts/test_cost/sigma_weighted" in r][-1]
        trial = int(payload["config"]["seed"])
        for s in STRATEGIES:
            costs.setdefault((payload["method"], s), {})[trial] = last[f"charts/test_cost/{s}"]
    return costs


def main() -> None:
    costs = final_costs()
    print("| method | strategy | trials | final test cost % per trial | mean ± s.e. |")
    print("|---|---|---|---|---|")
    for (method, strategy), by_trial in sorted(costs.items()):
        values = np.array([by_trial[t] for t in sorted(by_trial)]) * 100
        se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
        cells = ", ".join(f"t{t}: {v:.2f}" for t, v in zip(sorted(by_trial), values, strict=True))
        summary = f"{values.mean():.2f} ± {se:.2f}"
        print(f"| {method} | {strategy} | {len(values)} | {cells} | {summary} |")

    def col(method: str, strategy: str) -> list[float]:
        return [costs[(method, strategy)][t] for t in sorted(costs[(method, strategy)])]

    print("\none-sided Mann-Whitney U, H1: the first has lower test cost")
    pairs = [
        (("diverse_0.4", "sigma_weighted"), ("single", "sigma_weighted")),
        (("diverse_0.4", "sigma_weighted"), ("non_diverse", "sigma_weighted")),
        (("non_diverse", "sigma_weighted"), ("single", "sigma_weighted")),
        (("diverse_0.4", "sigma_weighted"), ("diverse_0.4", "mean")),
        (("diverse_0.4", "min_sigma"), ("diverse_0.4", "sigma_weighted")),
    ]
    for better, worse in pairs:
        p = p_values(col(*better), col(*worse))[0, 0]
        print(f"  {better[0]} {better[1]} < {worse[0]} {worse[1]}: p = {p:.4f}")


if __name__ == "__main__":
    main()
