"""The rules a client may blend into the server's actions (`clients.controller`'s rule blend).

``rbc_chorus`` is our hand rule (`clients.sim.baselines`); ``sdp`` the stochastic dynamic program
(`clients.sim.sdp`) fitted on fold 1's sources' train split.
"""

from __future__ import annotations

from clients.sim.baselines import BatchPolicy, rbc_chorus
from clients.sim.sdp import default_policy

BLEND_RULES = ("rbc_chorus", "sdp")
"""The names `blend_rule` knows."""


def blend_rule(name: str) -> BatchPolicy:
    """The `BLEND_RULES` rule called ``name``; "sdp" is fitted on first use (seconds, once per
    process: `clients.sim.sdp.default_policy`).

    Raises:
        ValueError: for a name not in `BLEND_RULES`.
    """
    if name == "rbc_chorus":
        return rbc_chorus
    if name == "sdp":
        return default_policy()
    raise ValueError(f"unknown blend rule {name!r}; known: {', '.join(BLEND_RULES)}")
