"""The rest of paper 000's 40-episode protocol (issue #14), one run at a time, in priority order.

0. fold 1's domain-randomised diverse_0.4 (load and PV × log-uniform [0.5, 2], see
   ``../domain_randomization/``), trials 1–4, into ``runs/protocol40_dr``;
1. folds 2 and 3 × trials 0–4 × (diverse_0.4, single, non_diverse, and the randomised
   diverse_0.4 into ``runs/protocol40_dr``), into ``runs/protocol40_5trials``, trial by trial
   (``TRIAL_ORDER``);
2. fold 1's λ sweep, λ ∈ {0.2, 0.6, 0.8} × trials 0–1 (trial 1 of 0.2 and 0.6 first), into
   ``runs/protocol40_lambda``;
3. the 80/120-episode columns: diverse_0.4 at 120 episodes on folds 2 and 3, trial 0, into
   ``runs/protocol120`` (fold 1's is the default's run, ``../histories/``);
4. fold 1's N sweep, N ∈ {2, 8} at λ = 0.4, trial 0, into ``runs/protocol40_nsweep``
   (N = 1 is ``single``, N = 4 ``diverse_0.4``);
5. the λ sweep's trials 2–4 (and 0.8's trial 1), then the N sweep's trials 1–4;
6. more 120-episode diverse_0.4 runs into ``runs/protocol120``: fold 1 trial 0 (the old default's
   run kept no history, so fold 1 had no 8+N / 40 / 80 columns), then trial 1 of every fold.

Session 8 moved the λ sweep before the 120-episode runs: a 40-episode run fits in what is left
of a session after the folds' trials, a 120-episode one (about an hour on one core) does not,
and a session's unfinished checkpoints are lost when the next starts on a fresh machine.
Session 9 had most of a session on the same machine, so it moved the 120-episode runs and the
N sweep's first trial ahead of the λ sweep's later trials: every column the issue asks for gets
a run before any gets its third.

Every run is ``SACConfig(episodes=40)`` (120 for step 2) with its method's N, λ, fold and seed, as
in the rest of this directory. Resumable (finished runs are skipped, checkpoints resumed) and
shareable: start it once per idle core and each process takes the next run no other is training
(run locks)::

    OMP_NUM_THREADS=1 nice -n 19 python rest_driver.py [--runs-root /work/main/runs]

Every run so far was trained with the exporter of commit 31e435e (``PYTHONPATH`` at a worktree
of it); later commits only added options that default to the old behaviour.
"""

import dataclasses
import sys
from pathlib import Path

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, method, run_one

ROOT = Path(sys.argv[sys.argv.index("--runs-root") + 1] if "--runs-root" in sys.argv else "runs")
RANDOMISED = {"load_scale_range": (0.5, 2.0), "pv_scale_range": (0.5, 2.0)}
# Trials before folds, so every fold has some trials before any fold has all five: fold 2
# trials 0-1 were done first (session 6), so the order goes on with fold 2 trial 2, then fold 3.
TRIAL_ORDER = [(0, 2), (1, 2), (2, 2), (0, 3), (1, 3), (2, 3), (3, 2), (3, 3), (4, 2), (4, 3)]
QUEUE = [
    *(("protocol40_dr", "diverse_0.4", 1, trial, 40) for trial in range(1, 5)),
    *(
        (directory, name, fold, trial, 40)
        for trial, fold in TRIAL_ORDER
        for directory, name in (
            # The two candidates for the best method first (session 7), the baselines after.
            ("protocol40_5trials", "diverse_0.4"),
            ("protocol40_dr", "diverse_0.4"),
            ("protocol40_5trials", "single"),
            ("protocol40_5trials", "non_diverse"),
        )
    ),
    *(
        ("protocol40_lambda", f"diverse_{lam}", 1, trial, 40)
        for trial, lam in ((0, "0.2"), (0, "0.6"), (0, "0.8"), (1, "0.2"), (1, "0.6"))
    ),
    *(("protocol120", "diverse_0.4", fold, 0, 120) for fold in (2, 3)),
    *(("protocol40_nsweep", f"diverse_0.4_n{n}", 1, 0, 40) for n in (2, 8)),
    ("protocol40_lambda", "diverse_0.8", 1, 1, 40),
    *(
        ("protocol40_lambda", f"diverse_{lam}", 1, trial, 40)
        for trial in range(2, 5)
        for lam in ("0.2", "0.6", "0.8")
    ),
    *(
        ("protocol40_nsweep", f"diverse_0.4_n{n}", 1, trial, 40)
        for trial in range(1, 5)
        for n in (2, 8)
    ),
    *(
        ("protocol120", "diverse_0.4", fold, trial, 120)
        for fold, trial in ((1, 0), (1, 1), (2, 1), (3, 1))
    ),
]

for directory, name, fold, trial, episodes in QUEUE:
    extra = RANDOMISED if directory == "protocol40_dr" else {}
    bases = {"sac": dataclasses.asdict(SACConfig(episodes=episodes, **extra))}
    path = run_one(RunSpec(method(name), fold, trial), bases, str(ROOT / directory))
    print(directory, name, fold, trial, path or "(another process is training it)", flush=True)
