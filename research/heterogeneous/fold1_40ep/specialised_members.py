"""The specialised run's single-building TD3 members, shared between processes (issue #11).

    python specialised_members.py 5   # trial 5: train every member no other process is training
    python specialised_members.py 5 --no-wait   # the same, but return without waiting for others
    python specialised_members.py 4 --buildings 5 --no-wait   # only these members

Each member is claimed with its own lock and trained exactly as the ``specialised`` builder of
``trainer.zeroshot.runs`` trains it (same config, same directory, same history file), so a later
``trials.py`` finds every member finished and only composes and tests the bundle. Returns once every
member has its history, waiting (bounded) for those another process is training (unless
``--no-wait``: a process with other work to go on to).
"""

import dataclasses
import json
import sys
import time
from pathlib import Path

from clients.sim.splits import sources
from trainer.config import SACConfig
from trainer.zeroshot import runs
from trainer.zeroshot.runs import RunSpec, config_keys, default_bases, method

RUNS_DIR = Path("/work/main/runs/s4_fold1")
FOLD = 1
WAIT_S = 4 * 3600

trial = int(sys.argv[1])
wait = "--no-wait" not in sys.argv[2:]
only = (
    {int(b) for b in sys.argv[sys.argv.index("--buildings") + 1].split(",")}
    if "--buildings" in sys.argv
    else set(sources(FOLD))
)
spec = RunSpec(method("specialised"), FOLD, trial)
base = default_bases(SACConfig(episodes=40), config_keys([spec]))["td3"]
directory = RUNS_DIR / "specialised" / f"fold{FOLD}" / f"trial{trial}"
subs = {b: directory / f"building{b}" for b in sources(FOLD) if b in only}

for building, sub in subs.items():
    history_path = sub / runs.HISTORY_NAME
    if history_path.exists() or not runs.claim(sub):
        continue
    try:
        if not history_path.exists():  # finished between the check and the claim
            config = dataclasses.replace(
                base, fold=FOLD, seed=trial, members=1, buildings=(building,)
            )
            label = f"specialised f{FOLD} t{trial} b{building}"
            result = runs._train_and_export(config, sub, label, 0)
            runs._write_json(
                history_path, {"config": dataclasses.asdict(config), "history": result.history}
            )
            (sub / runs.CHECKPOINT_NAME).unlink(missing_ok=True)
        print("specialised", trial, building, history_path, flush=True)
    finally:
        (sub / runs.LOCK_NAME).unlink(missing_ok=True)

deadline = time.monotonic() + WAIT_S
while wait and not all((s / runs.HISTORY_NAME).exists() for s in subs.values()):
    if time.monotonic() > deadline:
        sys.exit(f"members still in training after {WAIT_S} s")
    time.sleep(30)
finished = [b for b, s in subs.items() if (s / runs.HISTORY_NAME).exists()]
print("specialised", trial, "members finished", json.dumps(finished), flush=True)
