"""The model repository in memory: every bundle under a directory, loaded, with atomic hot reload.

A reload builds and fully checks a new :class:`~service.runtime.EnsembleRuntime` first and only then
swaps it in; a refused bundle leaves the old runtime serving. Requests hold the runtime object they
started with, so an in-flight request finishes on its version. Readers never lock: the mapping of
names to runtimes is replaced, never mutated. A bundle whose directory disappears keeps serving
until restart (a half-done ``rm``/``cp`` must not take a model offline); a directory that serves
nothing and disappears is forgotten, so its refusal stops holding readiness down.

Loading reads files and builds sessions **outside** the write lock, which guards only the swap: a
slow or stuck file (issue 28: a FIFO in a bundle) cannot hold up other reloads. When loads of one
bundle overlap, the one that started last decides what serves; an older one finishing later
changes nothing. The watcher's fingerprint covers every file a manifest may list, each by its
resolved path, inode, size and mtime, and the manifest by its hash, so that a graph written after
its manifest and a symlink swap between equal-looking trees are both seen.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from bundles.manifest import (
    BUNDLE_FILES,
    MANIFEST_FILE,
    MAX_MANIFEST_BYTES,
    NAME_PATTERN,
    BundleError,
    Manifest,
    read_regular_file,
)
from service.runtime import EnsembleRuntime

logger = logging.getLogger(__name__)

REPOSITORY = "<repository>"
"""The failure key of the repository itself (its directory is missing), not of one bundle."""

Fingerprint = tuple[tuple[str, str, int, int, int, int, str], ...]
"""(file name, resolved path, device, inode, size, mtime_ns, sha256 of the manifest or "") of each
bundle file present; a change means the bundle was rewritten or swapped."""
_FINGERPRINTED = (MANIFEST_FILE, *sorted(BUNDLE_FILES))
"""Every file a bundle may have: whichever of them changes, the bundle is reloaded."""


class UnknownModelError(LookupError):
    """No bundle of that name is being served."""

    def __init__(self, name: str, known: list[str]) -> None:
        listing = ", ".join(known) if known else "none"
        super().__init__(f"no model named {name!r}; loaded models: {listing}")
        self.name = name


@dataclass(frozen=True)
class RegistryEvents:
    """Callbacks the app wires to metrics and logs; the registry itself knows neither.

    Attributes:
        loaded: ``(manifest, previous manifest or None)`` after a runtime is swapped in.
        reloaded: ``(name, "success" | "failure")`` after each :meth:`Registry.reload` attempt.
    """

    loaded: Callable[[Manifest, Manifest | None], None] = lambda new, old: None
    reloaded: Callable[[str, str], None] = lambda name, outcome: None


class Registry:
    """Named, loaded bundles of one model repository."""

    def __init__(
        self, model_dir: Path, *, threads: int = 1, events: RegistryEvents | None = None
    ) -> None:
        """Create an empty registry; call :meth:`load_all` to read the repository.

        Args:
            model_dir: The model repository (one sub-directory per bundle).
            threads: onnxruntime intra-op threads per session.
            events: Callbacks for swaps and refusals.
        """
        self.model_dir = model_dir
        self._threads = threads
        self._events = events or RegistryEvents()
        self._runtimes: MappingProxyType[str, EnsembleRuntime] = MappingProxyType({})
        self._failed: dict[str, str] = {}
        self._fingerprints: dict[str, Fingerprint] = {}
        # Loads are numbered as they start; a bundle's outcome is that of its latest-started load
        # to finish (`_settled`: that load's number).
        self._tickets = itertools.count(1)
        self._settled: dict[str, int] = {}
        self._write_lock = threading.Lock()

    # --- reading (lock-free) ----------------------------------------------------------------------

    def get(self, name: str) -> EnsembleRuntime:
        """The runtime serving ``name``.

        Raises:
            UnknownModelError: Nothing of that name is loaded.
        """
        runtime = self._runtimes.get(name)
        if runtime is None:
            raise UnknownModelError(name, self.names())
        return runtime

    def names(self) -> list[str]:
        """Names of the loaded bundles, sorted."""
        return sorted(self._runtimes)

    def runtimes(self) -> list[EnsembleRuntime]:
        """The loaded runtimes, sorted by name."""
        snapshot = self._runtimes
        return [snapshot[name] for name in sorted(snapshot)]

    def failures(self) -> dict[str, str]:
        """Bundles (or the repository) that failed to load and serve nothing: name → reason."""
        return dict(self._failed)

    @property
    def ready(self) -> bool:
        """Every bundle in the repository is serving, and there is at least one."""
        return bool(self._runtimes) and not self._failed

    def readiness_problems(self) -> list[str]:
        """Why the registry is not ready (empty when it is)."""
        problems = [f"{name}: {reason}" for name, reason in sorted(self._failed.items())]
        if not self._runtimes and not problems:
            problems.append(
                f"no bundles in {self.model_dir}; the embedded default bundle is produced by "
                "training (chorus train), or pass --model-dir / CHORUS_MODEL_DIR"
            )
        return problems

    # --- writing (serialised) -------------------------------------------------------------------

    def load_all(self) -> None:
        """Load every bundle directory in the repository; failures are recorded, not raised."""
        if not self.model_dir.is_dir():
            with self._write_lock:
                self._failed = {REPOSITORY: f"model directory {self.model_dir} does not exist"}
            logger.error("model directory missing", extra={"model_dir": str(self.model_dir)})
            return
        for name in self._discover():
            try:
                self._load_and_swap(name)
            except BundleError as exc:
                logger.error("bundle refused", extra={"model": name, "reason": str(exc)})

    def reload(self, name: str) -> Manifest:
        """Load ``model_dir/name`` afresh and swap it in once every check passed.

        Also adds a bundle that appeared since startup.

        Returns:
            The manifest now serving.

        Raises:
            UnknownModelError: ``name`` is not a safe bundle name or has no directory.
            BundleError: The new bundle failed a check; whatever served before still serves.
        """
        if not NAME_PATTERN.match(name) or not (self.model_dir / name).is_dir():
            self._forget_vanished()
            raise UnknownModelError(name, self.names())
        try:
            manifest = self._load_and_swap(name, reload=True)
        except BundleError as exc:
            logger.warning("bundle reload refused", extra={"model": name, "reason": str(exc)})
            self._events.reloaded(name, "failure")
            raise
        self._events.reloaded(name, "success")
        return manifest

    def poll(self) -> list[tuple[str, str]]:
        """One watch step: reload every bundle whose files changed since they were last seen.

        Returns:
            ``(name, "success" | "failure")`` for each bundle it tried to reload.
        """
        self._forget_vanished()
        outcomes = []
        for name in self._discover():
            if self._fingerprint(name) == self._fingerprints.get(name):
                continue
            try:
                self.reload(name)
                outcomes.append((name, "success"))
            except (BundleError, UnknownModelError):
                outcomes.append((name, "failure"))  # reload() logged the reason
        return outcomes

    def _forget_vanished(self) -> None:
        """Drop the refusals of bundle directories that are gone: nothing is missing any more.

        Readiness describes the repository as it is now. A refused directory that was deleted (or
        renamed away) would otherwise keep the server unready until restart, and a readiness probe
        would keep the pod out of service for good. Serving bundles are never dropped here.
        """
        present = set(self._discover())
        with self._write_lock:
            for name in set(self._failed) - present - {REPOSITORY}:
                del self._failed[name]
                self._fingerprints.pop(name, None)
                logger.info("refused bundle directory removed", extra={"model": name})

    def _discover(self) -> list[str]:
        """Sub-directories that may be bundles: safe names, not hidden, not ``__pycache__``."""
        if not self.model_dir.is_dir():
            return []
        return sorted(
            p.name
            for p in self.model_dir.iterdir()
            if p.is_dir() and NAME_PATTERN.match(p.name) and not p.name.startswith("_")
        )

    def _fingerprint(self, name: str) -> Fingerprint:
        """What the watcher compares; reads only the manifest, as `bundles.manifest` reads it."""
        entries = []
        for file_name in _FINGERPRINTED:
            path = self.model_dir / name / file_name
            try:
                info = path.stat()
            except OSError:  # missing, a dangling symlink or a loop: absent
                continue
            digest = ""
            if file_name == MANIFEST_FILE:
                try:
                    manifest = read_regular_file(path, MAX_MANIFEST_BYTES, file_name)
                    digest = hashlib.sha256(manifest).hexdigest()
                except (OSError, BundleError):  # the load will say why
                    digest = "unreadable"
            resolved = os.path.realpath(path)
            entries.append(
                (
                    file_name,
                    resolved,
                    info.st_dev,
                    info.st_ino,
                    info.st_size,
                    info.st_mtime_ns,
                    digest,
                )
            )
        return tuple(entries)

    def _settle(self, name: str, ticket: int, fingerprint: Fingerprint) -> bool:
        """Under the write lock: whether load ``ticket`` decides ``name``'s outcome (no load that
        started later has), recording its fingerprint if so."""
        if ticket < self._settled.get(name, 0):
            return False
        self._settled[name] = ticket
        self._fingerprints[name] = fingerprint
        return True

    def _load_and_swap(self, name: str, *, reload: bool = False) -> Manifest:
        # Fingerprint before reading, so a write racing this load triggers another poll.
        fingerprint = self._fingerprint(name)
        with self._write_lock:
            ticket = next(self._tickets)
            self._failed.pop(REPOSITORY, None)
        runtime = EnsembleRuntime(self.model_dir / name, threads=self._threads)
        try:
            runtime.load()  # every file read and check, outside the lock (module docstring)
        except BundleError as exc:
            with self._write_lock:
                if self._settle(name, ticket, fingerprint) and name not in self._runtimes:
                    self._failed[name] = str(exc)
            raise
        with self._write_lock:
            latest = self._settle(name, ticket, fingerprint)
            previous = self._runtimes.get(name)
            if latest:
                self._runtimes = MappingProxyType({**self._runtimes, name: runtime})
                self._failed.pop(name, None)
        if not latest:  # a load that started later has decided; this one changes nothing
            logger.info("bundle load superseded", extra={"model": name})
            serving = self._runtimes.get(name)
            return runtime.manifest if serving is None else serving.manifest
        old = previous.manifest if previous is not None else None
        self._events.loaded(runtime.manifest, old)
        logger.info(
            "bundle reloaded" if reload else "bundle loaded",
            extra={
                "model": name,
                "version": runtime.manifest.version,
                "members": runtime.manifest.n_members,
                "previous_version": old.version if old else None,
            },
        )
        return runtime.manifest
