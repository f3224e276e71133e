"""The stochastic-DP controller (`clients.sim.sdp`) as an ONNX actor a bundle can hold.

    python -m trainer.sdp_actor --out sdp.onnx          # fitted on fold 1's sources, train split
    python -m trainer.sdp_actor --out big.onnx --capacity-kwh 13.5 --power-kw 5  # another battery
    python -m trainer.sdp_actor --out mine.onnx --history home.csv --capacity-kwh 10  # own data
    chorus compose spec.json --out service/models/sdp    # spec: {"onnx": "sdp.onnx"}

The graph computes what `clients.sim.sdp.SdpPolicy.__call__` computes, in float64 from the float32
observation: the same tables, candidates, battery model, tie rule and clip, so the served action
equals the numpy policy's to float rounding (`tests/clients/sim/test_sdp.py` compares them).
Non-finite rows, which the numpy policy answers with 0, never reach it: the service refuses them
with a 4xx. ``--history FILE`` (repeatable: one file per home, or per stretch of one) fits it on a
home's own hourly record instead of fold 1's sources: a CSV whose header names at least
``clients.sim.sdp.HISTORY_FIELDS`` — ``hour`` (1–24, CityLearn's), ``non_shiftable_load`` and
``solar_generation`` (kWh in the hour), ``electricity_pricing`` ($/kWh) and ``carbon_intensity``
(kg/kWh) — one row per hour in time order; other columns are ignored, an empty cell is a gap. Pairs
across a gap or a skipped hour are dropped (`clients.sim.sdp.history_pairs`), and every clock hour
needs ``MIN_SAMPLES`` pairs, so about three weeks of record at the least. With ``--fit-buildings``
too, the home's pairs are pooled with those buildings' train split:
``research/training/sdp/own_history.md`` measured that pooled fit below both the home's own and the
sources' alone.

Its one input is ``[batch, 4]``: ``hour``, ``non_shiftable_load``, ``solar_generation`` and
``electrical_storage_soc``, declared in the file's ``chorus.*`` metadata
(`trainer.external`) with ``output = "action"``, so ``chorus compose`` maps it into any bundle
with those observations. Its output is the action, a fraction of the capacity in [−P/C, P/C],
already within the bundle's [−1, 1].
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

try:
    import onnx
    import torch
    from torch import Tensor, nn
except ModuleNotFoundError as missing:  # run as a script in an install without the train extra
    if __name__ != "__main__":
        raise
    from trainer.extras import exit_missing

    exit_missing("python -m trainer.sdp_actor", missing)

from clients.sim.citylearn_data import OBSERVATION_NAMES, BatterySpec, load_building
from clients.sim.sdp import (
    HISTORY_FIELDS,
    TIE_TOLERANCE,
    SdpPolicy,
    fit,
    fit_on,
    history_pairs,
    observation_pairs,
)
from clients.sim.splits import parse_buildings
from trainer.external import write_metadata

INPUTS = ("hour", "non_shiftable_load", "solar_generation", "electrical_storage_soc")
"""The observations the actor reads, in its input order."""
OPSET = 17


def _buffer(array: np.ndarray) -> Tensor:
    return torch.as_tensor(np.asarray(array, dtype=np.float64))


class _PiecewiseLinear(nn.Module):
    """A curve through knots as a sum of hinges (`clients.sim.battery.PiecewiseLinear`, inside
    its knots)."""

    x0: Tensor
    y0: Tensor
    slope0: Tensor
    knees: Tensor
    bends: Tensor

    def __init__(self, knots: np.ndarray) -> None:
        super().__init__()
        xs, ys = knots[:, 0], knots[:, 1]
        slopes = np.diff(ys) / np.diff(xs)
        self.register_buffer("x0", _buffer(xs[:1]))
        self.register_buffer("y0", _buffer(ys[:1]))
        self.register_buffer("slope0", _buffer(slopes[:1]))
        self.register_buffer("knees", _buffer(xs[1:-1]))
        self.register_buffer("bends", _buffer(np.diff(slopes)))

    def forward(self, x: Tensor) -> Tensor:
        hinges = torch.relu(x.unsqueeze(-1) - self.knees) * self.bends
        return self.y0 + self.slope0 * (x - self.x0) + hinges.sum(dim=-1)


class SdpActor(nn.Module):
    """``[batch, 4]`` observations (`INPUTS`) → ``[batch, 1]`` actions of a fitted policy."""

    edges: Tensor
    following: Tensor
    hour_weight: Tensor
    value: Tensor
    grid: Tensor

    def __init__(self, policy: SdpPolicy) -> None:
        super().__init__()
        battery = policy.battery
        hours, bins, quantiles = policy.next_deficit_kwh.shape
        self.bins, self.points = bins, policy.value.shape[-1]
        self.capacity, self.power = battery.capacity_kwh, battery.power_kw
        self.root_initial = float(np.sqrt(battery.efficiency))
        self.step_kwh = battery.capacity_kwh / (self.points - 1)
        self.register_buffer("edges", _buffer(policy.deficit_edges_kwh))
        self.register_buffer("following", _buffer(policy.next_deficit_kwh.reshape(-1, quantiles)))
        self.register_buffer("hour_weight", _buffer(policy.hour_weight))
        self.register_buffer("value", _buffer(policy.value.reshape(hours * bins, -1)))
        self.register_buffer("grid", _buffer(policy.action_grid_kwh))
        self.efficiency_curve = _PiecewiseLinear(battery.efficiency_knots)
        self.power_curve = _PiecewiseLinear(battery.power_knots)

    def _bin(self, deficit: Tensor) -> Tensor:
        # np.digitize: the number of edges at or below the value.
        return (deficit.unsqueeze(-1) >= self.edges).sum(dim=-1)

    def _deliverable(self, stored: Tensor, request: Tensor) -> Tensor:
        limit = self.power * self.power_curve(stored / self.capacity)
        charge = torch.minimum(torch.minimum(limit, self.capacity - stored), request)
        floor = -torch.minimum(limit, stored * self.root_initial)
        return torch.where(request >= 0.0, charge, torch.maximum(floor, request))

    def forward(self, obs: Tensor) -> Tensor:
        x = obs.to(torch.float64)
        rounded = torch.round(x[:, 0])
        hour = (rounded - 24.0 * torch.floor(rounded / 24.0)).to(torch.int64)
        deficit_bin = self._bin(x[:, 1] - x[:, 2])
        stored = torch.clamp(x[:, 3], 0.0, 1.0).unsqueeze(1) * self.capacity  # [B, 1]
        following = self.following[hour * self.bins + deficit_bin]  # [B, M]
        grid = self.grid.unsqueeze(0).expand(x.shape[0], -1)
        requests = torch.cat([grid, torch.clamp(-following, -self.power, self.power)], dim=1)

        energy = self._deliverable(stored, requests)
        root = torch.sqrt(self.efficiency_curve(torch.abs(energy) / self.power))
        charged = torch.minimum(stored + energy * root, torch.full_like(energy, self.capacity))
        discharged = torch.clamp(stored + energy / root, min=0.0)
        after = torch.where(energy >= 0.0, charged, discharged)
        delta = after - stored
        balance = torch.where(delta >= 0.0, delta / root, delta * root)
        imported = torch.relu(following.unsqueeze(2) + balance.unsqueeze(1)).mean(dim=1)

        next_rows = ((hour + 1) % 24).unsqueeze(1) * self.bins + self._bin(following)  # [B, M]
        next_value = self.value[next_rows].mean(dim=1)  # [B, S]
        position = torch.clamp(after / self.step_kwh, 0.0, self.points - 1.0)
        low = torch.clamp(torch.floor(position), max=self.points - 2.0)
        frac = position - low
        low_index = low.to(torch.int64)
        below = torch.gather(next_value, 1, low_index)
        above = torch.gather(next_value, 1, low_index + 1)
        costs = self.hour_weight[hour].unsqueeze(1) * imported + below * (1.0 - frac) + above * frac

        best = costs.min(dim=1, keepdim=True).values
        tied = costs <= best + TIE_TOLERANCE * (1.0 + torch.abs(best))
        size = torch.where(tied, torch.abs(requests), torch.full_like(requests, float("inf")))
        chosen = torch.gather(requests, 1, torch.argmin(size, dim=1, keepdim=True))
        action = self._deliverable(stored, chosen) / self.capacity
        return action.to(torch.float32)


def export(policy: SdpPolicy, path: Path) -> None:
    """Write ``policy`` as an ONNX actor with its ``chorus.*`` declarations (module docstring)."""
    actor = SdpActor(policy).eval()
    probe = torch.zeros(2, len(INPUTS))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        actor,
        (probe,),
        str(path),
        input_names=["observation"],
        output_names=["action"],
        dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}},
        opset_version=OPSET,
        dynamo=False,
    )
    model = onnx.load(str(path))
    write_metadata(
        model, {"observation_names": list(INPUTS), "output": "action", "algorithm": "sdp"}
    )
    onnx.save(model, str(path))


def read_history(path: Path) -> np.ndarray:
    """A home's hourly record (module docstring) as ``[hours, 28]`` observations, NaN where the
    file records nothing (the columns ``fit`` does not read, and empty cells).

    Raises:
        ValueError: an unreadable file, a header without one of ``HISTORY_FIELDS``, or a cell
            that is not a number (named by line and column).
    """
    if not path.is_file():  # a FIFO would block the read, a directory fail with less to say
        raise ValueError(f"{path}: no regular file there")
    rows = []
    try:
        # utf-8-sig: spreadsheet programs start their CSV exports with a byte order mark.
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [name for name in HISTORY_FIELDS if name not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: the header lacks {', '.join(missing)}")
            for record in reader:
                rows.append(_history_row(record, path, reader.line_num))
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except csv.Error as exc:  # a field past csv.field_size_limit(), a NUL byte...
        raise ValueError(f"{path}, line {reader.line_num + 1}: not CSV: {exc}") from None
    if not rows:
        raise ValueError(f"{path}: no rows after the header")
    return np.stack(rows)


def _history_row(record: dict[str, str | None], path: Path, line: int) -> np.ndarray:
    """One CSV record as an observation row: NaN where it records nothing."""
    row = np.full(len(OBSERVATION_NAMES), np.nan)
    for name in HISTORY_FIELDS:
        text = (record[name] or "").strip()
        try:
            value = float(text) if text else np.nan
        except ValueError:
            raise ValueError(
                f"{path}, line {line}: {name} is {text[:40]!r}, not a number"
            ) from None
        row[OBSERVATION_NAMES.index(name)] = value
    return row


def fit_history(
    paths: list[Path], spec: BatterySpec, buildings: Sequence[int] = ()
) -> tuple[SdpPolicy, int, int]:
    """`clients.sim.sdp.fit` on the pairs of every history file and of ``buildings``' train
    split: (policy, the files' pairs, pairs dropped at their gaps)."""
    now, following, dropped = [], [], 0
    for path in paths:
        pairs = history_pairs(read_history(path))
        now.append(pairs[0])
        following.append(pairs[1])
        dropped += pairs[2]
    own = sum(len(part) for part in now)
    if buildings:
        theirs = observation_pairs(list(buildings), "train")
        now.append(theirs[0])
        following.append(theirs[1])
    return fit(np.concatenate(now), np.concatenate(following), spec), own, dropped


def main(argv: list[str] | None = None) -> int:
    """``python -m trainer.sdp_actor --out FILE [--fit-buildings 1-5 | --history CSV ...]
    [--capacity-kwh C] [--power-kw P]``: fit the policy and write it as an actor (exit 2 for
    bad arguments or a history it cannot fit on)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--out", type=Path, required=True, help="the ONNX file to write")
    parser.add_argument(
        "--fit-buildings",
        default=None,
        help="buildings whose train split it is fitted on, e.g. 1-5 or 6,7 (default: 1-5)",
    )
    parser.add_argument(
        "--history",
        type=Path,
        action="append",
        default=None,
        help="fit on a home's own hourly CSV (repeatable; with --fit-buildings, pooled with "
        "their train split; see the module docstring)",
    )
    parser.add_argument(
        "--capacity-kwh", type=float, default=None, help="plan for this capacity (default: 6.4)"
    )
    parser.add_argument(
        "--power-kw", type=float, default=None, help="plan for this power limit (default: 5)"
    )
    args = parser.parse_args(argv)
    if args.out.is_dir():  # refused before the fit's seconds, not after
        parser.error(f"--out: {args.out} is a directory; name the .onnx file to write")
    try:
        buildings = parse_buildings(args.fit_buildings or "1-5")
        for name in ("capacity_kwh", "power_kw"):
            value = getattr(args, name)
            if value is not None and not 0.0 < value < float("inf"):
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    except ValueError as exc:
        parser.error(str(exc))
    spec = load_building(buildings[0]).battery
    spec = replace(
        spec,
        capacity_kwh=args.capacity_kwh or spec.capacity_kwh,
        nominal_power_kw=args.power_kw or spec.nominal_power_kw,
    )
    if args.history:
        try:
            pooled = buildings if args.fit_buildings is not None else ()
            policy, pairs, dropped = fit_history(args.history, spec, pooled)
        except ValueError as exc:
            parser.error(f"--history: {exc}")
        beside = f", with buildings {list(pooled)}' train split" if pooled else ""
        print(
            f"fitted on {pairs} hour pairs of the history ({dropped} dropped at gaps){beside}",
            file=sys.stderr,
        )
    else:
        policy = fit_on(buildings, "train", spec=spec)
    try:
        export(policy, args.out)
    except OSError as exc:  # a directory, a missing or read-only parent
        parser.error(f"--out: cannot write {args.out}: {exc.strerror or exc}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
