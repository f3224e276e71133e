"""The CityLearn 2022 battery simulator: data, physics, environments, costs, splits and rules.

=================  =====================================================================
module             what it holds
=================  =====================================================================
`citylearn_data`   the vendored data set (`data/`) as typed, validated arrays per building
`battery`          CityLearn 2.1.2 battery physics as pure vectorised numpy
`vec_env`          `VecBatteryEnv`: many (building, copy) environments stepped at once
`rollout`          `run_policy` (closed loop, the one loop everyone uses) and `rollout` (open loop)
`env`              `BatteryEnv`, the Gymnasium form (needs the `train` extra)
`costs`            hourly costs, the normalised score and the paper's reward
`splits`           the train/test splits, the folds 1–3 and building lists
`baselines`        rule-based controllers (`noop`, `rbc_tou`, `rbc_chorus`)
`oracle`           the hindsight-optimal schedule (an LP), a lower bound for every controller
`cli`              `chorus simulate`
=================  =====================================================================

Importing this package imports nothing: numpy and gymnasium load only with the modules that
need them.
"""
