"""A ``history.json`` of a run that a session's end stopped, from its last checkpoint.

    PYTHONPATH=. .venv/bin/python research/training/protocol_120ep/partial_history.py \
        RUN_DIR METHOD FOLD TRIAL OUT

The checkpoint (``trainer.checkpoint``, written after every pass) holds every finished pass's
record; this writes them in the payload ``trainer.zeroshot.runs.run_one`` writes at the end, with
``"stopped_at_episodes"`` added and no final record (the run has no exported bundle), so
``columns.py`` reads the columns the run reached. The checkpoint itself (its replay buffer) is
never committed.
"""

import json
import sys
from pathlib import Path

from trainer.checkpoint import CHECKPOINT_NAME, load_checkpoint
from trainer.zeroshot.runs import method


def main(argv: list[str]) -> int:
    if len(argv) != 5:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    run_dir, name, fold, trial, out = Path(argv[0]), argv[1], int(argv[2]), int(argv[3]), argv[4]
    state = load_checkpoint(run_dir / CHECKPOINT_NAME, required=("history", "config"))
    spec = method(name)
    history = list(state["history"])
    payload = {
        "method": name,
        "fold": fold,
        "trial": trial,
        "members": spec.members,
        "strategies": list(spec.strategies),
        "config": state["config"],
        "history": history,
        "stopped_at_episodes": history[-1]["episodes"],
    }
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(payload, indent=1) + "\n")
    print(f"{out}: {len(history)} passes, {history[-1]['episodes']} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
