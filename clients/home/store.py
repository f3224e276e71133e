"""The bridge's per-home state in an embedded SQLite database: what survives a restart.

One table, ``hours``: a row per (home, hour answered) with the reading that was decided on and the
messages that answered it. The newest row of a home is its *last answered hour*: a reading for
that hour again (a QoS 1 redelivery after a crash, a home re-publishing) is answered with the
stored messages, never with a second decision; an older one is stale. The rows behind it are the
home's recent history (for the per-home adaptation of issue #29), bounded to `max_rows_per_home`.

Durability: the database is in WAL mode with ``synchronous=NORMAL``, so a committed row survives
the process being killed at any instant (kill -9); only a power cut may lose the last commits.
The bridge commits an hour *before* it publishes the answer and acknowledges the reading, so a
crash in between leaves the reading unacknowledged (the broker sends it again) and its answer
stored (the redelivery gets the same answer).

A row that cannot be read back (bad JSON, a wrong shape: a disk fault or a hand edit) is skipped
and logged, never raised: the bridge then treats the home as if that hour had not been answered.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

log = logging.getLogger("chorus.bridge.store")

DEFAULT_MAX_ROWS_PER_HOME = 24 * 30
"""Hours of history kept per home (30 days): the per-home adaptation's refit window
(`clients.home.adaptation.WINDOW_DAYS`, 28 days) and a margin, and bounded (about 0.8 KB a row
with its answer: ~0.6 MB a home)."""
BUSY_TIMEOUT_SECONDS = 5.0
"""How long a write waits for another process's write to the same file (two bridges, one host)."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS hours (
    home TEXT NOT NULL,
    hour_utc INTEGER NOT NULL,  -- the reading's timestamp, seconds since the epoch
    reading TEXT NOT NULL,      -- the reading decided on, JSON
    answer TEXT NOT NULL,       -- the messages that answered it, JSON list
    PRIMARY KEY (home, hour_utc)
) WITHOUT ROWID
"""


@dataclass(frozen=True)
class StoredMessage:
    """One message of a stored answer (`clients.home.bridge.Message` without the transport)."""

    topic: str
    payload: str
    retain: bool
    expires_at: datetime | None


@dataclass(frozen=True)
class AnsweredHour:
    """A home's answered hour: its timestamp and the messages that answered it."""

    stamp: datetime
    messages: tuple[StoredMessage, ...]


def epoch_seconds(stamp: datetime) -> int:
    """Whole seconds since the epoch of an aware datetime (the table's key)."""
    return int(stamp.astimezone(UTC).timestamp())


def _encode_messages(messages: tuple[StoredMessage, ...]) -> str:
    def expires(m: StoredMessage) -> str | None:
        return None if m.expires_at is None else m.expires_at.isoformat()

    return json.dumps([[m.topic, m.payload, m.retain, expires(m)] for m in messages])


def _decode_messages(text: str) -> tuple[StoredMessage, ...]:
    """The stored messages; ValueError (or TypeError) for anything but the shape written."""
    rows = json.loads(text)
    if not isinstance(rows, list) or not rows:
        raise ValueError("answer is not a non-empty JSON list")
    messages = []
    for row in rows:
        topic, payload, retain, expires = row
        if not (isinstance(topic, str) and isinstance(payload, str) and isinstance(retain, bool)):
            raise ValueError("a message is not [topic, payload, retain, expires_at]")
        when = None if expires is None else datetime.fromisoformat(expires)
        messages.append(StoredMessage(topic, payload, retain, when))
    return tuple(messages)


class HomeStore:
    """Per-home answered hours and history in SQLite at `path` (created if missing).

    Thread-safe (one connection, a lock): the bridge's handler thread writes, tests read.

    Args:
        path: the database file (``:memory:`` for a store that dies with the process).
        max_rows_per_home: rows kept per home; older ones are deleted as new ones come.
    """

    def __init__(
        self, path: str | Path, *, max_rows_per_home: int = DEFAULT_MAX_ROWS_PER_HOME
    ) -> None:
        if max_rows_per_home < 1:
            raise ValueError(f"max_rows_per_home must be >= 1, got {max_rows_per_home}")
        self.path = str(path)
        self.max_rows_per_home = max_rows_per_home
        self._lock = threading.RLock()
        self._in_transaction = False
        try:
            self._db = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_SECONDS, check_same_thread=False
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(_SCHEMA)
            self._db.commit()
        except sqlite3.DatabaseError as error:  # not a database, unwritable, locked
            raise ValueError(f"cannot open the state database {self.path!r}: {error}") from None

    def last(self, home: str) -> AnsweredHour | None:
        """The newest readable answered hour of `home` (unreadable rows are skipped and logged)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT hour_utc, answer FROM hours WHERE home = ? ORDER BY hour_utc DESC",
                (home,),
            ).fetchall()
        for hour_utc, answer in rows:
            try:
                messages = _decode_messages(answer)
                stamp = datetime.fromtimestamp(int(hour_utc), UTC)
            except (ValueError, TypeError, OverflowError, OSError) as error:
                log.error(
                    "home %s: skipping an unreadable stored hour (%s): %s",
                    home,
                    hour_utc,
                    type(error).__name__,
                )
                continue
            return AnsweredHour(stamp, messages)
        return None

    def put(
        self, home: str, stamp: datetime, reading: Any, messages: tuple[StoredMessage, ...]
    ) -> bool:
        """Record that `home`'s hour `stamp` was answered with `messages` (committed on return).

        Returns False, changing nothing, when that hour is already stored (the first answer
        stands). Rows of `home` beyond `max_rows_per_home` are deleted, oldest first.
        """
        key = epoch_seconds(stamp)
        with self.transaction():
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO hours VALUES (?, ?, ?, ?)",
                (home, key, json.dumps(reading), _encode_messages(messages)),
            )
            self._db.execute(
                "DELETE FROM hours WHERE home = ? AND hour_utc NOT IN "
                "(SELECT hour_utc FROM hours WHERE home = ? ORDER BY hour_utc DESC LIMIT ?)",
                (home, home, self.max_rows_per_home),
            )
        return cursor.rowcount == 1

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Every write inside is one transaction, committed at the end (a batch of homes costs
        one commit, not one each); nested uses join the outer one."""
        with self._lock:
            if self._in_transaction:
                yield
                return
            self._in_transaction = True
            try:
                with self._db:  # commits on success, rolls back on an exception
                    yield
            finally:
                self._in_transaction = False

    def hours(self, home: str | None = None) -> list[tuple[str, int]]:
        """(home, hour as epoch seconds) of every stored row, oldest first (all homes: None)."""
        query, args = "SELECT home, hour_utc FROM hours", ()
        if home is not None:
            query, args = query + " WHERE home = ?", (home,)  # type: ignore[assignment]
        with self._lock:
            rows = self._db.execute(query + " ORDER BY home, hour_utc", args).fetchall()
        return [(str(h), int(t)) for h, t in rows]

    def history(self, home: str) -> list[tuple[datetime, Any]]:
        """The readings `home` was answered for, oldest first (unreadable ones skipped)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT hour_utc, reading FROM hours WHERE home = ? ORDER BY hour_utc", (home,)
            ).fetchall()
        history = []
        for hour_utc, reading in rows:
            try:
                history.append((datetime.fromtimestamp(int(hour_utc), UTC), json.loads(reading)))
            except (ValueError, TypeError, OverflowError, OSError):
                log.error("home %s: skipping an unreadable stored reading (%s)", home, hour_utc)
        return history

    def remove(self, home: str) -> None:
        """Forget `home` (it was removed from the fleet)."""
        with self.transaction():
            self._db.execute("DELETE FROM hours WHERE home = ?", (home,))

    def close(self) -> None:
        with self._lock:
            self._db.close()
