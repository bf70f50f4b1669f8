"""`psqd/PointNav-v0`: psqd's built-in point-nav task as a Gymnasium environment.

A port of `actors/src/env/point_nav.rs` (and the constants of `run/src/envs.rs`), in float32 as
there. The agent is a point in `[-10, 10]²` that moves by its action, norm-clipped to 1; an
inverted U of three rectangles stands around the origin, and entering it (boundary included) is
a violation. Rewards are computed on the post-step state, with `d` the distance to the nearest
rectangle (0 inside):

- `obstacle`: `-exp(-d²/2) - 10·[d ≤ 0]`, terminal when `d ≤ 0`;
- `top_reach`: `-1` while `y < 7`, else 0; never terminal;
- `side_reach`: `-1` while `x < 7`, else 0; never terminal;
- `left_reach`: `-1` while `x > -7`, else 0; never terminal;
- `summed`: the sum of the first three, terminal with `obstacle`.

Episodes are truncated after 101 steps. Gymnasium's scalar reward is `summed` and `terminated`
is its terminal; the whole vector is `info["psqd_rewards"]`, the terminals of all five are
`info["psqd_terminals"]`, and `info["violation"]` is 1.0 inside the obstacle, else 0.0 — the
psqd hook that `psqd_env.server` serves (see there).

The arithmetic is float32's, on Python floats rounded after every operation (faster than NumPy
scalars for one 2-D point); observations, the reward vector and the terminals are NumPy arrays.

Resets: the task's start distribution `N(0, 3²·I)` clamped to the box, redrawn inside the
obstacle; `reset(options={"uniform": True})` draws uniformly over the free box (exploring
starts); `reset(options={"state": (x, y)})` starts there, and raises `ValueError` outside the
box or inside the obstacle. The starts are drawn from Gymnasium's seeded generator, so a seed
gives the same start every time, though not the start psqd's Rust env draws for that seed.
"""

import math
import struct

import gymnasium as gym
import numpy as np
from gymnasium import spaces

NAME = "point-nav"
HORIZON = 101
SUBTASKS = ("obstacle", "top_reach", "side_reach", "left_reach", "summed")
FIXED_STARTS = np.array(
    [
        [-8.0, -9.0],
        [-4.0, -9.0],
        [0.0, -9.0],
        [4.0, -9.0],
        [8.0, -9.0],
        [-7.5, 0.0],
        [-2.0, 0.0],
        [0.0, 0.0],
        [2.0, 0.0],
        [7.5, 0.0],
    ],
    dtype=np.float32,
)
BOUND = 10.0
START_STD = 3.0
REACH = 7.0
# [x_min, x_max, y_min, y_max] of the bar and the two columns.
RECTANGLES = (
    (-5.0, 5.0, 3.0, 5.0),
    (-5.0, -3.0, -5.0, 3.0),
    (3.0, 5.0, -5.0, 3.0),
)

# The dynamics run in float32 as in Rust, one instance at a time: NumPy scalars cost a microsecond
# an operation, so the arithmetic is done on Python floats and rounded to float32 where Rust's
# float32 arithmetic rounds (a single +, -, ×, ÷ or √ of float32 values rounded so is exactly
# float32's result).
_F32 = struct.Struct("f")


def f32(v):
    """`v` rounded to the nearest float32, as a Python float."""
    return _F32.unpack(_F32.pack(v))[0]


def distance(x, y):
    """Distance from `(x, y)` to the nearest rectangle, rounded to float32; 0 inside or on the
    boundary. The gaps of float32 coordinates are exact in float64, so this is the distance to
    float64 precision rounded to float32 (Rust's parry may be an ulp off it)."""
    best = math.inf
    for x0, x1, y0, y1 in RECTANGLES:
        gx = max(x0 - x, x - x1, 0.0)
        gy = max(y0 - y, y - y1, 0.0)
        d = gx * gx + gy * gy
        if d < best:
            best = d
    return f32(math.sqrt(best))


def contains(x, y):
    """Whether `(x, y)` is inside the obstacle (boundary included)."""
    return distance(x, y) <= 0.0


def obstacle_reward(d):
    """The `obstacle` reward at a post-step distance `d`, in float32."""
    r = -f32(math.exp(f32(f32(-0.5 * d) * d)))
    return f32(r - 10.0) if d <= 0.0 else r


class PointNavEnv(gym.Env):
    """The point-nav task (module docstring). Observations are the position `(x, y)`."""

    metadata = {"render_modes": []}

    # The psqd hook (psqd_env.server): named reward components and their terminals in `info`,
    # a violation signal, starts from a given state, uniform starts and the evaluation's fixed
    # starts.
    psqd_reward_names = SUBTASKS
    psqd_signals = ("violation",)
    psqd_state_dim = 2
    psqd_uniform_reset = True
    psqd_fixed_starts = FIXED_STARTS

    def __init__(self, render_mode=None):
        self.observation_space = spaces.Box(-BOUND, BOUND, shape=(2,), dtype=np.float32)
        # Actions longer than 1 are scaled to unit norm, so the square [-1, 1]² covers them all.
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.render_mode = render_mode
        self._x = 0.0
        self._y = 0.0
        self._t = HORIZON

    @property
    def t(self):
        """Steps taken in this episode."""
        return self._t

    @property
    def position(self):
        """The point's position `(x, y)`."""
        return self._x, self._y

    def _start(self, x, y):
        self._x, self._y, self._t = x, y, 0
        return np.array((x, y), dtype=np.float32), {}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("state") is not None:
            return self._start(*check_start(options["state"]))
        rng = self.np_random
        uniform = bool(options.get("uniform"))
        while True:
            if uniform:
                x, y = f32(rng.uniform(-BOUND, BOUND)), f32(rng.uniform(-BOUND, BOUND))
            else:
                x = min(max(f32(START_STD * f32(rng.standard_normal())), -BOUND), BOUND)
                y = min(max(f32(START_STD * f32(rng.standard_normal())), -BOUND), BOUND)
            if not contains(x, y):
                return self._start(x, y)

    def step(self, action):
        if self._t >= HORIZON:
            raise gym.error.ResetNeeded(f"the episode is over after {HORIZON} steps; call reset")
        a = np.asarray(action, dtype=np.float32).reshape(-1).tolist()
        if len(a) != 2:
            raise ValueError(f"point-nav takes an action of 2 values, not {len(a)}")
        ax, ay = a
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"point-nav takes finite actions, not {a}")
        norm = f32(math.hypot(ax, ay))
        if norm > 1.0:
            ax, ay = f32(ax / norm), f32(ay / norm)
        x = min(max(f32(self._x + ax), -BOUND), BOUND)
        y = min(max(f32(self._y + ay), -BOUND), BOUND)
        d = distance(x, y)
        inside = d <= 0.0
        obstacle = obstacle_reward(d)
        top = -1.0 if y < REACH else 0.0
        side = -1.0 if x < REACH else 0.0
        left = -1.0 if x > -REACH else 0.0
        summed = f32(f32(obstacle + top) + side)
        self._x, self._y = x, y
        self._t += 1
        info = {
            "psqd_rewards": np.array((obstacle, top, side, left, summed), dtype=np.float32),
            "psqd_terminals": np.array((inside, False, False, False, inside)),
            "violation": 1.0 if inside else 0.0,
        }
        return np.array((x, y), dtype=np.float32), summed, inside, self._t >= HORIZON, info


def check_start(state):
    """A start state as float32 `(x, y)`, or `ValueError` with the reason it is not one."""
    s = np.asarray(state, dtype=np.float32).reshape(-1).tolist()
    if len(s) != 2:
        raise ValueError(f"a point-nav start has 2 values, not {len(s)}")
    x, y = s
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"start {s} is not finite")
    if abs(x) > BOUND or abs(y) > BOUND:
        raise ValueError(f"start {s} is outside the box [-10, 10]^2")
    if contains(x, y):
        raise ValueError(f"start {s} is inside the obstacle")
    return x, y
