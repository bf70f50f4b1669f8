"""`psqd/Null-v0`: an environment that does nothing, for measuring what serving costs.

Observations are 2-D and always zero, actions 2-D in [-1, 1] and ignored, the reward is always 0
and episodes never terminate; Gymnasium's TimeLimit truncates them after 100 steps.
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

HORIZON = 100


class NullEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, render_mode=None):
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        # Fresh objects every step, as Gymnasium asks: returns are often kept.
        return np.zeros(2, dtype=np.float32), 0.0, False, False, {}
