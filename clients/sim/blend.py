"""The rules a client may blend into the server's actions (`clients.controller`'s rule blend).

``rbc_chorus`` is our hand rule (`clients.sim.baselines`); ``sdp`` the stochastic dynamic program
(`clients.sim.sdp`) fitted on fold 1's sources' train split.
"""

from __future__ import annotations

from clients.sim.baselines import CAPACITY_KWH, BatchPolicy, for_capacity, rbc_chorus
from clients.sim.sdp import default_policy

BLEND_RULES = ("rbc_chorus", "sdp")
"""The names `blend_rule` knows."""


def blend_rule(
    name: str, capacity_kwh: float = CAPACITY_KWH, power_kw: float | None = None
) -> BatchPolicy:
    """The `BLEND_RULES` rule called ``name``, its actions fractions of ``capacity_kwh``.

    The hand rule sizes its action in kWh for the 2022 battery (`CAPACITY_KWH`), so for another
    capacity its actions are rescaled to the same kWh. The DP plans for the battery itself, so
    it is fitted for ``capacity_kwh`` and ``power_kw`` (default: the 2022 battery's 5 kW) on
    first use (seconds, once per process and battery: `clients.sim.sdp.default_policy`).

    Raises:
        ValueError: for a name not in `BLEND_RULES`.
    """
    if name == "rbc_chorus":
        return for_capacity(rbc_chorus, capacity_kwh)
    if name == "sdp":
        if capacity_kwh == CAPACITY_KWH and power_kw is None:
            return default_policy()
        return default_policy(capacity_kwh, power_kw)
    raise ValueError(f"unknown blend rule {name!r}; known: {', '.join(BLEND_RULES)}")
