"""DDPG ensembles (Lillicrap et al. 2016) with seed 001's settings, on the SAC trainer's task.

N independent deterministic members; a single critic per member, target actor and critic, and
Ornstein–Uhlenbeck exploration after 1000 random observation hours. The algorithm lives in
``exporter.deterministic`` (shared with TD3); the hyperparameters and where they depart from seed
001's Table 1 for CityLearn are documented on ``exporter.config.DDPGConfig``.

Members export deterministic (``log_std_head=None``): a = action_bias + action_scale·tanh(mean).

    result = train(DDPGConfig(members=4, fold=1), checkpoint_dir=Path("runs/ddpg"))
    export(result, Path("models/ddpg"), name="ddpg", version="1")
"""

from __future__ import annotations

from exporter.config import DDPGConfig
from exporter.deterministic import export, train

__all__ = ["DDPGConfig", "export", "train"]
