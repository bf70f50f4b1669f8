"""psqd-env-server end to end: a real gRPC server on 127.0.0.1 port 0 and a client, in this
process (the calls) or as a subprocess (the launch contract)."""

import math
import re
import signal
import unittest

import grpc
import mo_gymnasium  # noqa: F401  (required: without it these tests fail, they do not skip)
import numpy as np

import psqd_env
from psqd_env import point_nav, server

from .fixture_envs import MIRROR_ID
from .support import LISTENING, START, STATE, UNIFORM, Served, pb, pb_grpc, run_serve, start_serve, stop_serve

INTERNAL = grpc.StatusCode.INTERNAL


class GenericEnv(unittest.TestCase):
    """A plain Gymnasium env: one terminal per instance, no states, no uniform starts."""

    def setUp(self):
        self.s = Served(self, "--env", MIRROR_ID, "--num-envs", "3", "--rewards", "reward,info:cost", "--signals", "info:flag")
        self.addCleanup(self.s.close)

    def test_spec(self):
        spec = self.s.spec()
        self.assertEqual(spec.name, MIRROR_ID)
        self.assertEqual((spec.obs_dim, spec.action_dim, spec.num_envs), (3, 2, 3))
        self.assertEqual(list(spec.rewards), ["reward", "cost"])
        self.assertEqual(list(spec.signals), ["flag"])
        self.assertEqual(spec.horizon, 5, "the env's TimeLimit")
        self.assertEqual((spec.state_dim, spec.uniform_reset, len(spec.fixed_starts)), (0, False, 0))
        self.assertEqual((list(spec.action_low), list(spec.action_high)), ([0.0, -2.0], [10.0, 2.0]))

    def test_reset_answers_in_the_order_asked_and_repeats_by_seed(self):
        a = self.s.reset([2, 0, 1], [7, 8, 9])
        b = self.s.reset([0, 1, 2], [8, 9, 7])
        np.testing.assert_array_equal(a, b[[2, 0, 1]])
        self.assertEqual(len(set(a[:, 0].tolist())), 3, "different seeds, different starts")
        np.testing.assert_array_equal(a[:, 1:], 0.0)
        # UNIFORM is served as START for an env without uniform starts.
        np.testing.assert_array_equal(self.s.reset([0], [8], UNIFORM), b[:1])
        self.assertEqual(self.s.reset([], []).size, 0, "resetting no instance is no call at all")

    def test_actions_are_clipped_and_mapped_onto_the_box_per_instance(self):
        self.s.reset([0, 1, 2], [0, 1, 2])
        out = self.s.step([[-1.0, -1.0], [0.9, 0.5], [0.0, 0.0]])
        np.testing.assert_allclose(out["obs"][:, :2], [[0.0, -2.0], [9.5, 1.0], [5.0, 0.0]], rtol=1e-6)
        np.testing.assert_array_equal(out["obs"][:, 2], 1.0)
        out = self.s.step([[3.0, -7.0], [0.5, -0.5], [-0.25, 0.75]])
        np.testing.assert_allclose(out["obs"][:, :2], [[10.0, -2.0], [7.5, -1.0], [3.75, 1.5]])
        np.testing.assert_array_equal(out["rewards"], [[2.0, 1.0]] * 3)
        np.testing.assert_array_equal(out["signals"], [[0.0]] * 3)
        self.assertEqual(out["terminated"].shape, (3, 1), "one terminal per instance")
        # psqd's 3.0 became 10 ≥ 9.9: instance 0 terminated.
        np.testing.assert_array_equal(out["terminated"][:, 0], [True, False, False])
        np.testing.assert_array_equal(out["truncated"], False)

    def test_episodes_end_by_termination_and_truncation_and_are_refused_until_reset(self):
        self.s.reset([0, 1, 2], [0, 1, 2])
        out = self.s.step([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
        np.testing.assert_array_equal(out["terminated"][:, 0], [True, False, False])
        msg = self.s.refused(self.s.step, np.zeros((3, 2)))
        self.assertIn("[0]", msg)
        self.s.reset([0], [5])
        for t in range(2, 6):
            out = self.s.step(np.zeros((3, 2)))
            np.testing.assert_array_equal(out["obs"][1:, 2], t, "the refused step changed nothing")
        # Instances 1 and 2 are at step 5 of 5: truncated; instance 0 (reset) at step 4.
        np.testing.assert_array_equal(out["truncated"], [False, True, True])
        msg = self.s.refused(self.s.step, np.zeros((3, 2)))
        self.assertIn("[1, 2]", msg)
        self.assertIn("reset", msg)
        self.s.reset([1, 2], [3, 4])
        out = self.s.step([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
        # Terminated and truncated at once is terminated, not cut short.
        np.testing.assert_array_equal(out["terminated"][:, 0], [True, False, False])
        np.testing.assert_array_equal(out["truncated"], [False, False, False])

    def test_bad_requests_are_refused_and_change_nothing(self):
        start = self.s.reset([0, 1, 2], [0, 1, 2])
        self.s.step(np.zeros((3, 2)))
        cases = [
            (self.s.reset, ([3], [0]), "instance 3 does not exist"),
            (self.s.reset, ([0, 0], [1, 2]), "repeat"),
            (self.s.reset, ([0, 1], [1]), "one seed per instance"),
            (self.s.reset, ([0], [1], STATE, [0.5]), "state_dim 0"),
            (self.s.reset, ([0], [1], START, [0.5]), "only with mode STATE"),
            (self.s.reset, ([0], [1], 7), "unknown reset mode 7"),
            (self.s.step, (np.zeros(5),), "5 action values"),
            (self.s.step, (np.zeros(7),), "7 action values"),
            (self.s.step, ([[0.0, 0.0], [math.nan, 0.0], [0.0, 0.0]],), "instances [1] are not finite"),
            (self.s.step, ([[0.0, 0.0], [0.0, 0.0], [0.0, math.inf]],), "instances [2] are not finite"),
        ]
        for call, args, expected in cases:
            with self.subTest(call=call.__name__, args=args):
                self.assertIn(expected, self.s.refused(call, *args))
        # Every instance is still at step 1 of the episode it started with.
        out = self.s.step(np.zeros((3, 2)))
        np.testing.assert_array_equal(out["obs"][:, 2], 2.0)
        self.assertEqual(self.s.reset([0, 1, 2], [0, 1, 2]).tolist(), start.tolist())

    def test_steps_before_any_reset_are_refused(self):
        self.assertIn("never reset", self.s.refused(self.s.step, np.zeros((3, 2))))


class Options(unittest.TestCase):
    def test_horizon_replaces_or_removes_the_time_limit(self):
        with Served(self, "--env", MIRROR_ID, "--num-envs", "1", "--horizon", "3") as s:
            self.assertEqual(s.spec().horizon, 3)
            s.reset([0], [0])
            truncated = [bool(s.step([[0.0, 0.0]])["truncated"][0]) for _ in range(3)]
            self.assertEqual(truncated, [False, False, True])
        with Served(self, "--env", MIRROR_ID, "--num-envs", "1", "--horizon", "0") as s:
            self.assertEqual(s.spec().horizon, 0)
            s.reset([0], [0])
            for _ in range(8):
                self.assertFalse(s.step([[0.0, 0.0]])["truncated"][0])

    def test_reward_names_and_multi_dimensional_observations(self):
        argv = ["--env", MIRROR_ID, "--num-envs", "2", "--rewards", "info:cost,reward", "--reward-names", "c,r", "--env-kwargs", '{"matrix_obs": true}']
        with Served(self, *argv) as s:
            spec = s.spec()
            self.assertEqual(list(spec.rewards), ["c", "r"])
            self.assertEqual(list(spec.signals), [])
            self.assertEqual(spec.obs_dim, 3, "a (1, 3) Box is served flat")
            s.reset([0, 1], [0, 1])
            out = s.step(np.zeros((2, 2)))
            np.testing.assert_array_equal(out["rewards"], [[0.5, 1.0]] * 2)
            self.assertEqual(out["signals"].size, 0)

    def test_identity_actions_serve_an_unbounded_box(self):
        with Served(self, "--env", MIRROR_ID, "--num-envs", "1", "--identity-actions", "--env-kwargs", '{"unbounded": true}') as s:
            spec = s.spec()
            self.assertEqual((list(spec.action_low), list(spec.action_high)), ([-1.0, -1.0], [1.0, 1.0]))
            s.reset([0], [0])
            np.testing.assert_allclose(s.step([[0.25, -3.0]])["obs"][0, :2], [0.25, -1.0])

    def test_what_cannot_be_served_is_an_error_before_listening(self):
        cases = [
            (["--env", MIRROR_ID, "--env-kwargs", '{"unbounded": true}'], "infinite bounds"),
            (["--env", MIRROR_ID, "--rewards", "info:nope"], "'nope'"),
            (["--env", MIRROR_ID, "--signals", "info:nope"], "'nope'"),
            (["--env", MIRROR_ID, "--signals", "cost"], "a signal is info:KEY"),
            (["--env", MIRROR_ID, "--rewards", "mo"], "no vector reward"),
            (["--env", MIRROR_ID, "--rewards", "psqd"], "no psqd_reward_names"),
            (["--env", MIRROR_ID, "--rewards", "bonus"], "unknown reward source 'bonus'"),
            (["--env", MIRROR_ID, "--rewards", ","], "no reward source"),
            (["--env", MIRROR_ID, "--rewards", "reward,info:cost", "--reward-names", "a"], "names 1 components"),
            (["--env", MIRROR_ID, "--rewards", "info:cost,info:cost"], "repeat"),
            (["--env", MIRROR_ID, "--num-envs", "0"], "--num-envs"),
            (["--env", MIRROR_ID, "--env-kwargs", "[1]"], "JSON object"),
            (["--env", "psqd/PointNav-v0", "--rewards", "mo"], "no vector reward"),
            (["--env", "mo-mountaincarcontinuous-v0", "--rewards", "reward"], "values, not 1"),
            (["--env", "NoSuchEnv-v0"], "cannot make 'NoSuchEnv-v0'"),
            (["--env", "CartPole-v1"], "not a gymnasium.spaces.Box"),
            (["--env", "psqd/Null-v0", "--listen", "nonsense"], "not HOST:PORT"),
        ]
        for argv, expected in cases:
            with self.subTest(argv=argv):
                if "--listen" not in argv:
                    argv = argv + ["--listen", "127.0.0.1:0"]
                with self.assertRaises(server.ServeError) as cm:
                    server.start(argv)
                self.assertIn(expected, str(cm.exception))


class MissingInfo(unittest.TestCase):
    def test_a_missing_info_key_is_internal_and_the_server_stays_up(self):
        argv = ["--env", MIRROR_ID, "--num-envs", "2", "--rewards", "reward,info:cost", "--env-kwargs", '{"drop_cost_after": 3}']
        with Served(self, *argv) as s:
            s.reset([0, 1], [0, 1])
            s.step(np.zeros((2, 2)))
            s.step(np.zeros((2, 2)))
            msg = s.error(INTERNAL, s.step, np.zeros((2, 2)))
            self.assertIn("no 'cost'", msg)
            self.assertIn("flag", msg, "the keys it has")
            self.assertEqual(s.spec().num_envs, 2, "still serving")
            self.assertIn("reset", s.refused(s.step, np.zeros((2, 2))))
            s.reset([0, 1], [0, 1])
            self.assertEqual(s.step(np.zeros((2, 2)))["rewards"].tolist(), [[1.0, 0.5]] * 2)


class PointNav(unittest.TestCase):
    """The port, served with its hook: five components with their own terminals, states, uniform
    and fixed starts."""

    def setUp(self):
        self.s = Served(self, "--env", psqd_env.POINT_NAV_ID, "--num-envs", "2")
        self.addCleanup(self.s.close)

    def test_spec_serves_the_hook(self):
        spec = self.s.spec()
        self.assertEqual(list(spec.rewards), ["obstacle", "top_reach", "side_reach", "left_reach", "summed"])
        self.assertEqual(list(spec.signals), ["violation"])
        self.assertEqual((spec.obs_dim, spec.action_dim, spec.horizon), (2, 2, 101))
        self.assertEqual((spec.state_dim, spec.uniform_reset), (2, True))
        np.testing.assert_array_equal(np.array(spec.fixed_starts).reshape(-1, 2), point_nav.FIXED_STARTS)
        self.assertEqual(len(spec.fixed_starts), 20)

    def test_per_component_terminals_and_the_values_of_the_port(self):
        obs = self.s.reset([0, 1], [0, 0], STATE, [[0.0, 2.5], [-9.0, -9.0]])
        np.testing.assert_array_equal(obs, [[0.0, 2.5], [-9.0, -9.0]])
        out = self.s.step([[0.0, 1.0], [0.0, 1.0]])
        np.testing.assert_array_equal(out["obs"], [[0.0, 3.5], [-9.0, -8.0]])
        np.testing.assert_array_equal(out["rewards"][0], [-11.0, -1.0, -1.0, -1.0, -13.0])
        # (−9, −8): 4 left of and 3 below the left column's corner (−5, −5), d = 5; left of
        # x = −7, so left_reach is satisfied.
        far = -math.exp(-12.5)
        np.testing.assert_allclose(out["rewards"][1], [far, -1.0, -1.0, 0.0, far - 2.0], rtol=1e-6)
        self.assertEqual(out["terminated"].shape, (2, 5))
        np.testing.assert_array_equal(out["terminated"], [[True, False, False, False, True], [False] * 5])
        np.testing.assert_array_equal(out["signals"][:, 0], [1.0, 0.0])
        # The reach components go on: the episode is not over.
        out = self.s.step([[0.0, 1.0], [0.0, 1.0]])
        np.testing.assert_array_equal(out["obs"], [[0.0, 4.5], [-9.0, -7.0]])

    def test_refused_states_change_nothing(self):
        self.s.reset([0, 1], [0, 0], STATE, [[-9.0, -9.0], [9.0, 9.0]])
        for bad, reason in [([[1.0, 1.0], [0.0, 4.0]], "inside the obstacle"), ([[1.0, 1.0], [11.0, 0.0]], "outside the box"), ([[1.0, 1.0], [math.nan, 0.0]], "not all finite")]:
            with self.subTest(bad=bad):
                self.assertIn(reason, self.s.refused(self.s.reset, [0, 1], [0, 0], STATE, bad))
        self.assertIn("2 per instance", self.s.refused(self.s.reset, [0, 1], [0, 0], STATE, [1.0, 1.0]))
        out = self.s.step(np.zeros((2, 2)))
        np.testing.assert_array_equal(out["obs"], [[-9.0, -9.0], [9.0, 9.0]])

    def test_uniform_starts_differ_from_the_task_starts_and_repeat_by_seed(self):
        seeds = list(range(2))
        a = self.s.reset([0, 1], seeds, UNIFORM)
        np.testing.assert_array_equal(a, self.s.reset([0, 1], seeds, UNIFORM))
        self.assertFalse(np.array_equal(a, self.s.reset([0, 1], seeds, START)))

    def test_a_served_episode_is_the_port_stepped_directly(self):
        import gymnasium as gym

        rng = np.random.default_rng(3)
        actions = rng.uniform(-1.0, 1.0, (101, 2, 2)).astype(np.float32)
        served = [self.s.reset([0, 1], [11, 12])]
        for t in range(101):
            out = self.s.step(actions[t])
            served.append(out)
        np.testing.assert_array_equal(out["truncated"], True, "truncated at 101")
        self.assertIn("[0, 1]", self.s.refused(self.s.step, np.zeros((2, 2))))
        for i, seed in enumerate([11, 12]):
            env = gym.make(psqd_env.POINT_NAV_ID)
            obs, _ = env.reset(seed=seed)
            np.testing.assert_array_equal(served[0][i], obs)
            for t in range(101):
                obs, reward, terminated, truncated, info = env.step(actions[t, i])
                out = served[t + 1]
                np.testing.assert_array_equal(out["obs"][i], obs)
                np.testing.assert_array_equal(out["rewards"][i], info["psqd_rewards"])
                np.testing.assert_array_equal(out["terminated"][i], info["psqd_terminals"])
                self.assertEqual(out["signals"][i, 0], info["violation"])
                self.assertEqual(out["truncated"][i], truncated)


class MoGymnasium(unittest.TestCase):
    def test_a_vector_reward_with_its_names(self):
        with Served(self, "--env", "mo-mountaincarcontinuous-v0", "--num-envs", "2", "--rewards", "mo", "--reward-names", "time,fuel") as s:
            spec = s.spec()
            self.assertEqual(list(spec.rewards), ["time", "fuel"])
            self.assertEqual((spec.obs_dim, spec.action_dim, spec.horizon), (2, 1, 999))
            s.reset([0, 1], [0, 1])
            out = s.step([[0.5], [-1.0]])
            np.testing.assert_allclose(out["rewards"], [[-1.0, -0.25], [-1.0, -1.0]], rtol=1e-6)
        with Served(self, "--env", "mo-mountaincarcontinuous-v0", "--rewards", "mo") as s:
            self.assertEqual(list(s.spec().rewards), ["r0", "r1"])

    def test_sums_are_appended_components_of_the_named_ones(self):
        args = ["--env", "mo-mountaincarcontinuous-v0", "--num-envs", "2", "--rewards", "mo", "--reward-names", "time,fuel"]
        with Served(self, *args, "--sum", "summed=time+fuel", "--sum", "fuel_again=fuel") as s:
            self.assertEqual(list(s.spec().rewards), ["time", "fuel", "summed", "fuel_again"])
            s.reset([0, 1], [0, 1])
            out = s.step([[0.5], [-1.0]])
            np.testing.assert_allclose(out["rewards"], [[-1.0, -0.25, -1.25, -0.25], [-1.0, -1.0, -2.0, -1.0]], rtol=1e-6)

    def test_a_malformed_sum_is_refused_before_listening_with_the_reason(self):
        base = ["--env", "mo-mountaincarcontinuous-v0", "--rewards", "mo", "--reward-names", "time,fuel"]
        for sums, reason in [
            (["summed"], "is not NAME=A+B"),
            (["summed=time+speed"], "no reward component 'speed'"),
            (["time=fuel"], "already named 'time'"),
            (["s=fuel", "s=time"], "already named 's'"),
            (["s=fuel+fuel"], "names 'fuel' twice"),
        ]:
            with self.subTest(sums=sums):
                args = base + [a for x in sums for a in ("--sum", x)]
                done = run_serve(*args, "--listen", "127.0.0.1:0")
                self.assertNotEqual(done.returncode, 0)
                self.assertIn(reason, done.stderr)
        done = run_serve("--env", "psqd/PointNav-v0", "--sum", "s=obstacle+summed", "--listen", "127.0.0.1:0")
        self.assertIn("per-component terminals", done.stderr)


class GenericEnvOverTheLocalSocket(GenericEnv):
    """The same calls and answers over `--listen unix:PATH`."""

    transport = "unix"

    def test_an_undecodable_request_is_refused_and_the_connection_stays(self):
        # A Reset whose first field claims more bytes than follow.
        with self.assertRaises(grpc.RpcError) as cm:
            self.s.stub.call_raw(2, b"\x0a\x7f\x01")
        self.assertEqual(cm.exception.code(), grpc.StatusCode.INVALID_ARGUMENT, cm.exception.details())
        self.assertIn("undecodable", cm.exception.details())
        self.assertEqual(self.s.spec().num_envs, 3)


class MissingInfoOverTheLocalSocket(MissingInfo):
    transport = "unix"


class PointNavOverTheLocalSocket(PointNav):
    transport = "unix"


class LaunchContract(unittest.TestCase):
    """`serve.py` started as psqd starts it."""

    def test_listening_line_then_serves_then_exits_cleanly_on_sigterm_and_sigint(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            with self.subTest(signal=sig.name):
                proc, line = start_serve("--env", "psqd/Null-v0", "--listen", "127.0.0.1:0", "--num-envs", "4")
                try:
                    m = re.fullmatch(r"psqd-env-server listening on 127\.0\.0\.1:(\d+)\n", line)
                    self.assertIsNotNone(m, line)
                    self.assertGreater(int(m.group(1)), 0)
                    with grpc.insecure_channel(line[len(LISTENING) :].strip()) as ch:
                        spec = pb_grpc.EnvServerStub(ch).GetSpec(pb.GetSpecRequest(), timeout=10)
                    self.assertEqual((spec.name, spec.num_envs, spec.horizon), ("psqd/Null-v0", 4, 100))
                finally:
                    out, err = stop_serve(proc, sig)
                self.assertEqual(proc.returncode, 0, err)
                self.assertEqual(out, "", "nothing after the listening line on stdout")

    def test_a_discrete_action_space_is_refused_before_listening(self):
        done = run_serve("--env", "CartPole-v1", "--listen", "127.0.0.1:0", "--num-envs", "2")
        self.assertNotEqual(done.returncode, 0)
        self.assertNotIn("listening", done.stdout)
        errors = [l for l in done.stderr.splitlines() if l.startswith("psqd-env-server: error:")]
        self.assertEqual(len(errors), 1, done.stderr)
        self.assertIn("Discrete(2)", errors[0])
        self.assertIn("not a gymnasium.spaces.Box", errors[0])

    def test_bad_command_lines_are_one_error_line(self):
        for argv in (["--listen", "127.0.0.1:0"], ["--env", "psqd/Null-v0", "--listen", "127.0.0.1:0", "--num-envs", "x"], ["--env", "Nope-v3", "--listen", "127.0.0.1:0"]):
            with self.subTest(argv=argv):
                done = run_serve(*argv)
                self.assertNotEqual(done.returncode, 0)
                self.assertEqual(done.stdout, "")
                errors = [l for l in done.stderr.splitlines() if l.startswith("psqd-env-server: error:")]
                self.assertEqual(len(errors), 1, done.stderr)

    def test_a_taken_port_is_an_error(self):
        proc, line = start_serve("--env", "psqd/Null-v0", "--listen", "127.0.0.1:0", "--num-envs", "1")
        try:
            addr = line[len(LISTENING) :].strip()
            done = run_serve("--env", "psqd/Null-v0", "--listen", addr)
            self.assertNotEqual(done.returncode, 0)
            self.assertIn("psqd-env-server: error: cannot listen on", done.stderr)
        finally:
            proc.terminate()
            proc.communicate(timeout=30)

    def test_help_names_the_flags(self):
        done = run_serve("--help")
        self.assertEqual(done.returncode, 0, done.stderr)
        for flag in ("--env", "--listen", "--num-envs", "--rewards", "--reward-names", "--signals", "--horizon"):
            self.assertIn(flag, done.stdout)


if __name__ == "__main__":
    unittest.main()
