"""Where the protocol's runs execute: this machine's processes, or Ray tasks on a cluster.

Every engine is a ``submit(cpus, fn, *args) -> concurrent.futures.Future``, so one collection loop
(:func:`trainer.zeroshot.runs.run_protocol`'s ``as_completed``) serves them all; the waves and the
per-run lock files stay the runner's. We schedule nothing ourselves:

=========  ======================================================================================
``local``  ``jobs`` spawned processes (``ProcessPoolExecutor``), or this process when ``jobs`` is 1
``ray``    one Ray task per run (``ray.remote``, ``num_cpus`` = the run's ``torch_threads``),
           collected through ``ObjectRef.future()``; a new local Ray instance by default, a
           cluster with ``address="auto"`` (on a cluster node) or ``"ray://<head>:10001"``
=========  ======================================================================================

With ``ray`` every node must see the runs directory at the same path (a shared filesystem) and
have the same ``chorus-ensembles[train,cluster]`` installed. Ray is imported only when chosen, and
tqdm only by the process pool: ``chorus evaluate``'s parser imports this module in any install.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

ENGINES: tuple[str, ...] = ("local", "ray")
"""``chorus evaluate --engine``'s choices; ``local`` is the default."""

CLUSTER_EXTRA_HINT = "pip install 'chorus-ensembles[cluster]'"
"""What to install when ``--engine ray`` finds Ray missing."""

Submit = Callable[..., "Future[Any]"]
"""``submit(cpus, fn, *args)``: start ``fn(*args)`` on ``cpus`` CPUs, return its future."""


class EngineError(RuntimeError):
    """An engine that cannot start (Ray not installed)."""


@contextmanager
def open_engine(
    name: str, jobs: int = 1, address: str | None = None, cpus: int = 1
) -> Iterator[Submit]:
    """The ``submit`` of engine ``name``, shut down on exit.

    Args:
        name: one of :data:`ENGINES`.
        jobs: ``local``: processes at once (1: run in this process, one after another). ``ray``
            with a new local instance: that instance has ``jobs × cpus`` CPUs; a cluster's own
            CPUs decide how many of its tasks run at once.
        address: ``ray`` only: None starts a new local Ray instance (stopped on exit); ``"auto"``
            or ``"ray://<head>:10001"`` connects to a running cluster. A Ray already initialised
            in this process (a test's ``ray.init``) is used as it is and left running.
        cpus: the most CPUs one task asks for.

    Raises:
        ValueError: an unknown engine, or ``address`` with ``local``.
        EngineError: ``ray`` chosen and not installed.
    """
    if name not in ENGINES:
        raise ValueError(f"unknown engine {name!r}; use {' or '.join(ENGINES)}")
    if name == "ray":
        with _ray(address, local_cpus=max(jobs, 1) * cpus) as submit:
            yield submit
        return
    if address is not None:
        raise ValueError("a Ray address needs the ray engine")
    if jobs <= 1:
        yield _in_this_process
        return
    from tqdm import tqdm

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        jobs, mp_context=context, initializer=tqdm.set_lock, initargs=(context.RLock(),)
    ) as pool:
        yield lambda _cpus, fn, *args: pool.submit(fn, *args)


def _in_this_process(_cpus: int, fn: Callable[..., Any], *args: Any) -> Future[Any]:
    """Run ``fn`` now; an exception stops the protocol at once, as it did before engines."""
    future: Future[Any] = Future()
    future.set_result(fn(*args))
    return future


@contextmanager
def _ray(address: str | None, local_cpus: int) -> Iterator[Submit]:
    try:
        import ray
    except ImportError as exc:
        raise EngineError(f"the ray engine needs Ray: {CLUSTER_EXTRA_HINT}") from exc
    started = not ray.is_initialized()
    if started and address is None:
        # "local" rather than None: never attach to a cluster this machine happens to belong to.
        ray.init(address="local", num_cpus=local_cpus, include_dashboard=False)
    elif started:
        ray.init(address=address)
    remotes: dict[Callable[..., Any], Any] = {}

    def submit(cpus: int, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        if fn not in remotes:
            remotes[fn] = ray.remote(fn)
        future: Future[Any] = remotes[fn].options(num_cpus=cpus).remote(*args).future()
        return future

    try:
        yield submit
    finally:
        if started:
            ray.shutdown()
