"""Chorus's trainers (SAC + DvD, TD3, DDPG, PPO, gating, seed 001's action ensembles), the export
of trained members into bundles, `chorus compose`, and the zero-shot protocol
(`trainer.zeroshot`)."""
