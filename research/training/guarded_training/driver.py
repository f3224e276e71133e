"""Fold 1's diverse_0.4 trained behind the discharge guard, with domain randomisation (issue #14).

The candidate from ``../domain_randomization/``: load and PV × log-uniform [0.5, 2], now also with
``discharge_guard=1.0`` in training (the share fixed on the sources' train split for the served
guard, ``../../diagnosis/``; not re-chosen). Its baseline is the same randomised training without
the guard in training, served behind the guard afterwards (``../../diagnosis/guard_trials.py``).
Trials 0–4 in order, into ``<runs-root>/protocol40_dr_guard``; resumable and shareable (run locks),
so start it once per idle core::

    OMP_NUM_THREADS=1 nice -n 19 python driver.py [--runs-root /work/main/runs] [--trials 0,1]
"""

import dataclasses
import sys
from pathlib import Path

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, method, run_one

ROOT = Path(sys.argv[sys.argv.index("--runs-root") + 1] if "--runs-root" in sys.argv else "runs")
TRIALS = (
    [int(t) for t in sys.argv[sys.argv.index("--trials") + 1].split(",")]
    if "--trials" in sys.argv
    else list(range(5))
)
CONFIG = SACConfig(
    episodes=40, load_scale_range=(0.5, 2.0), pv_scale_range=(0.5, 2.0), discharge_guard=1.0
)

for trial in TRIALS:
    bases = {"sac": dataclasses.asdict(CONFIG)}
    spec = RunSpec(method("diverse_0.4"), 1, trial)
    path = run_one(spec, bases, str(ROOT / "protocol40_dr_guard"))
    print("dr_guard", trial, path or "(another process is training it)", flush=True)
