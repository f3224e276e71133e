"""Hand-written JSON the exporter reads (compose specs, actor declarations), strictly typed.

A spec is typed by a person, so its errors are read by one: :func:`describe` turns a pydantic
``ValidationError`` into one line naming every bad field by its path in the document
(``sources[2].members[0]: Input should be a valid integer, got '1'``), and :class:`StrictModel`
refuses what a lenient model would coerce (``"1"`` or ``true`` for a member index, ``5`` for a
path) and keys nobody reads.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A JSON number that is neither NaN nor ±Infinity (Python's json reads both)."""

_SHOWN_INPUT_CHARS = 60
"""Longest excerpt of an offending value quoted in a message."""


class StrictModel(BaseModel):
    """No coercion (``"1"`` is not an int, ``true`` not a number), no unknown keys, immutable."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


def describe(exc: ValidationError, root: str = "") -> str:
    """One line, ``path: message`` per error joined by ``; ``; paths start at ``root`` (an error
    of the document as a whole has no path)."""
    parts = []
    for error in exc.errors():
        where = _path(root, error["loc"])
        if error["type"] == "value_error":
            # Our own validators' messages, without pydantic's "Value error, " prefix.
            message = str(error.get("ctx", {}).get("error", error["msg"]))
        else:
            message = error["msg"]
            if error["type"] not in ("missing", "extra_forbidden"):
                message += f", got {excerpt(error.get('input'))}"
        parts.append(f"{where}: {message}" if where else message)
    return "; ".join(parts)


def one_line(exc: BaseException) -> str:
    """``exc`` for a one-line CLI refusal: a ``ValidationError`` by :func:`describe`, anything
    else by its first line."""
    if isinstance(exc, ValidationError):
        return describe(exc)
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _path(root: str, loc: Sequence[int | str]) -> str:
    text = root
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def excerpt(value: Any) -> str:
    """``repr(value)``, cut to a length a one-line message can quote."""
    text = repr(value)
    if len(text) > _SHOWN_INPUT_CHARS:
        text = text[: _SHOWN_INPUT_CHARS - 3] + "..."
    return text
