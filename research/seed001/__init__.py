"""Seed 001's studies: Pendulum-v1 (`study`) and CityLearn (`citylearn_study`)."""
