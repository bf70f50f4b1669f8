"""point-nav in NumPy, the comparison baseline for `cargo bench -p psqd-actors`.

The same dynamics and rewards (all five subtasks) as actors/src/env/point_nav.rs, written the way a
Gym-style NumPy environment is: one environment, one `step` call per transition. A batched
variant (many environments per call) is measured too, for context.

Prints one JSON object per variant on stdout.
"""

import argparse
import json
import time

import numpy as np

RECT_LO = np.array([[-5.0, 3.0], [-5.0, -5.0], [3.0, -5.0]], dtype=np.float32)
RECT_HI = np.array([[5.0, 5.0], [-3.0, 3.0], [5.0, 3.0]], dtype=np.float32)
HORIZON = 101


class PointNav:
    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(2, dtype=np.float32)
        self.t = 0

    def distance(self, p):
        # Per-rectangle distance of a point to an axis-aligned box (0 inside).
        gap = np.maximum(np.maximum(RECT_LO - p, p - RECT_HI), 0.0)
        return float(np.sqrt((gap * gap).sum(axis=1)).min())

    def reset(self):
        while True:
            s = np.clip(self.rng.normal(0.0, 3.0, 2), -10, 10).astype(np.float32)
            if self.distance(s) > 0.0:
                self.state, self.t = s, 0
                return self.state

    def step(self, action):
        a = np.asarray(action, dtype=np.float32)
        n = np.linalg.norm(a)
        if n > 1.0:
            a = a / n
        self.state = np.clip(self.state + a, -10.0, 10.0)
        d = self.distance(self.state)
        inside = d <= 0.0
        obstacle = -np.exp(-0.5 * d * d) - (10.0 if inside else 0.0)
        top = -1.0 if self.state[1] < 7.0 else 0.0
        side = -1.0 if self.state[0] < 7.0 else 0.0
        left = -1.0 if self.state[0] > -7.0 else 0.0
        rewards = np.array([obstacle, top, side, left, obstacle + top + side], dtype=np.float32)
        terminals = np.array([inside, False, False, False, inside])
        self.t += 1
        return self.state, rewards, terminals, self.t >= HORIZON


def batched_step(state, actions):
    n = np.linalg.norm(actions, axis=1, keepdims=True)
    actions = np.where(n > 1.0, actions / np.maximum(n, 1e-12), actions)
    state = np.clip(state + actions, -10.0, 10.0)
    gap = np.maximum(np.maximum(RECT_LO[None] - state[:, None], state[:, None] - RECT_HI[None]), 0.0)
    d = np.sqrt((gap * gap).sum(axis=2)).min(axis=1)
    inside = d <= 0.0
    obstacle = -np.exp(-0.5 * d * d) - 10.0 * inside
    top = -(state[:, 1] < 7.0).astype(np.float32)
    side = -(state[:, 0] < 7.0).astype(np.float32)
    left = -(state[:, 0] > -7.0).astype(np.float32)
    rewards = np.stack([obstacle, top, side, left, obstacle + top + side], axis=1).astype(np.float32)
    return state, rewards, inside


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--batch", type=int, default=1024)
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1.5, 1.5, (4096, 2)).astype(np.float32)

    env = PointNav(0)
    env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        for i in range(1000):
            _, _, term, trunc = env.step(actions[i])
            if trunc:
                env.reset()
        steps += 1000
    elapsed = time.perf_counter() - start
    print(json.dumps({"bench": "point-nav/numpy-single", "steps": steps, "seconds": elapsed,
                      "steps_per_s": steps / elapsed, "numpy": np.__version__}))

    state = rng.normal(0, 3, (args.batch, 2)).astype(np.float32)
    steps, start = 0, time.perf_counter()
    k = 0
    while time.perf_counter() - start < args.seconds:
        act = np.resize(actions[k % 4], (args.batch, 2))
        state, _, _ = batched_step(state, act)
        steps += args.batch
        k += 1
    elapsed = time.perf_counter() - start
    print(json.dumps({"bench": f"point-nav/numpy-batched-{args.batch}", "steps": steps,
                      "seconds": elapsed, "steps_per_s": steps / elapsed, "numpy": np.__version__}))


if __name__ == "__main__":
    main()
