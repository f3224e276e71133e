"""Paper 000's Table 1 80 / 120 columns for the single policy and the non-diverse ensemble.

Fold 1, trial 0 (seed 0) of ``single`` (SAC, N = 1) and ``non_diverse`` (SAC, N = 4, λ = 0) at the
paper's budget, ``SACConfig(episodes=120)`` with every other field at its default: the same config
as the diverse_0.4 120-episode runs beside it (``../protocol_40ep_5trials/rest_driver.py``, step 6).
Resumable (finished runs are skipped, checkpoints resumed) and shareable: start it once per idle
core and each process takes the run no other is training (run locks)::

    OMP_NUM_THREADS=1 nice -n 19 python research/training/protocol_120ep/baselines_driver.py \
        --runs-root runs/protocol120

A finished run's ``history.json`` goes to ``runs/<method>/fold1/trial0/`` here, which
``columns.py`` reads.
"""

import dataclasses
import shutil
import sys
from pathlib import Path

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, method, run_one

HERE = Path(__file__).parent
ROOT = Path(sys.argv[sys.argv.index("--runs-root") + 1] if "--runs-root" in sys.argv else "runs")
QUEUE = (("single", 1, 0), ("non_diverse", 1, 0))

for name, fold, trial in QUEUE:
    bases = {"sac": dataclasses.asdict(SACConfig(episodes=120))}
    path = run_one(RunSpec(method(name), fold, trial), bases, str(ROOT))
    print(name, fold, trial, path or "(another process is training it)", flush=True)
    if path is not None:
        kept = HERE / "runs" / name / f"fold{fold}" / f"trial{trial}" / "history.json"
        kept.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, kept)
