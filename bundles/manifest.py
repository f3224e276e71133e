"""The model bundle on disk: its manifest schema and the file checks made before loading graphs.

A bundle is a directory holding ``manifest.json``, ``ensemble.onnx`` and optionally ``gating.onnx``
and either ``planner.onnx`` or ``price_planner.npz`` (docs/design.md §2). This module knows
nothing about onnxruntime; :mod:`service.runtime` checks the graphs themselves.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from functools import cached_property
from pathlib import Path
from typing import Any, Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

from bundles.aggregation import GATING_HEADS, NEEDS_GATING, NEEDS_SIGMA, STRATEGIES
from bundles.planning import PLANNED_INPUTS, HomeBattery, PlannerFile, ServedPlanner

FORMAT_VERSION = 1
"""Manifest format 1: one stack of members sharing shape, preprocessing and stochasticity."""
FORMAT_VERSION_2 = 2
"""Manifest format 2: members of their own algorithm, shape and preprocessing (design §2)."""
FORMAT_VERSIONS = (FORMAT_VERSION, FORMAT_VERSION_2)
"""The manifest ``format_version`` values this service reads."""

MANIFEST_FILE = "manifest.json"
ENSEMBLE_FILE = "ensemble.onnx"
GATING_FILE = "gating.onnx"
PLANNER_FILE = "planner.onnx"
PRICE_PLANNER_FILE = "price_planner.npz"
"""The price planner's chain and knobs (``price_planner``; `bundles.planning`): numpy arrays."""
BUNDLE_FILES = frozenset({ENSEMBLE_FILE, GATING_FILE, PLANNER_FILE, PRICE_PLANNER_FILE})
"""Files a manifest may list; anything else (a path, a stray name) is refused."""

INPUT_NAME = "observation"
"""Graph input of both graphs: float32 ``[batch, obs_dim]`` raw observations."""
ACTION_OUTPUT = "action"
"""``ensemble.onnx`` output: float32 ``[batch, members, action_dim]`` scaled member actions."""
SIGMA_OUTPUT = "sigma"
"""``ensemble.onnx`` output of stochastic bundles: float32 ``[batch, members, action_dim]`` σ."""
GATING_OUTPUT = "weights"
"""``gating.onnx`` output: float32 ``[batch, members]``; for the ``softmax`` head (the default)
non-negative rows summing to 1, for the ``raw`` head any finite weights (``gating.head``).
``planner.onnx`` has the graph of a one-member deterministic bundle: input ``observation``, output
``action`` float32 ``[batch, 1, action_dim]`` (``planner.blend``)."""

MAX_MANIFEST_BYTES = 4 * 1024 * 1024
"""Largest ``manifest.json`` read (the embedded 20-member one is 34 kB)."""
MAX_GRAPH_BYTES = 256 * 1024 * 1024
"""Largest graph file read; a bundle near it needs a memory limit well above deploy/k8s's."""

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Bundle names: a directory name that cannot climb out of the model repository (no ``/``, no
leading ``.``)."""

_SHA256_PATTERN = r"^[0-9a-f]{64}$"

NEUTRAL_INPUT = 0.0
"""The value the service gives an observation the bundle's graphs do not read, when a by-name
observation leaves it out (`Manifest.inputs`). Any finite value gives the same answer: a format 2
``onnx`` member gathers only its ``inputs`` columns, and an ``mlp`` member multiplies an unread
column (after its z-score, finite for a finite value) by exact-zero first-layer weights. 0.0 is
finite whatever the z-score, and is what the load-time test observation of `service.runtime`
uses."""


class BundleError(Exception):
    """A bundle failed a check; the message is the reason, fit to show an operator or a client."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ObservationSpec(_Strict):
    """Names and units of the raw observation vector, in graph input order."""

    names: list[str] = Field(min_length=1)
    units: list[str]

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if len(self.units) != len(self.names):
            raise ValueError(f"{len(self.names)} names but {len(self.units)} units")
        if len(set(self.names)) != len(self.names):
            raise ValueError("observation names must be unique")
        return self


class ActionSpec(_Strict):
    """Names and bounds of each action dimension."""

    names: list[str] = Field(min_length=1)
    low: list[float]
    high: list[float]

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if not len(self.names) == len(self.low) == len(self.high):
            raise ValueError("action names, low and high must have the same length")
        if any(lo >= hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError("every action low must be below its high")
        return self


class MemberSpec(_Strict):
    """Where one ensemble member came from (format 1)."""

    algorithm: str
    seed: int
    stochastic: bool


class MemberSpecV2(_Strict):
    """One member of a format 2 bundle: its algorithm, shape and preprocessing (design §2)."""

    algorithm: str = Field(min_length=1)
    """What trained it (``sac``, ``td3``, ``ppo``, ``sb3_td3``…)."""
    seed: int | None = None
    stochastic: bool
    """Whether the member has a σ (the graph reports σ only if every member does)."""
    branch: int = Field(ge=0)
    """The graph branch computing it; members of one branch are fused in one stack."""
    architecture: Literal["mlp", "onnx"]
    """``mlp``: a Chorus ReLU MLP of ``hidden_sizes``; ``onnx``: an embedded foreign graph."""
    hidden_sizes: list[int] | None = None
    """Hidden layer widths of an ``mlp`` member (``None`` for a foreign graph)."""
    inputs: list[str] = Field(min_length=1)
    """The observations it reads (the others are masked)."""
    normalization: Literal["zscore", "none"]
    """Preprocessing the graph applies before the member: its own z-score, or none."""
    source: str = ""
    """Where it was taken from (checkpoint, bundle or ONNX file)."""

    @model_validator(mode="after")
    def _shape(self) -> Self:
        if self.architecture == "mlp" and (not self.hidden_sizes or min(self.hidden_sizes) < 1):
            raise ValueError("an mlp member needs hidden_sizes, every width >= 1")
        if len(set(self.inputs)) != len(self.inputs):
            raise ValueError("a member's inputs must be unique")
        return self


class GatingSpec(_Strict):
    """What the bundle's ``gating.onnx`` outputs, and the run that trained it."""

    head: str
    """``softmax``: weights ≥ 0, rows sum to 1; ``raw``: any finite weights, the weighted sum is
    clipped to the action bounds (``bundles.aggregation.GATING_HEADS``)."""
    training: dict[str, Any] = Field(default_factory=dict)
    """Free-form provenance of the gating run (config, costs reached)."""

    @field_validator("head")
    @classmethod
    def _known_head(cls, value: str) -> str:
        if value not in GATING_HEADS:
            raise ValueError(f"unknown gating head {value!r}; expected one of {list(GATING_HEADS)}")
        return value


class PlannerSpec(_Strict):
    """The bundle's ``planner.onnx``: a controller every decision is blended with.

    Every strategy's action a becomes ``clip((1 − blend)·a + blend·p, low, high)``, p the
    planner's action for the same observation (``bundles.aggregation.blend_planner``): what
    ``chorus drive --rule-blend`` does in the client, served by the bundle itself.
    """

    blend: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)
    """The planner's share of every action, in [0, 1]."""
    algorithm: str = Field(min_length=1)
    """What it is (``sdp``: the stochastic dynamic program of ``clients.sim.sdp``)."""
    source: str = ""
    """Where ``chorus compose`` took it from."""
    training: dict[str, Any] = Field(default_factory=dict)
    """Free-form provenance (what it was fitted on, how the blend was chosen)."""


PRICE_PLANNER_INPUTS = PLANNED_INPUTS
"""The observations the price planner reads (its spec's ``inputs`` names a column for each)."""


HOME_BATTERY_LIMIT = 1000.0
"""The largest capacity (kWh) and power (kW) a battery profile may give: beyond, a unit mistake."""


class BatteryProfile(_Strict):
    """A home's battery as its profile gives it (`bundles.planning.flat_battery`)."""

    capacity_kwh: float = Field(gt=0.0, le=HOME_BATTERY_LIMIT, allow_inf_nan=False)
    charge_kw: float = Field(gt=0.0, le=HOME_BATTERY_LIMIT, allow_inf_nan=False)
    discharge_kw: float | None = Field(
        default=None, gt=0.0, le=HOME_BATTERY_LIMIT, allow_inf_nan=False
    )
    """None: ``charge_kw`` both ways."""
    reserve_soc: float = Field(default=0.0, ge=0.0, lt=1.0, allow_inf_nan=False)
    """The SoC (a fraction) a discharge stops at."""
    efficiency: float = Field(default=0.9, gt=0.0, le=1.0, allow_inf_nan=False)
    """Round-trip efficiency, at every power."""

    def home_battery(self) -> HomeBattery:
        return HomeBattery(
            self.capacity_kwh, self.charge_kw, self.discharge_kw, self.reserve_soc, self.efficiency
        )


class PricePlannerSpec(_Strict):
    """The bundle's ``price_planner.npz``: a planner that plans with the prices and the battery a
    request carries (`bundles.planning.PricePlanner`), blended into every action exactly as
    ``planner.onnx`` is (``bundles.aggregation.blend_planner``)."""

    file: Literal["price_planner.npz"] = "price_planner.npz"
    blend: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)
    """The planner's share of every action, in [0, 1]."""
    inputs: dict[str, str]
    """The observation each of ``PRICE_PLANNER_INPUTS`` is read from: ``hour`` (the observed
    clock hour, CityLearn's 1–24 or 0–23; the plan starts at the next), ``non_shiftable_load`` and
    ``solar_generation`` (kWh of the hour just past), ``electrical_storage_soc`` (a fraction)."""
    price_observation: str | None = None
    """The observation holding the hour's import price: a request without ``context`` plans with
    it repeated over the horizon; None: with a flat price of 1 (plain self-consumption)."""
    battery: BatteryProfile
    """The battery a request plans for when its ``context`` names none."""
    source: str = ""
    """Where the chain was fitted."""

    @field_validator("inputs")
    @classmethod
    def _all_inputs(cls, value: dict[str, str]) -> dict[str, str]:
        if sorted(value) != sorted(PRICE_PLANNER_INPUTS):
            raise ValueError(f"inputs must name exactly {list(PRICE_PLANNER_INPUTS)}")
        return value


class InputsSpec(_Strict):
    """Which observations a bundle's graphs read (design §2, "Inputs"), derived from its manifest.

    Not a field of ``manifest.json``: `Manifest.inputs` derives it from what every manifest already
    records, so old bundles declare it too. ``GET /v1/models/{name}`` reports it as ``inputs``.
    """

    required: list[str]
    """Names an observation must give: those some graph of the bundle reads, in graph order."""
    unread: list[str]
    """Names no graph reads: a by-name observation may leave them out (filled with `neutral`)."""
    neutral: float = NEUTRAL_INPUT
    """What a left-out unread name is filled with (`NEUTRAL_INPUT`); it cannot change the answer."""


class Manifest(_Strict):
    """``manifest.json``, format version 1 or 2 (design §2)."""

    format_version: int
    name: str
    version: str = Field(min_length=1, max_length=128)
    observation: ObservationSpec
    action: ActionSpec
    members: list[MemberSpec | MemberSpecV2] = Field(min_length=1)
    default_strategy: str
    files: dict[str, str]
    training: dict[str, Any] = Field(default_factory=dict)
    gating: GatingSpec | None = None
    """The gating network's head; a bundle listing ``gating.onnx`` without it has a softmax head."""
    planner: PlannerSpec | None = None
    """The planner every action is blended with; required exactly when ``planner.onnx`` is
    listed."""
    price_planner: PricePlannerSpec | None = None
    """The price- and battery-aware planner every action is blended with; required exactly when
    ``price_planner.npz`` is listed; a bundle carries at most one planner."""

    @model_serializer(mode="wrap")
    def _without_absent_price_planner(self, handler: SerializerFunctionWrapHandler) -> Any:
        # Manifests written before the price planner existed must be rewritten byte for byte.
        fields = handler(self)
        if isinstance(fields, dict) and fields.get("price_planner", 0) is None:
            del fields["price_planner"]
        return fields

    @field_validator("format_version")
    @classmethod
    def _known_format(cls, value: int) -> int:
        if value not in FORMAT_VERSIONS:
            raise ValueError(
                f"unsupported format_version {value}; this service reads {list(FORMAT_VERSIONS)}"
            )
        return value

    @field_validator("members", mode="before")
    @classmethod
    def _members_of_format(cls, value: Any, info: ValidationInfo) -> Any:
        """Each format has its own member schema; name the first entry that breaks it."""
        spec = MemberSpecV2 if info.data.get("format_version") == FORMAT_VERSION_2 else MemberSpec
        if not isinstance(value, list):
            return value
        members = []
        for index, entry in enumerate(value):
            try:
                members.append(spec.model_validate(entry))
            except ValidationError as exc:
                raise ValueError(f"member {index}: {_describe(exc)}") from None
        return members

    @field_validator("name")
    @classmethod
    def _safe_name(cls, value: str) -> str:
        if not NAME_PATTERN.match(value):
            raise ValueError(f"bundle name {value!r} must match {NAME_PATTERN.pattern}")
        return value

    @field_validator("files")
    @classmethod
    def _known_files(cls, value: dict[str, str]) -> dict[str, str]:
        if ENSEMBLE_FILE not in value:
            raise ValueError(f"files must list {ENSEMBLE_FILE}")
        for file_name, digest in value.items():
            if file_name not in BUNDLE_FILES:
                raise ValueError(f"unexpected file {file_name!r}; allowed: {sorted(BUNDLE_FILES)}")
            if not re.match(_SHA256_PATTERN, digest):
                raise ValueError(f"hash of {file_name} must be 64 lowercase hex digits (sha256)")
        return value

    @model_validator(mode="after")
    def _coherent(self) -> Self:
        if self.gating is not None and GATING_FILE not in self.files:
            raise ValueError(f"gating describes a gating network, but files lacks {GATING_FILE}")
        if (self.planner is None) != (PLANNER_FILE not in self.files):
            raise ValueError(
                f"planner and files' {PLANNER_FILE} go together: a bundle lists both or neither"
            )
        if (self.price_planner is None) != (PRICE_PLANNER_FILE not in self.files):
            raise ValueError(
                f"price_planner and files' {PRICE_PLANNER_FILE} go together: a bundle lists both "
                "or neither"
            )
        if self.planner is not None and self.price_planner is not None:
            raise ValueError("a bundle carries one planner: planner or price_planner, not both")
        if self.price_planner is not None:
            read = [*self.price_planner.inputs.values(), self.price_planner.price_observation]
            unknown = sorted({n for n in read if n is not None} - set(self.observation.names))
            if unknown:
                raise ValueError(f"price_planner reads unknown observations {unknown}")
        if self.format_version == FORMAT_VERSION and len({m.stochastic for m in self.members}) != 1:
            raise ValueError("members must be all stochastic or all deterministic (one graph)")
        if self.format_version == FORMAT_VERSION_2:
            self._check_branches()
        if self.default_strategy not in self.strategies:
            raise ValueError(
                f"default_strategy {self.default_strategy!r} is not supported by this bundle; "
                f"supported: {list(self.strategies)}"
            )
        return self

    def _check_branches(self) -> None:
        """Format 2: inputs are observation names; each branch is a run of alike members."""
        names = set(self.observation.names)
        seen: list[int] = []
        kinds: dict[int, tuple[bool, str]] = {}
        for index, member in enumerate(self.members):
            assert isinstance(member, MemberSpecV2)  # _members_of_format
            unknown = sorted(set(member.inputs) - names)
            if unknown:
                raise ValueError(f"member {index} reads unknown observations {unknown}")
            if not seen or seen[-1] != member.branch:
                if member.branch != len(seen):
                    raise ValueError(
                        f"member {index} is in branch {member.branch}; branches must be numbered "
                        f"0, 1, … in member order, each one run of members (expected {len(seen)})"
                    )
                seen.append(member.branch)
            kind = (member.stochastic, member.architecture)
            if kinds.setdefault(member.branch, kind) != kind:
                raise ValueError(
                    f"member {index} differs from its branch {member.branch} in stochastic or "
                    "architecture"
                )

    @cached_property
    def inputs(self) -> InputsSpec:
        """The observations the graphs read (required) and those they do not (unread).

        Format 1 members read every observation (their masks are not recorded). Format 2 members
        read their recorded ``inputs``; ``gating.onnx`` and ``planner.onnx`` record none, so a
        bundle carrying either reads every observation; a price planner reads its ``inputs`` and
        ``price_observation``.
        """
        names = self.observation.names
        if (
            self.format_version == FORMAT_VERSION
            or self.has_gating
            or self.has_planner
            or any(not isinstance(m, MemberSpecV2) for m in self.members)
        ):
            return InputsSpec(required=list(names), unread=[])
        read = {name for m in self.members if isinstance(m, MemberSpecV2) for name in m.inputs}
        if self.price_planner is not None:  # it reads its four inputs and its price
            read |= set(self.price_planner.inputs.values())
            if self.price_planner.price_observation is not None:
                read.add(self.price_planner.price_observation)
        return InputsSpec(
            required=[n for n in names if n in read],
            unread=[n for n in names if n not in read],
        )

    @cached_property
    def observation_index(self) -> dict[str, int]:
        """Observation name → its column in the graph input."""
        return {name: index for index, name in enumerate(self.observation.names)}

    @property
    def deterministic_members(self) -> list[int]:
        """Indices of the members without σ."""
        return [index for index, m in enumerate(self.members) if not m.stochastic]

    @property
    def obs_dim(self) -> int:
        """Length of the observation vector."""
        return len(self.observation.names)

    @property
    def action_dim(self) -> int:
        """Number of action dimensions."""
        return len(self.action.names)

    @property
    def n_members(self) -> int:
        """Number of ensemble members."""
        return len(self.members)

    @property
    def stochastic(self) -> bool:
        """Whether the members report σ (the graph has a ``sigma`` output): all are stochastic.

        A format 2 bundle that mixes stochastic and deterministic members has no ``sigma``.
        """
        return all(m.stochastic for m in self.members)

    @property
    def has_gating(self) -> bool:
        """Whether the bundle carries ``gating.onnx``."""
        return GATING_FILE in self.files

    @property
    def has_planner(self) -> bool:
        """Whether the bundle carries ``planner.onnx`` (every action is blended with it)."""
        return self.planner is not None

    @property
    def planner_blend(self) -> float | None:
        """The share of every action the bundle's planner (either kind) holds; None without."""
        if self.planner is not None:
            return self.planner.blend
        return None if self.price_planner is None else self.price_planner.blend

    @property
    def gating_head(self) -> str | None:
        """The gating network's head (``softmax`` unless the manifest says), None without one."""
        if not self.has_gating:
            return None
        return "softmax" if self.gating is None else self.gating.head

    @property
    def strategies(self) -> tuple[str, ...]:
        """Strategy names this bundle supports, in the order of :data:`STRATEGIES`."""
        return tuple(
            s
            for s in STRATEGIES
            if (self.stochastic or s not in NEEDS_SIGMA)
            and (self.has_gating or s not in NEEDS_GATING)
        )


def unsupported_reason(manifest: Manifest, strategy: str) -> str | None:
    """Why ``strategy`` cannot run on this bundle, or ``None`` when it can."""
    deterministic = manifest.deterministic_members
    if strategy in NEEDS_SIGMA and 0 < len(deterministic) < manifest.n_members:
        named = ", ".join(f"{i} ({manifest.members[i].algorithm})" for i in deterministic)
        return (
            f"strategy {strategy!r} weighs members by their σ, but bundle {manifest.name!r} mixes "
            f"stochastic and deterministic members and reports no σ; deterministic members: "
            f"{named}"
        )
    if strategy in NEEDS_SIGMA and not manifest.stochastic:
        return (
            f"strategy {strategy!r} weighs members by their σ, but the members of bundle "
            f"{manifest.name!r} are deterministic and report no σ"
        )
    if strategy in NEEDS_GATING and not manifest.has_gating:
        return f"strategy {strategy!r} needs gating.onnx, which bundle {manifest.name!r} lacks"
    return None


def read_manifest(bundle_dir: Path) -> Manifest:
    """Parse and validate ``bundle_dir/manifest.json``.

    Raises:
        BundleError: Missing or unreadable manifest, invalid JSON, or a schema violation.
    """
    path = bundle_dir / MANIFEST_FILE
    try:
        raw = json.loads(read_regular_file(path, MAX_MANIFEST_BYTES, str(path)).decode("utf-8"))
    except FileNotFoundError as exc:
        raise BundleError(f"{path} is missing") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path} is not readable JSON: {exc}") from exc
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        raise BundleError(f"{path} is invalid: {_describe(exc)}") from exc


def read_files(bundle_dir: Path, manifest: Manifest) -> dict[str, bytes]:
    """Read every file the manifest lists and check it against its sha256.

    The bytes returned are the bytes that were hashed, so a file replaced after the check cannot
    slip an unchecked graph into onnxruntime.

    Returns:
        File name → contents, for every file in ``manifest.files``.

    Raises:
        BundleError: A file is missing, its hash differs, or ``gating.onnx`` or ``planner.onnx``
            is present unlisted (a half-written bundle, or one whose manifest forgot it).
    """
    contents = {}
    for file_name, expected in manifest.files.items():
        path = bundle_dir / file_name
        try:
            data = read_regular_file(path, MAX_GRAPH_BYTES, file_name)
        except FileNotFoundError as exc:
            raise BundleError(f"{file_name} is listed in the manifest but missing") from exc
        except OSError as exc:
            raise BundleError(f"{file_name} is not readable: {exc}") from exc
        actual = hashlib.sha256(data).hexdigest()
        if actual != expected:
            raise BundleError(
                f"{file_name} has sha256 {actual}, the manifest says {expected}; "
                "the bundle is corrupt or half-written"
            )
        contents[file_name] = data
    for optional in (GATING_FILE, PLANNER_FILE, PRICE_PLANNER_FILE):
        if (bundle_dir / optional).exists() and optional not in manifest.files:
            raise BundleError(f"{optional} is present but not listed in the manifest's files")
    return contents


def open_price_planner(manifest: Manifest, data: bytes) -> ServedPlanner:
    """The bundle's price planner from its ``price_planner.npz`` bytes (already hash-checked).

    Raises:
        BundleError: the bundle has none, the file is unreadable, or the planner refuses its
            chain, knobs or default battery.
    """
    spec = manifest.price_planner
    if spec is None:
        raise BundleError(f"bundle {manifest.name!r} has no price_planner")
    names = manifest.observation.names
    try:
        file = PlannerFile.from_bytes(data)
        return ServedPlanner(
            file,
            [names.index(spec.inputs[name]) for name in PRICE_PLANNER_INPUTS],
            None if spec.price_observation is None else names.index(spec.price_observation),
            spec.battery.home_battery(),
        )
    except ValueError as exc:
        raise BundleError(f"{PRICE_PLANNER_FILE} is invalid: {exc}") from exc


def read_regular_file(path: Path, max_bytes: int, label: str) -> bytes:
    """The contents of ``path`` (symlinks followed): a regular file of at most ``max_bytes``.

    Opened non-blocking and checked with ``fstat`` on the open descriptor, so a FIFO, device or
    directory put in a bundle never blocks the reader (it is refused at once), and what is checked
    is what is read, even if the name is swapped meanwhile.

    Args:
        path: The file.
        max_bytes: Larger files are refused before reading.
        label: How messages name the file.

    Raises:
        FileNotFoundError: Nothing at ``path`` (or a dangling symlink).
        BundleError: Not a regular file, or larger than ``max_bytes``.
        OSError: It cannot be opened or read.
    """
    descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    try:
        info = os.fstat(descriptor)
        if not stat.S_ISREG(info.st_mode):
            raise BundleError(f"{label} is not a regular file ({_file_kind(info.st_mode)})")
        if info.st_size > max_bytes:
            raise BundleError(
                f"{label} has {info.st_size} bytes, more than the {max_bytes} allowed"
            )
        with open(descriptor, "rb", closefd=False) as file:
            data = file.read(max_bytes + 1)
    finally:
        os.close(descriptor)
    if len(data) > max_bytes:  # it grew after fstat
        raise BundleError(f"{label} has more than the {max_bytes} bytes allowed")
    return data


def _file_kind(mode: int) -> str:
    kinds = {
        stat.S_ISFIFO: "a FIFO",
        stat.S_ISDIR: "a directory",
        stat.S_ISCHR: "a character device",
        stat.S_ISBLK: "a block device",
        stat.S_ISSOCK: "a socket",
    }
    return next((kind for test, kind in kinds.items() if test(mode)), "not a plain file")


def _describe(exc: ValidationError) -> str:
    """One line per pydantic error: ``field.path: message``."""
    parts = []
    for error in exc.errors():
        location = ".".join(str(p) for p in error["loc"]) or "manifest"
        parts.append(f"{location}: {error['msg']}")
    return "; ".join(parts)
