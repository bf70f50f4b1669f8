"""Small Gymnasium envs for the server's tests, registered on import (`psqd-test/…`).

`psqd-test/Mirror-v0` observes what it was sent: its observation is `(action[0], action[1], t)`
after a step and `(start, 0, 0)` after a reset, `start` drawn from the seed. Its action space is
the box [0, 10] × [-2, 2] (or unbounded); its reward is `t`; its info holds `cost` (`t / 2`) and
`flag` (1.0 on odd steps); it terminates when `action[0] ≥ 9.9` and Gymnasium truncates it after
5 steps. Options: `drop_cost_after` (info has no `cost` from that step on), `matrix_obs`
(observations of shape (1, 3)), `unbounded` (action bounds ±inf).
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

MIRROR_ID = "psqd-test/Mirror-v0"
HORIZON = 5


class MirrorEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, drop_cost_after=None, matrix_obs=False, unbounded=False, render_mode=None):
        shape = (1, 3) if matrix_obs else (3,)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
        if unbounded:
            self.action_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        else:
            self.action_space = spaces.Box(np.array([0.0, -2.0], np.float32), np.array([10.0, 2.0], np.float32), dtype=np.float32)
        self.drop_cost_after = drop_cost_after
        self.shape = shape
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        start = self.np_random.uniform(-1.0, 1.0)
        return np.array([start, 0.0, 0.0], np.float32).reshape(self.shape), {}

    def step(self, action):
        self.t += 1
        a = np.asarray(action, dtype=np.float32)
        obs = np.array([a[0], a[1], self.t], np.float32).reshape(self.shape)
        info = {"flag": float(self.t % 2)}
        if self.drop_cost_after is None or self.t < self.drop_cost_after:
            info["cost"] = self.t / 2
        return obs, float(self.t), bool(a[0] >= 9.9), False, info


if MIRROR_ID not in gym.registry:
    gym.register(MIRROR_ID, entry_point=MirrorEnv, max_episode_steps=HORIZON)
