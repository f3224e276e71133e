"""One loaded bundle: its onnxruntime sessions, the load-time checks, and `predict`.

Shaped like an MLServer runtime: construct with where the model lives, `load()` it (every check of
docs/design.md §2, raising :class:`bundles.manifest.BundleError` with the reason), then `predict()`,
or `predict_many()` for the micro-batch of several concurrent requests (one graph run for all).
A runtime is immutable once loaded, so a request that holds one finishes on that version even if
the registry swaps in a new one meanwhile.

**Rows do not depend on the batch.** onnxruntime's matrix products take another code path for a
single row than for several, which changes float32 results in the last bits. `infer` therefore
runs a lone observation as two identical rows: with the graph layout of `bundles.stacked`, every
row's outputs are then bit-identical whatever the batch size or its neighbours (checked in
``tests/service/test_runtime_batching.py``), so an answer never depends on which requests shared its
micro-batch, and ``/act`` equals the same row of ``/act/batch``.

**Memory is bounded by the graph run, not the request.** A batch runs through the graphs in slices
of at most :data:`RUN_MAX_ROWS` rows (identical answers, by the property above), and sessions have
no CPU memory arena, which would otherwise keep the peak of the largest run for good (issue 28:
1 GB after 4096-row batches to the embedded bundles; ``benchmarks/serve.py --parts memory``).

**Every run's outputs are checked against the manifest's shapes** (:class:`ModelOutputError`): a
graph whose output shape depends on the data may pass the load probe and still answer wrongly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from bundles.aggregation import (
    NEEDS_GATING,
    Aggregate,
    AggregationError,
    Diversity,
    aggregate,
    blend_planner,
    diversity,
    served_diversity,
)
from bundles.manifest import (
    ACTION_OUTPUT,
    ENSEMBLE_FILE,
    GATING_FILE,
    GATING_OUTPUT,
    INPUT_NAME,
    PLANNER_FILE,
    PRICE_PLANNER_FILE,
    SIGMA_OUTPUT,
    BundleError,
    Manifest,
    open_price_planner,
    read_files,
    read_manifest,
    unsupported_reason,
)
from bundles.planning import HomeContext, ServedPlanner

RUN_MAX_ROWS = 256
"""Most observations per graph run; a bigger batch runs in slices (module docstring). With
``benchmarks/serve.py --parts memory --memory-connections 1`` (no arena), the server's RSS / peak
after 3 rounds was 189 / 220 MiB for 256 rows, 207 / 229 for 512 and 319 / 452 unsliced; a 4096-row
batch to the default bundle took 11.3 µs of CPU per observation sliced at 256, 15.3 unsliced with
the arena (its intermediates, 4096 × members × hidden float32, leave the caches)."""
_PROBE_BATCHES = (1, 3)
"""Observations of the load-time test inferences: a lone one (run as two rows) and several, to
prove the batch axis is dynamic and that every output follows it."""
_REPORTED_ROWS = 5
"""How many offending rows an error message lists."""
_BOUNDS_ATOL = 1e-4
"""Float32 slack allowed when checking test actions against the manifest's bounds."""

Float32Array = NDArray[np.float32]


class NonFiniteOutputError(ValueError):
    """The graphs gave NaN or ±inf for some observations (finite, but far outside training)."""


class ModelOutputError(RuntimeError):
    """A graph failed to run, or gave an output of another shape than its manifest declares.

    The bundle is at fault, not the request: the load probe could not see it (a data-dependent
    shape or failure), and no answer can be computed for these observations.
    """


@dataclass(frozen=True)
class MemberOutputs:
    """Raw graph outputs for a batch.

    Attributes:
        actions: ``[B, N, D]`` member actions.
        sigma: ``[B, N, D]`` member σ, or ``None`` for deterministic members.
        gating_weights: ``[B, N]`` gating-network weights, or ``None`` without ``gating.onnx``.
        planner_actions: ``[B, D]`` the planner's actions, or ``None`` without ``planner.onnx``.
    """

    actions: Float32Array
    sigma: Float32Array | None
    gating_weights: Float32Array | None
    planner_actions: Float32Array | None = None

    @staticmethod
    def concatenate(parts: Sequence[MemberOutputs]) -> MemberOutputs:
        """The outputs of consecutive row slices, as one batch."""

        def joined(values: list[Float32Array | None]) -> Float32Array | None:
            return None if values[0] is None else np.concatenate(values)  # type: ignore[arg-type]

        return MemberOutputs(
            actions=np.concatenate([p.actions for p in parts]),
            sigma=joined([p.sigma for p in parts]),
            gating_weights=joined([p.gating_weights for p in parts]),
            planner_actions=joined([p.planner_actions for p in parts]),
        )

    def rows(self, start: int, stop: int) -> MemberOutputs:
        """The outputs of observations ``start:stop`` (views, no copy)."""
        planner = self.planner_actions
        return MemberOutputs(
            actions=self.actions[start:stop],
            sigma=None if self.sigma is None else self.sigma[start:stop],
            gating_weights=None if self.gating_weights is None else self.gating_weights[start:stop],
            planner_actions=None if planner is None else planner[start:stop],
        )


@dataclass(frozen=True)
class Prediction:
    """A batch's ensemble decision with everything a response reports."""

    strategy: str
    aggregate: Aggregate
    diversity: Diversity
    """D^a, D^σ of the served action, the planner's share included (`served_diversity`)."""
    outputs: MemberOutputs
    member_diversity: Diversity
    """D^a, D^σ of the members alone (equal to ``diversity`` without a planner)."""


@dataclass(frozen=True)
class PredictCall:
    """One request's share of a micro-batch: what :meth:`EnsembleRuntime.predict` takes."""

    observations: Float32Array
    """``[B, F]`` float32 raw observations (already validated as finite)."""
    strategy: str
    params: Mapping[str, Any] | None
    context: Sequence[HomeContext] | None = None
    """One row's prices and battery per observation, for a bundle's price planner; None: its
    defaults (`bundles.planning.ServedPlanner`)."""


PredictError = AggregationError | NonFiniteOutputError
"""What `predict` raises for a client's input, and `predict_many` returns in its place."""


def session_options(threads: int) -> ort.SessionOptions:
    """onnxruntime options for a web worker: few threads, sequential, no spinning."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Idle threads must sleep, not spin: the worker shares its core with the event loop.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # Fatal only: errors come back as exceptions, which the service reports in its JSON log.
    options.log_severity_level = 4
    # No arena: it keeps the peak of the largest run allocated for good (module docstring).
    options.enable_cpu_mem_arena = False
    return options


class EnsembleRuntime:
    """The serving form of one bundle directory."""

    def __init__(self, bundle_dir: Path, *, threads: int = 1) -> None:
        """Remember where the bundle is; nothing is read until :meth:`load`.

        Args:
            bundle_dir: The bundle directory (``<repository>/<name>``).
            threads: onnxruntime intra-op threads per session.
        """
        self.bundle_dir = bundle_dir
        self._threads = threads
        self._manifest: Manifest | None = None
        self._ensemble: ort.InferenceSession | None = None
        self._gating: ort.InferenceSession | None = None
        self._planner: ort.InferenceSession | None = None
        self._output_names: list[str] = []
        # (members, action_dim) every run's outputs are checked against, set before the probe.
        self._dims: tuple[int, int] = (0, 0)
        # What aggregate needs to know of the bundle: its bounds (raw gating clips to them,
        # density's radius_scaled scales by them) and its gating head.
        self._aggregate_options: dict[str, Any] = {}
        self._planner_blend: float | None = None
        self._price_planner: ServedPlanner | None = None
        # Strategy → why this bundle cannot serve it (None: it can); the manifest never changes.
        self._unsupported: dict[str, str | None] = {}

    @property
    def ready(self) -> bool:
        """Whether :meth:`load` succeeded."""
        return self._manifest is not None

    @property
    def manifest(self) -> Manifest:
        """The validated manifest (only after :meth:`load`)."""
        if self._manifest is None:
            raise RuntimeError(f"bundle {self.bundle_dir} is not loaded")
        return self._manifest

    def load(self) -> None:
        """Read, check and open the bundle; afterwards :attr:`ready` is True.

        Checks, in order: manifest schema, manifest name = directory name, file hashes, graph
        inputs/outputs against the manifest (``planner.onnx``: one deterministic member's
        ``action``), and finite test inferences inside the action bounds, of 1 and 3
        observations, whose every output has the shape the manifest implies.

        Raises:
            BundleError: The first check that failed, with its reason.
        """
        manifest = read_manifest(self.bundle_dir)
        if manifest.name != self.bundle_dir.name:
            raise BundleError(
                f"manifest name {manifest.name!r} differs from its directory "
                f"{self.bundle_dir.name!r}"
            )
        contents = read_files(self.bundle_dir, manifest)
        ensemble = self._open(contents[ENSEMBLE_FILE], ENSEMBLE_FILE)
        outputs = [ACTION_OUTPUT, SIGMA_OUTPUT] if manifest.stochastic else [ACTION_OUTPUT]
        member_shape = [manifest.n_members, manifest.action_dim]
        _check_io(ensemble, ENSEMBLE_FILE, manifest.obs_dim, {o: member_shape for o in outputs})
        gating = None
        if manifest.has_gating:
            gating = self._open(contents[GATING_FILE], GATING_FILE)
            _check_io(gating, GATING_FILE, manifest.obs_dim, {GATING_OUTPUT: [manifest.n_members]})
        planner = None
        if manifest.has_planner:
            planner = self._open(contents[PLANNER_FILE], PLANNER_FILE)
            _check_io(
                planner, PLANNER_FILE, manifest.obs_dim, {ACTION_OUTPUT: [1, manifest.action_dim]}
            )
        self._ensemble, self._gating, self._output_names = ensemble, gating, outputs
        self._planner = planner
        self._dims = (manifest.n_members, manifest.action_dim)
        try:
            for batch in _PROBE_BATCHES:
                try:
                    probe = self.infer(np.zeros((batch, manifest.obs_dim), np.float32))
                except ModelOutputError as exc:
                    raise BundleError(f"test inference of {batch} observation(s): {exc}") from exc
                _check_probe(probe, manifest, batch)
        except BundleError:
            self._ensemble = self._gating = self._planner = None
            raise
        if manifest.price_planner is not None:
            self._price_planner = _open_price_planner(manifest, contents[PRICE_PLANNER_FILE])
        self._manifest = manifest
        self._aggregate_options = {
            "action_bounds": (np.asarray(manifest.action.low), np.asarray(manifest.action.high)),
            "gating_head": manifest.gating_head or "softmax",
        }
        self._planner_blend = manifest.planner_blend

    def infer(self, observations: Float32Array, *, gating: bool = True) -> MemberOutputs:
        """Run the graphs on a ``[B, F]`` float32 batch of raw observations.

        Batches of more than :data:`RUN_MAX_ROWS` run in slices of that many rows (module
        docstring).

        Args:
            observations: ``[B, F]`` raw observations.
            gating: Also run ``gating.onnx`` when the bundle has one (only the ``gating``
                strategy needs it, so `predict` skips it otherwise).

        Raises:
            ModelOutputError: A graph failed to run or gave an output of the wrong shape.
        """
        rows = observations.shape[0]
        if rows <= RUN_MAX_ROWS:
            return self._run(observations, gating)
        return MemberOutputs.concatenate(
            [
                self._run(observations[start : start + RUN_MAX_ROWS], gating)
                for start in range(0, rows, RUN_MAX_ROWS)
            ]
        )

    def _run(self, observations: Float32Array, gating: bool) -> MemberOutputs:
        """One run of the graphs on at most :data:`RUN_MAX_ROWS` rows, its outputs checked."""
        if self._ensemble is None:
            raise RuntimeError(f"bundle {self.bundle_dir} is not loaded")
        lone = observations.shape[0] == 1
        # A lone row runs as two (module docstring: rows must not depend on the batch size).
        feed = {INPUT_NAME: np.concatenate((observations, observations)) if lone else observations}
        members, action_dim = self._dims
        shape = (feed[INPUT_NAME].shape[0], members, action_dim)
        results = _run_checked(self._ensemble, ENSEMBLE_FILE, self._output_names, feed, shape)
        weights = None
        if gating and self._gating is not None:
            (weights,) = _run_checked(self._gating, GATING_FILE, [GATING_OUTPUT], feed, shape[:2])
        planner = None
        if self._planner is not None:
            planner_shape = (shape[0], 1, action_dim)
            (planned,) = _run_checked(
                self._planner, PLANNER_FILE, [ACTION_OUTPUT], feed, planner_shape
            )
            planner = planned[:, 0, :]
        outputs = MemberOutputs(
            actions=results[0],
            sigma=results[1] if len(results) > 1 else None,
            gating_weights=weights,
            planner_actions=planner,
        )
        return outputs.rows(0, 1) if lone else outputs

    def predict(
        self,
        observations: Float32Array,
        strategy: str,
        params: Mapping[str, Any] | None,
        context: Sequence[HomeContext] | None = None,
    ) -> Prediction:
        """Infer and aggregate a batch.

        Args:
            observations: ``[B, F]`` float32 raw observations (already validated as finite).
            strategy: Strategy name.
            params: Strategy parameters.
            context: Each row's prices and battery, for a bundle's price planner.

        Raises:
            AggregationError: Unknown strategy, one this bundle cannot support, or bad params.
            NonFiniteOutputError: Some observation drove the graphs to NaN or ±inf.
            ModelOutputError: A graph failed to run or gave an output of the wrong shape.
        """
        (result,) = self.predict_many([PredictCall(observations, strategy, params, context)])
        if isinstance(result, Exception):
            raise result
        return result

    def predict_many(self, calls: Sequence[PredictCall]) -> list[Prediction | PredictError]:
        """Predict several independent calls with one graph run: a micro-batch.

        Each result is what :meth:`predict` gives for that call alone (rows are independent in the
        graphs, in aggregation and in diversity, and bit-identical whatever the batch: module
        docstring), or the error it would raise, so one bad call does not fail its neighbours.
        Calls with the same strategy and no params are aggregated together.

        Raises:
            ModelOutputError: A graph failed to run or gave an output of the wrong shape (the
                bundle's fault: every call of the run fails alike).
        """
        if len(calls) == 1 and self._price_planner is None:
            return [self._predict_alone(calls[0])]
        results: list[Prediction | PredictError | None] = [None] * len(calls)
        runnable = []
        for index, call in enumerate(calls):
            reason = self._unsupported_reason(call.strategy)
            if reason is None:
                runnable.append(index)
            else:
                results[index] = AggregationError(reason, field="strategy")
        if runnable:
            self._predict_runnable(calls, runnable, results)
        finished = [r for r in results if r is not None]
        if len(finished) != len(calls):
            raise RuntimeError("predict_many left a call without a result")  # a bug, not input
        return finished

    def _unsupported_reason(self, strategy: str) -> str | None:
        if strategy not in self._unsupported:
            self._unsupported[strategy] = unsupported_reason(self.manifest, strategy)
        return self._unsupported[strategy]

    def _predict_alone(self, call: PredictCall) -> Prediction | PredictError:
        """What `predict_many` gives for one call, without its bookkeeping for several (a lone
        client's every request): the same functions on the same arrays, so the same bytes
        (``tests/service/test_runtime_exact.py``). Not for a bundle with a price planner, whose
        plan reads the call's context (`predict_many` runs those)."""
        reason = self._unsupported_reason(call.strategy)
        if reason is not None:
            return AggregationError(reason, field="strategy")
        outputs = self.infer(call.observations, gating=call.strategy in NEEDS_GATING)
        try:
            _check_finite(outputs)
        except NonFiniteOutputError as exc:
            return exc
        actions = outputs.actions.astype(np.float64)
        sigma = None if outputs.sigma is None else outputs.sigma.astype(np.float64)
        try:
            combined = aggregate(
                call.strategy,
                actions,
                sigma,
                call.params or None,
                outputs.gating_weights,
                **self._aggregate_options,
            )
        except AggregationError as exc:
            return exc
        rows = actions.shape[0]
        spread = diversity(actions, sigma)
        return Prediction(
            strategy=call.strategy,
            aggregate=self._planned(combined, outputs.planner_actions, 0, rows),
            diversity=served_diversity(spread, self._planner_blend or 0.0),
            member_diversity=spread,
            outputs=outputs,
        )

    def _predict_runnable(
        self,
        calls: Sequence[PredictCall],
        runnable: list[int],
        results: list[Prediction | PredictError | None],
    ) -> None:
        starts = [0]
        for index in runnable:
            starts.append(starts[-1] + calls[index].observations.shape[0])
        batch = [calls[i].observations for i in runnable]
        needs_gating = any(calls[i].strategy in NEEDS_GATING for i in runnable)
        outputs = self.infer(
            np.concatenate(batch) if len(batch) > 1 else batch[0], gating=needs_gating
        )
        if self._price_planner is not None:  # reported and blended as planner.onnx's action
            planner = self._price_planner
            planned = [planner.actions(calls[i].observations, calls[i].context) for i in runnable]
            outputs = replace(outputs, planner_actions=np.concatenate(planned))
        finite = _all_finite(outputs.actions) and _all_finite(outputs.sigma)
        finite = finite and _all_finite(outputs.gating_weights)
        finite = finite and _all_finite(outputs.planner_actions)
        # One float64 copy shared by aggregation and diversity (they would each convert).
        actions = outputs.actions.astype(np.float64)
        sigma = None if outputs.sigma is None else outputs.sigma.astype(np.float64)
        spread = diversity(actions, sigma)  # the same for every strategy
        served = served_diversity(spread, self._planner_blend or 0.0)
        # Calls that share a strategy and take no params share one aggregation.
        groups: dict[str, list[int]] = {}
        for slot, index in enumerate(runnable):
            call = calls[index]
            start, stop = starts[slot], starts[slot + 1]
            if not finite:  # find the calls it concerns (the common case skips this)
                try:
                    _check_finite(outputs.rows(start, stop))
                except NonFiniteOutputError as exc:
                    results[index] = exc
                    continue
            if call.params:
                results[index] = self._aggregated(
                    call, slice(start, stop), actions, sigma, (served, spread), outputs
                )
            else:
                groups.setdefault(call.strategy, []).append(slot)
        gating = outputs.gating_weights
        for strategy, slots in groups.items():
            picked: slice | NDArray[np.intp] = slice(None)  # every row: index nothing
            if len(slots) < len(runnable):
                picked = np.concatenate([np.arange(starts[s], starts[s + 1]) for s in slots])
            try:
                combined = aggregate(
                    strategy,
                    actions[picked],
                    None if sigma is None else sigma[picked],
                    None,
                    None if gating is None else gating[picked],
                    **self._aggregate_options,
                )
            except AggregationError as exc:
                for slot in slots:
                    results[runnable[slot]] = exc
                continue
            offset = 0
            for slot in slots:
                start, stop = starts[slot], starts[slot + 1]
                end = offset + stop - start
                results[runnable[slot]] = Prediction(
                    strategy=strategy,
                    aggregate=self._planned(
                        _aggregate_rows(combined, offset, end), outputs.planner_actions, start, stop
                    ),
                    diversity=_diversity_rows(served, start, stop),
                    outputs=outputs.rows(start, stop),
                    member_diversity=_diversity_rows(spread, start, stop),
                )
                offset = end

    def _aggregated(
        self,
        call: PredictCall,
        rows: slice,
        actions: NDArray[np.float64],
        sigma: NDArray[np.float64] | None,
        spreads: tuple[Diversity, Diversity],
        outputs: MemberOutputs,
    ) -> Prediction | AggregationError:
        """One call with params: its own aggregation; ``spreads`` is (served, members') D."""
        mine = outputs.rows(rows.start, rows.stop)
        try:
            combined = aggregate(
                call.strategy,
                actions[rows],
                None if sigma is None else sigma[rows],
                call.params,
                mine.gating_weights,
                **self._aggregate_options,
            )
        except AggregationError as exc:
            return exc
        return Prediction(
            strategy=call.strategy,
            aggregate=self._planned(combined, outputs.planner_actions, rows.start, rows.stop),
            diversity=_diversity_rows(spreads[0], rows.start, rows.stop),
            outputs=mine,
            member_diversity=_diversity_rows(spreads[1], rows.start, rows.stop),
        )

    def _planned(
        self, combined: Aggregate, planner: Float32Array | None, start: int, stop: int
    ) -> Aggregate:
        """The strategy's decision for rows ``start:stop``, blended with the bundle's planner."""
        if planner is None or self._planner_blend is None:
            return combined
        bounds = self._aggregate_options["action_bounds"]
        return blend_planner(combined, planner[start:stop], self._planner_blend, bounds)

    def _open(self, model_bytes: bytes, file_name: str) -> ort.InferenceSession:
        try:
            return ort.InferenceSession(
                model_bytes, session_options(self._threads), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises several unrelated types for bad graphs
            raise BundleError(f"{file_name} is not a loadable ONNX graph: {exc}") from exc


def _open_price_planner(manifest: Manifest, data: bytes) -> ServedPlanner:
    """The bundle's price planner, with a finite, in-bounds test plan (as planner.onnx gets)."""
    planner = open_price_planner(manifest, data)
    probe = planner.actions(np.zeros((max(_PROBE_BATCHES), manifest.obs_dim), np.float32), None)
    low, high = manifest.action.low, manifest.action.high
    if not (np.all(np.isfinite(probe)) and np.all(probe >= low) and np.all(probe <= high)):
        raise BundleError(
            f"{PRICE_PLANNER_FILE}'s test plan gave actions that are not finite or outside the "
            "manifest's action bounds"
        )
    return planner


def _run_checked(
    session: ort.InferenceSession,
    file_name: str,
    names: list[str],
    feed: dict[str, Float32Array],
    shape: tuple[int, ...],
) -> list[Float32Array]:
    """``session.run(names, feed)``, every output of ``shape``, or :class:`ModelOutputError`."""
    try:
        results: list[Float32Array] = session.run(names, feed)
    except Exception as exc:  # onnxruntime raises several unrelated types for a failed run
        raise ModelOutputError(f"{file_name} failed to run: {exc}") from exc
    for name, result in zip(names, results, strict=True):
        if result.shape != shape:
            raise ModelOutputError(
                f"{file_name} output {name!r} has shape {list(result.shape)} for "
                f"{shape[0]} observations; the manifest implies {list(shape)}"
            )
    return results


def _check_finite(outputs: MemberOutputs) -> None:
    """Refuse outputs that are not finite, naming the observation rows that caused them."""
    if (
        _all_finite(outputs.actions)
        and _all_finite(outputs.sigma)
        and _all_finite(outputs.gating_weights)
        and _all_finite(outputs.planner_actions)
    ):
        return
    bad = ~np.isfinite(outputs.actions).all(axis=(1, 2))
    if outputs.sigma is not None:
        bad |= ~np.isfinite(outputs.sigma).all(axis=(1, 2))
    if outputs.gating_weights is not None:
        bad |= ~np.isfinite(outputs.gating_weights).all(axis=1)
    if outputs.planner_actions is not None:
        bad |= ~np.isfinite(outputs.planner_actions).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)[:_REPORTED_ROWS].tolist()
        raise NonFiniteOutputError(
            f"the ensemble gave non-finite outputs for observation rows {rows}: their values are "
            "far outside the range the bundle was trained on"
        )


def _aggregate_rows(combined: Aggregate, start: int, stop: int) -> Aggregate:
    weights = combined.weights
    return Aggregate(
        action=combined.action[start:stop],
        weights=None if weights is None else weights[start:stop],
    )


def _diversity_rows(spread: Diversity, start: int, stop: int) -> Diversity:
    cv = spread.sigma_cv
    return Diversity(
        action_std=spread.action_std[start:stop],
        sigma_cv=None if cv is None else cv[start:stop],
    )


def _all_finite(values: Float32Array | None) -> bool:
    """Whether every value is finite, in one reduction (the common case on the hot path).

    The float64 sum of float32 values is finite exactly when they all are: NaN and ±inf propagate
    (inf − inf is NaN), and no float32 sum of fewer than ~10²⁷⁰ terms can overflow float64.
    """
    return values is None or math.isfinite(np.add.reduce(values, axis=None, dtype=np.float64))


def _check_io(
    session: ort.InferenceSession, file_name: str, obs_dim: int, outputs: dict[str, list[int]]
) -> None:
    """Graph input ``observation [batch, F]`` and the named outputs ``[batch, *shape]``, float32."""
    inputs = session.get_inputs()
    if [i.name for i in inputs] != [INPUT_NAME]:
        raise BundleError(
            f"{file_name} inputs are {[i.name for i in inputs]}, expected ['observation']"
        )
    _check_tensor(file_name, inputs[0], [obs_dim])
    found = {o.name: o for o in session.get_outputs()}
    if sorted(found) != sorted(outputs):
        raise BundleError(f"{file_name} outputs are {sorted(found)}, expected {sorted(outputs)}")
    for name, shape in outputs.items():
        _check_tensor(file_name, found[name], shape)


def _check_tensor(file_name: str, tensor: Any, trailing: list[int]) -> None:
    if tensor.type != "tensor(float)":
        raise BundleError(f"{file_name} {tensor.name} is {tensor.type}, expected tensor(float)")
    shape = list(tensor.shape)
    if len(shape) != 1 + len(trailing) or isinstance(shape[0], int):
        raise BundleError(
            f"{file_name} {tensor.name} has shape {shape}, expected [batch, {trailing}] with a "
            "dynamic batch axis"
        )
    if shape[1:] != trailing:
        raise BundleError(
            f"{file_name} {tensor.name} has shape {shape}; the manifest implies [batch, {trailing}]"
        )


def _check_probe(outputs: MemberOutputs, manifest: Manifest, batch: int) -> None:
    """The test inference must be finite, inside the action bounds, with valid σ and weights."""
    if outputs.actions.shape != (batch, manifest.n_members, manifest.action_dim):
        raise BundleError(f"test inference gave actions of shape {outputs.actions.shape}")
    if not np.all(np.isfinite(outputs.actions)):
        raise BundleError("test inference gave non-finite actions")
    low, high = np.asarray(manifest.action.low), np.asarray(manifest.action.high)
    if np.any(outputs.actions < low - _BOUNDS_ATOL) or np.any(
        outputs.actions > high + _BOUNDS_ATOL
    ):
        raise BundleError("test inference gave actions outside the manifest's action bounds")
    if outputs.sigma is not None and not np.all(np.isfinite(outputs.sigma) & (outputs.sigma > 0)):
        raise BundleError("test inference gave σ that is not finite and positive")
    planner = outputs.planner_actions
    if planner is not None and not (
        np.all(np.isfinite(planner))
        and np.all(planner >= low - _BOUNDS_ATOL)
        and np.all(planner <= high + _BOUNDS_ATOL)
    ):
        raise BundleError(
            "planner.onnx's test inference gave actions that are not finite or outside the "
            "manifest's action bounds"
        )
    weights = outputs.gating_weights
    if weights is None:
        return
    if manifest.gating_head == "raw":  # any sign and sum: the weighted action is clipped
        if not np.all(np.isfinite(weights)):
            raise BundleError("gating.onnx (raw head) gave non-finite weights")
    elif not (
        np.all(np.isfinite(weights) & (weights >= 0))
        and np.allclose(weights.sum(axis=1), 1.0, atol=1e-4)
    ):
        raise BundleError("gating.onnx gave weights that are not non-negative rows summing to 1")
