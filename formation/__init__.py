"""Multi-UAV formation flight through a forest: a batched torch simulator, baselines and metrics.

Importing the package registers the Gymnasium id ``formation/Forest-v0`` (:class:`formation.gym_env.ForestEnv`;
``gymnasium.make_vec`` gives :class:`formation.gym_env.ForestVectorEnv`, the envs stepped as one batch).
"""

import gymnasium

from formation.config import Config, EnvConfig, RewardConfig

__all__ = ["Config", "EnvConfig", "RewardConfig"]

if "formation/Forest-v0" not in gymnasium.registry:
    gymnasium.register(id="formation/Forest-v0", entry_point="formation.gym_env:ForestEnv",
                       vector_entry_point="formation.gym_env:ForestVectorEnv")
