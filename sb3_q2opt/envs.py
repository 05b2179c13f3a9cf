"""Small Gymnasium tasks that ship with sb3_q2opt, for tests, examples and the distributed roles
(which build envs from a registered id in other processes), as SB3 ships
``stable_baselines3.common.envs``.

``sb3_q2opt/Reach-v0`` is :class:`ReachEnv` (registered when sb3_q2opt is imported).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["REACH_ID", "ReachEnv"]

#: the registered id of :class:`ReachEnv` (its keyword arguments go to ``gym.make``)
REACH_ID = "sb3_q2opt/Reach-v0"


class ReachEnv(gym.Env):
    """One- or few-step task: move to the target shown in the observation and press terminate.

    Action ``[x, y, terminate]`` (``binary_action_dims == (2,)``); reward 1 at the end if the
    last ``(x, y)`` is within ``tol`` (max-norm) of the target, else 0; ``info["is_success"]``.

    :param max_steps: steps before the episode ends
    :param tol: success radius
    :param image: 0: a vector observation; N: an N×N RGB image showing the target
    :param dict_obs: with ``image``: ``{"image", "state"}``
    :param crash_every: fault injection: every this many steps (counted per instance) ``step``
        raises ``RuntimeError`` (0: never)
    """

    def __init__(
        self,
        max_steps: int = 1,
        tol: float = 0.4,
        image: int = 0,
        dict_obs: bool = False,
        crash_every: int = 0,
    ):
        self.max_steps, self.tol, self.image, self.dict_obs = max_steps, tol, image, dict_obs
        self.crash_every, self.steps_taken = int(crash_every), 0
        vec = spaces.Box(-1, 1, (3,), np.float32)
        if image:
            img = spaces.Box(0, 255, (image, image, 3), np.uint8)
            self.observation_space = spaces.Dict(image=img, state=vec) if dict_obs else img
        else:
            self.observation_space = vec
        self.action_space = spaces.Box(-1, 1, (3,), np.float32)
        self.binary_action_dims = (2,)

    def _obs(self):
        vec = np.r_[self.target, self.t / self.max_steps].astype(np.float32)
        if not self.image:
            return vec
        img = np.zeros((self.image, self.image, 3), np.uint8)
        cx, cy = ((self.target + 1) / 2 * (self.image - 1)).astype(int)
        img[cy, cx] = 255
        return {"image": img, "state": vec} if self.dict_obs else img

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.target = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.steps_taken += 1
        if self.crash_every and self.steps_taken % self.crash_every == 0:
            raise RuntimeError(f"ReachEnv: injected crash at step {self.steps_taken}")
        self.t += 1
        done = bool(action[2] > 0) or self.t >= self.max_steps
        success = done and float(np.abs(action[:2] - self.target).max()) < self.tol
        info = {"is_success": success} if done else {}
        return self._obs(), float(success), done, False, info


if REACH_ID not in gym.registry:
    gym.register(REACH_ID, entry_point="sb3_q2opt.envs:ReachEnv")
