"""Training checkpoints that hold only data, so loading one cannot run code.

``torch.load`` unpickles, and a pickle may name any callable (``os.system``…) to run as it loads.
Checkpoints are therefore kept to what ``torch.load(weights_only=True)`` rebuilds without calling
anything but torch's own tensor constructors: tensors, plain numbers, strings, booleans, ``None``,
and lists, tuples and dicts of them. :func:`save_checkpoint` refuses to write anything else (a
numpy scalar in a history record would make the file unloadable), :func:`load_checkpoint` refuses
to read anything else, naming the file, and RNG states travel as tensors
(:func:`numpy_rng_state`). Every trainer checkpoints through here.
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.validation import one_line

CHECKPOINT_NAME = "checkpoint.pt"
"""File name of the per-pass checkpoint inside a run's directory."""

_PLAIN = (bool, int, float, str, type(None))
_UINT64_MASK = (1 << 64) - 1


class CheckpointError(ValueError):
    """A checkpoint that is not one ours: unreadable, not plain data, or missing entries."""


def save_checkpoint(state: Mapping[str, Any], path: Path) -> None:
    """Write ``state`` atomically: a kill mid-write leaves the previous checkpoint intact.

    Raises:
        TypeError: ``state`` holds something other than tensors and plain data (nothing written).
    """
    _check_plain(state, "state")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(dict(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, required: Collection[str] = ()) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, without running any of its code.

    Args:
        path: the checkpoint file.
        required: top-level entries the caller needs.

    Raises:
        CheckpointError: the file is not a checkpoint, holds objects other than tensors and plain
            data (they are refused, never constructed), or lacks a ``required`` entry.
    """
    if not path.is_file():  # a FIFO or a device would block torch.load
        raise CheckpointError(f"cannot read checkpoint {path}: no regular file there")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _refusal(path, exc) from exc
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {one_line(exc)}") from exc
    except Exception as exc:
        # Bytes that are no pickle stop torch's weights-only unpickler at whatever opcode they
        # spell, with that opcode's error (IndexError on a text file, KeyError, struct.error…).
        raise CheckpointError(
            f"cannot read checkpoint {path}: not a torch checkpoint ({type(exc).__name__})"
        ) from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(state).__name__}, not a dict")
    missing = sorted(set(required) - set(state))
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}; was it written by chorus train?")
    return state


def numpy_rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """``rng``'s PCG64 state with its two 128-bit words as an int64 tensor (plain data)."""
    state = rng.bit_generator.state
    if state["bit_generator"] != "PCG64":
        raise TypeError(f"only PCG64 generators are checkpointed, got {state['bit_generator']}")
    words = [state["state"]["state"], state["state"]["inc"]]
    halves = np.array([h for w in words for h in (w >> 64, w & _UINT64_MASK)], np.uint64)
    return {
        "bit_generator": "PCG64",
        "words": torch.from_numpy(halves.view(np.int64)),
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }


def restore_numpy_rng(rng: np.random.Generator, saved: Mapping[str, Any]) -> None:
    """Put back into ``rng`` what :func:`numpy_rng_state` saved."""
    halves = [int(h) for h in saved["words"].numpy().view(np.uint64)]
    state, inc = (halves[0] << 64) | halves[1], (halves[2] << 64) | halves[3]
    rng.bit_generator.state = {
        "bit_generator": saved["bit_generator"],
        "state": {"state": state, "inc": inc},
        "has_uint32": int(saved["has_uint32"]),
        "uinteger": int(saved["uinteger"]),
    }


def _check_plain(value: Any, where: str) -> None:
    # Exact types: numpy's float64 subclasses float, yet weights_only loading refuses it.
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN:
        return
    if isinstance(value, list | tuple):
        for index, item in enumerate(value):
            _check_plain(item, f"{where}[{index}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise TypeError(f"checkpoint key {key!r} in {where} is not a string or integer")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise TypeError(
        f"checkpoint value {where} is a {type(value).__module__}.{type(value).__qualname__}; "
        "store tensors, numbers, strings, or lists and dicts of them"
    )


def _refusal(path: Path, exc: pickle.UnpicklingError) -> CheckpointError:
    """Say what torch's weights-only unpickler refused, leaving out its advice to retry with
    ``weights_only=False``: that is the very thing not to do with such a file."""
    text = str(exc)
    found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if found is not None:
        return CheckpointError(
            f"refusing checkpoint {path}: it refers to {found.group(1)}, code that would run as "
            "it loads; a checkpoint may hold only tensors, numbers and strings (nothing was run)"
        )
    detail = re.search(r"Unsupported [^\n]*", text)
    reason = detail.group(0).strip() if detail else "not a torch checkpoint"
    return CheckpointError(f"cannot read checkpoint {path}: {reason}")
