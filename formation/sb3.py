"""stable-baselines3's ``VecEnv`` over the batched simulator: SB3 trains on every env of one batch at once.

SB3's usual setup (``DummyVecEnv`` or ``SubprocVecEnv`` of a few copies of ``formation/Forest-v0``) steps one
simulator per env; this steps them together, which is where the speed is (``benchmarks/peer_sb3.py --sb3-vec
batched``). It is :class:`formation.gym_env.ForestVectorEnv` with same-step resets, SB3's convention: a step in
which an episode ends returns the next episode's first observation, ``done`` set, and in that env's info the
ended episode's last observation (``terminal_observation``) and ``TimeLimit.truncated`` for a time-out, which SB3
uses to bootstrap the value there. Needs ``stable-baselines3`` (in the ``dev`` and ``bench`` extras).

    from stable_baselines3 import PPO
    from formation.sb3 import ForestSB3VecEnv

    env = ForestSB3VecEnv(1024, compile="auto")       # the arguments of ForestVectorEnv
    PPO("MlpPolicy", env, n_steps=24, batch_size=6144).learn(1_000_000)
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from formation.gym_env import ForestVectorEnv


class ForestSB3VecEnv(VecEnv):
    """``num_envs`` forests for SB3, one UAV learning in each (the rest flown by ``teammates``); the keyword
    arguments are :class:`ForestVectorEnv`'s. Infos: per env a dict with the learner's reward ``terms``, its
    ``cause``, ``success`` and ``episode_index``, plus ``terminal_observation`` and ``TimeLimit.truncated`` where
    an episode ended."""

    def __init__(self, num_envs: int = 1, seed: int = 0, **kwargs):
        if "autoreset_mode" in kwargs:
            raise ValueError("ForestSB3VecEnv resets in the same step (SB3's convention): leave out autoreset_mode")
        self.env = ForestVectorEnv(num_envs, autoreset_mode="same_step", **kwargs)
        super().__init__(num_envs, self.env.single_observation_space, self.env.single_action_space)
        self._seed, self._actions = seed, None

    def seed(self, seed: int | None = None):
        """The episode stream of the next :meth:`reset` (SB3 seeds a VecEnv before its first reset)."""
        if seed is not None:
            self._seed = int(seed)
        return [self._seed] * self.num_envs

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self._seed)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, infos = self.env.step(self._actions)
        done = terminated | truncated
        keys = ("terms", "cause", "success", "episode_index")
        out = [{k: infos[k][e] for k in keys} for e in range(self.num_envs)]
        for e in np.flatnonzero(done).tolist():
            out[e]["terminal_observation"] = infos["final_obs"][e]
            out[e]["TimeLimit.truncated"] = bool(truncated[e] and not terminated[e])
        return obs, reward.astype(np.float32), done, out

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self.env, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))
