"""How an answer's numbers are written: what a client decodes is what in-process scoring uses.

The service rounds every number of a response (`service.payloads`); the trainer's in-process
evaluation (`trainer.evaluation`) rounds the same way, so that its scores equal a drive over HTTP
bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

RESPONSE_DECIMALS = 7
"""Decimals of every number in a response (see :func:`to_json_numbers`)."""


def rounded(values: NDArray[Any]) -> NDArray[np.float64]:
    """``values`` as a C-contiguous float64 array rounded to :data:`RESPONSE_DECIMALS` decimals.

    The graphs compute in float32, whose resolution near 1 is about 1e-7, so further digits carry
    no information; dropping them halves the size of batch responses. Float64 (not float32) so
    that the shortest decimal form of each number is the rounded value itself.
    """
    # `ndarray.round` rather than `np.round`: the same operation without the dispatch wrapper.
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).round(RESPONSE_DECIMALS))


def to_json_numbers(values: NDArray[Any]) -> Any:
    """The nested lists of floats a client decodes from a response field holding ``values``."""
    return rounded(values).tolist()
