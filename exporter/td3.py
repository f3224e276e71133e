"""TD3 ensembles (Fujimoto et al. 2018): DDPG plus clipped double Q, target smoothing, delay.

The DDPG core of ``exporter.deterministic`` with ``TD3Config``'s three switches on: two critics
per member whose smaller target is bootstrapped, Gaussian noise (0.2·c_a, clipped to ±0.5·c_a) on
the target action, and one actor and target update per two critic updates. Everything else —
seed 001's 400/300 networks, learning rates 1e-4 / 1e-3, τ = 0.01, Ornstein–Uhlenbeck exploration
(TD3's paper uses Gaussian exploration; the issue asks for seed 001's OU), 1000 observation hours,
10^6 transitions — is ``DDPGConfig``'s (``exporter.config``).

Members export deterministic (``log_std_head=None``): a = action_bias + action_scale·tanh(mean).

    result = train(TD3Config(members=4, fold=1), checkpoint_dir=Path("runs/td3"))
    export(result, Path("models/td3"), name="td3", version="1")
"""

from __future__ import annotations

from exporter.config import TD3Config
from exporter.deterministic import export, train

__all__ = ["TD3Config", "export", "train"]
