"""The point-nav port against values derived by hand from the task's definition (the Rust env's
`actors/src/env/point_nav.rs`), and the null env."""

import math
import unittest

import gymnasium as gym
import numpy as np

import psqd_env
from psqd_env import null_env, point_nav
from psqd_env.point_nav import FIXED_STARTS, HORIZON, PointNavEnv


def step_from(x, y, action):
    """Steps a fresh env from `(x, y)` by `action`; returns `(obs, rewards, terminals, info,
    terminated, truncated)`."""
    env = PointNavEnv()
    env.reset(seed=0, options={"state": (x, y)})
    obs, reward, terminated, truncated, info = env.step(np.asarray(action, np.float32))
    return obs, info["psqd_rewards"], info["psqd_terminals"], info, reward, terminated, truncated


class Step(unittest.TestCase):
    def test_a_step_from_the_bottom_middle(self):
        # From (0, −9) by (0, 1) to (0, −8). The nearest rectangles are the columns, whose bottom
        # corners (−3, −5) and (3, −5) are 3 across and 3 up: d = √18, d²/2 = 9.
        obs, r, term, info, reward, terminated, truncated = step_from(0.0, -9.0, (0.0, 1.0))
        np.testing.assert_array_equal(obs, np.array([0.0, -8.0], np.float32))
        self.assertAlmostEqual(float(r[0]), -math.exp(-9.0), delta=1e-9)
        # Below y = 7, left of x = 7, right of x = −7: the three reach rewards are −1.
        np.testing.assert_array_equal(r[1:4], [-1.0, -1.0, -1.0])
        self.assertAlmostEqual(float(r[4]), -math.exp(-9.0) - 2.0, places=6)
        np.testing.assert_array_equal(term, [False] * 5)
        self.assertEqual((reward, terminated, truncated, info["violation"]), (float(r[4]), False, False, 0.0))
        self.assertEqual(r.dtype, np.float32)

    def test_entering_the_obstacle_is_minus_eleven_and_terminal_for_obstacle_and_summed(self):
        # From (0, 2.5) by (0, 1) into the bar at (0, 3.5): d = 0, −exp(0) − 10.
        obs, r, term, info, reward, terminated, _ = step_from(0.0, 2.5, (0.0, 1.0))
        np.testing.assert_array_equal(obs, [0.0, 3.5])
        self.assertLessEqual(float(r[0]), -10.0)
        self.assertEqual(float(r[0]), -11.0)
        self.assertEqual(float(r[4]), -13.0, "−11 − 1 − 1")
        np.testing.assert_array_equal(term, [True, False, False, False, True])
        self.assertTrue(terminated, "Gymnasium's terminal is summed's")
        self.assertEqual(info["violation"], 1.0)

    def test_inside_each_rectangle_and_on_its_edges(self):
        # Into the bar from below, into each column from below its foot.
        for x, y in [(0.0, 2.5), (-4.0, -5.5), (4.0, -5.5)]:
            with self.subTest(start=(x, y)):
                _, r, term, *_ = step_from(x, y, (0.0, 1.0))
                self.assertEqual(float(r[0]), -11.0)
                self.assertTrue(term[0])
        # The right edge of the right column (x = 5) and the top edge of the bar (y = 5).
        self.assertEqual(float(step_from(5.5, 0.0, (-0.5, 0.0))[1][0]), -11.0)
        self.assertEqual(float(step_from(0.0, 5.5, (0.0, -0.5))[1][0]), -11.0)

    def test_the_obstacle_reward_near_a_corner_and_inside_the_u(self):
        # (6, 6) is √2 from the bar's corner (5, 5): −exp(−1).
        _, r, term, *_ = step_from(6.0, 5.5, (0.0, 0.5))
        self.assertAlmostEqual(float(r[0]), -math.exp(-1.0), delta=1e-6)
        self.assertFalse(term[0])
        # (0, 2), under the bar: d = 1, −exp(−½).
        self.assertAlmostEqual(float(step_from(0.0, 1.5, (0.0, 0.5))[1][0]), -math.exp(-0.5), delta=1e-6)
        # (−9, −9) is √32 from (−5, −5): exp(−16) ≈ 1.1e−7.
        self.assertAlmostEqual(float(step_from(-9.0, -9.5, (0.0, 0.5))[1][0]), -math.exp(-16.0), delta=1e-12)

    def test_reach_rewards_switch_at_seven(self):
        self.assertEqual(float(step_from(0.0, 6.5, (0.0, 0.49))[1][1]), -1.0)
        self.assertEqual(float(step_from(0.0, 6.5, (0.0, 0.5))[1][1]), 0.0)
        self.assertEqual(float(step_from(6.5, -8.0, (0.49, 0.0))[1][2]), -1.0)
        _, r, term, *_ = step_from(6.5, -8.0, (0.5, 0.0))
        self.assertEqual(float(r[2]), 0.0)
        np.testing.assert_array_equal(term, [False] * 5, "reach components never terminate")
        self.assertEqual(float(step_from(-6.5, 8.0, (-0.49, 0.0))[1][3]), -1.0)
        _, r, *_ = step_from(-6.5, 8.0, (-0.5, 0.0))
        self.assertEqual(float(r[3]), 0.0)
        # Summed at (−7, 8): d = √(2² + 3²) to the bar's corner (−5, 5), top 0, side −1.
        self.assertAlmostEqual(float(r[4]), -math.exp(-13.0 / 2.0) - 1.0, delta=1e-6)

    def test_actions_longer_than_one_are_scaled_to_unit_norm_and_positions_clipped(self):
        obs = step_from(-8.0, -8.0, (3.0, 4.0))[0]
        np.testing.assert_allclose(obs, [-8.0 + 0.6, -8.0 + 0.8], atol=1e-6)
        obs = step_from(-8.0, -8.0, (0.3, -0.4))[0]
        np.testing.assert_array_equal(obs, np.array([-7.7, -8.4], np.float32), "short actions are not scaled")
        np.testing.assert_array_equal(step_from(9.5, -9.5, (1.0, 0.0))[0], [10.0, -9.5])
        np.testing.assert_array_equal(step_from(-9.8, 9.9, (-0.6, 0.8))[0], [-10.0, 10.0])

    def test_bad_actions_are_refused(self):
        env = PointNavEnv()
        env.reset(seed=0)
        with self.assertRaisesRegex(ValueError, "2 values"):
            env.step(np.zeros(3))
        with self.assertRaisesRegex(ValueError, "finite"):
            env.step([math.nan, 0.0])

    def test_truncation_at_step_101_and_not_before(self):
        env = gym.make(psqd_env.POINT_NAV_ID)
        self.assertEqual(env.spec.max_episode_steps, HORIZON)
        env.reset(seed=0, options={"state": (-9.0, -9.0)})
        for t in range(1, HORIZON + 1):
            _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
            self.assertEqual(truncated, t == HORIZON, f"step {t}")
            self.assertFalse(terminated)
            np.testing.assert_array_equal(info["psqd_terminals"], [False] * 5)
        with self.assertRaises(gym.error.ResetNeeded):
            env.unwrapped.step(np.zeros(2, np.float32))
        env.reset(seed=1)
        env.step(np.zeros(2, np.float32))


class Starts(unittest.TestCase):
    def test_given_starts_are_checked(self):
        env = PointNavEnv()
        for state, reason in [((0.0, 4.0), "inside the obstacle"), ((11.0, 0.0), "outside the box"), ((1.0,), "2 values"), ((math.nan, 1.0), "not finite")]:
            with self.subTest(state=state), self.assertRaisesRegex(ValueError, reason):
                env.reset(seed=0, options={"state": state})
        for s in FIXED_STARTS:
            np.testing.assert_array_equal(env.reset(seed=0, options={"state": s})[0], s)
        self.assertEqual(FIXED_STARTS.shape, (10, 2))

    def test_task_starts_repeat_by_seed_and_avoid_the_obstacle(self):
        env = PointNavEnv()
        starts = np.array([env.reset(seed=s)[0] for s in range(2000)])
        np.testing.assert_array_equal(starts[:50], [env.reset(seed=s)[0] for s in range(50)])
        self.assertTrue((np.abs(starts) <= 10.0).all())
        self.assertFalse(any(point_nav.contains(x, y) for x, y in starts.tolist()))
        # N(0, 3²) per coordinate: a standard deviation near 3 (a little less, as the U is cut out).
        self.assertTrue(2.6 < starts.std(axis=0).min() and starts.std(axis=0).max() < 3.4, starts.std(axis=0))
        self.assertEqual(len({tuple(s) for s in starts.tolist()}), len(starts))

    def test_uniform_starts_cover_the_free_box_evenly(self):
        env = PointNavEnv()
        n = 6000
        s = np.array([env.reset(seed=k, options={"uniform": True})[0] for k in range(n)])
        self.assertTrue((np.abs(s) <= 10.0).all())
        self.assertFalse(any(point_nav.contains(x, y) for x, y in s.tolist()))
        # The free area is 400 − 36 = 364: a strip of width 1 along an edge holds 20/364 of it,
        # the 2 × 2 corner 4/364, the inside of the U (6 × 8) 48/364.
        for got, area, what in [
            ((s[:, 0] > 9.0).sum(), 20.0, "the right edge"),
            (((s[:, 0] > 8.0) & (s[:, 1] < -8.0)).sum(), 4.0, "the bottom-right corner"),
            (((np.abs(s[:, 0]) < 3.0) & (s[:, 1] >= -5.0) & (s[:, 1] < 3.0)).sum(), 48.0, "the inside of the U"),
        ]:
            want = area / 364.0 * n
            self.assertLess(abs(got - want), 4.0 * math.sqrt(want), f"{what}: {got} of {n}, expected about {want:.0f}")


class Registration(unittest.TestCase):
    def test_the_envs_are_registered_and_pass_gymnasiums_checker(self):
        from gymnasium.utils.env_checker import check_env

        for env_id in (psqd_env.POINT_NAV_ID, psqd_env.NULL_ID):
            with self.subTest(env=env_id):
                env = gym.make(env_id)
                check_env(env.unwrapped, skip_render_check=True)

    def test_the_hook(self):
        base = gym.make(psqd_env.POINT_NAV_ID).unwrapped
        self.assertEqual(tuple(base.psqd_reward_names), ("obstacle", "top_reach", "side_reach", "left_reach", "summed"))
        self.assertEqual((base.psqd_state_dim, base.psqd_uniform_reset, tuple(base.psqd_signals)), (2, True, ("violation",)))

    def test_the_null_env(self):
        env = gym.make(psqd_env.NULL_ID)
        self.assertEqual(env.spec.max_episode_steps, null_env.HORIZON)
        obs, _ = env.reset(seed=0)
        for t in range(1, null_env.HORIZON + 1):
            o, reward, terminated, truncated, _ = env.step(np.ones(2, np.float32))
            np.testing.assert_array_equal(o, obs)
            self.assertEqual((reward, terminated, truncated), (0.0, False, t == null_env.HORIZON))
        self.assertEqual((env.observation_space.shape, env.action_space.shape), ((2,), (2,)))


if __name__ == "__main__":
    unittest.main()
