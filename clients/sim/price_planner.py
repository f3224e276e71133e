"""The price- and battery-aware planner, for the simulator's users (issue #29.3).

The planner is part of the bundle contract since the service serves it: its code lives in
`bundles.planning` (the module docstring there describes it). This module names it where the
simulator's code and benchmarks look for it; the objects are the same.
"""

from __future__ import annotations

from bundles.planning import (
    HORIZON_HOURS,
    REQUEST_SAMPLES,
    STORED_POINTS,
    TERMINAL_QUANTILE,
    DeficitChain,
    PlannerTables,
    PricePlanner,
    build_tables,
    flat_battery,
)

__all__ = [
    "HORIZON_HOURS",
    "REQUEST_SAMPLES",
    "STORED_POINTS",
    "TERMINAL_QUANTILE",
    "DeficitChain",
    "PlannerTables",
    "PricePlanner",
    "build_tables",
    "flat_battery",
]
