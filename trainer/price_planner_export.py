"""Give a bundle a price planner: ``python -m trainer.price_planner_export SOURCE OUT ...``.

Copies the bundle at SOURCE to OUT with a ``price_planner.npz`` (the stationary DP's fitted chain,
`clients.sim.sdp`, or a given one, and the planner's knobs) and its ``price_planner`` spec in the
manifest (docs/design.md §2): every action is then blended with a plan made from the prices and
the battery each request carries. SOURCE is left as it is.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path

from bundles.manifest import (
    MANIFEST_FILE,
    PRICE_PLANNER_FILE,
    PRICE_PLANNER_INPUTS,
    BatteryProfile,
    BundleError,
    Manifest,
    PricePlannerSpec,
    open_price_planner,
    read_files,
    read_manifest,
)
from bundles.planning import DeficitChain, PlannerFile

DEFAULT_BATTERY = BatteryProfile(capacity_kwh=6.4, charge_kw=5.0)
"""The CityLearn 2022 battery's size, flat 0.9 round trip: the default a request may replace."""


def add_price_planner(
    source: Path,
    out: Path,
    planner: PlannerFile,
    blend: float,
    battery: BatteryProfile = DEFAULT_BATTERY,
    *,
    version: str | None = None,
    label: str = "",
    price_observation: bool = True,
) -> Manifest:
    """Write SOURCE's bundle to ``out`` (a new directory, its name the bundle's) with a price
    planner; the observation names of `PRICE_PLANNER_INPUTS` are read as themselves and, with
    ``price_observation``, ``electricity_pricing`` (if the bundle has it) gives the prices of a
    request without context. Without it the bundle reads nothing but those four observations (a
    home bundle: every home sends its prices as ``context``; one without plans self-consumption).

    Raises:
        BundleError: SOURCE is not a valid bundle, already has a planner, lacks an observation
            the planner reads, or the planner refuses the chain.
    """
    manifest = read_manifest(source)
    contents = read_files(source, manifest)
    if manifest.planner is not None or manifest.price_planner is not None:
        raise BundleError(f"{source} already has a planner; a bundle carries one")
    names = manifest.observation.names
    data = planner.to_bytes()
    spec = PricePlannerSpec(
        blend=blend,
        inputs={name: name for name in PRICE_PLANNER_INPUTS},
        price_observation=(
            "electricity_pricing" if price_observation and "electricity_pricing" in names else None
        ),
        battery=battery,
        source=label,
    )
    fields = manifest.model_dump(mode="json")
    fields.update(
        name=out.name,
        version=version or manifest.version,
        files={**manifest.files, PRICE_PLANNER_FILE: hashlib.sha256(data).hexdigest()},
        price_planner=spec.model_dump(mode="json"),
    )
    try:
        written = Manifest.model_validate(fields)
    except ValueError as exc:
        raise BundleError(f"the bundle with a price planner is invalid: {exc}") from exc
    open_price_planner(written, data)  # refuses a chain or knobs the planner cannot plan with
    out.mkdir(parents=True, exist_ok=False)
    for name, body in contents.items():
        (out / name).write_bytes(body)
    (out / PRICE_PLANNER_FILE).write_bytes(data)
    (out / MANIFEST_FILE).write_bytes(written.model_dump_json(indent=2).encode() + b"\n")
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m trainer.price_planner_export")
    parser.add_argument("source", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--fit-buildings", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--blend", type=float, default=1.0)
    parser.add_argument("--capacity-kwh", type=float, default=DEFAULT_BATTERY.capacity_kwh)
    parser.add_argument("--charge-kw", type=float, default=DEFAULT_BATTERY.charge_kw)
    parser.add_argument(
        "--no-price-observation",
        action="store_true",
        help="read no electricity_pricing observation: the bundle needs only hour, load, PV "
        "and SoC, and plans with each request's context (a home bundle)",
    )
    parser.add_argument("--version", default=None, help="the written bundle's version")
    args = parser.parse_args(argv)
    try:
        battery = BatteryProfile(capacity_kwh=args.capacity_kwh, charge_kw=args.charge_kw)
        if args.out.exists():
            raise FileExistsError(f"{args.out} exists; give a new directory")
        if read_manifest(args.source).price_planner or read_manifest(args.source).planner:
            raise BundleError(f"{args.source} already has a planner; a bundle carries one")
        from clients.sim.sdp import fit_on  # seconds of fitting, once the arguments are good

        policy = fit_on(args.fit_buildings, "train")
        add_price_planner(
            args.source,
            args.out,
            PlannerFile(DeficitChain.from_policy(policy)),
            args.blend,
            battery,
            version=args.version,
            label=f"clients.sim.sdp.fit_on({args.fit_buildings}, 'train')",
            price_observation=not args.no_price_observation,
        )
    except (BundleError, ValueError, FileExistsError) as exc:
        print(f"price_planner_export: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
