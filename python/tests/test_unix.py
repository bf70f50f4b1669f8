"""The local socket (`psqd_env.unix`): framing at its edges, and `serve.py --listen unix:PATH`
started as psqd starts it."""

import os
import re
import shutil
import signal
import socket
import tempfile
import unittest

from psqd_env import unix

from .support import LISTENING, UnixStub, pb, read_frame, run_serve, start_serve, stop_serve


def request(method, payload=b""):
    return unix.frame(method, payload)


class Framing(unittest.TestCase):
    """A server answering each call with its method's name and the message's length."""

    def setUp(self):
        self.dir = tempfile.mkdtemp(prefix="psqd-unix-test-")
        self.addCleanup(shutil.rmtree, self.dir)
        self.path = os.path.join(self.dir, "s.sock")
        self.calls = []

        def answer(method, message):
            self.calls.append((method, len(message)))
            if method == "Reset":
                return unix.REFUSED, b"no such instance"
            return unix.OK, f"{method}:{len(message)}".encode()

        self.server = unix.UnixServer(self.path, answer).start()
        self.addCleanup(self.server.stop)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(10)
        self.sock.connect(self.path)
        self.addCleanup(self.sock.close)

    def test_calls_are_answered_in_order_even_when_sent_ahead(self):
        # Three requests in one send: the server keeps what follows a frame for the next call.
        self.sock.sendall(request(3, b"abc") + request(1) + request(3, bytes(70_000)))
        self.assertEqual(read_frame(self.sock), (unix.OK, b"Step:3"))
        self.assertEqual(read_frame(self.sock), (unix.OK, b"GetSpec:0"))
        # Larger than the server's first buffer: it grows.
        self.assertEqual(read_frame(self.sock), (unix.OK, b"Step:70000"))
        self.assertEqual(self.calls, [("Step", 3), ("GetSpec", 0), ("Step", 70_000)])

    def test_a_frame_split_across_sends_is_one_call(self):
        frame = request(3, b"0123456789")
        for part in (frame[:2], frame[2:7], frame[7:]):
            self.sock.sendall(part)
        self.assertEqual(read_frame(self.sock), (unix.OK, b"Step:10"))

    def test_refusals_and_unknown_methods_are_status_codes_and_the_connection_stays(self):
        self.sock.sendall(request(2, b"x"))
        self.assertEqual(read_frame(self.sock), (unix.REFUSED, b"no such instance"))
        # Sent ahead of another call: the method named is this frame's.
        self.sock.sendall(request(9) + request(1))
        self.assertEqual(read_frame(self.sock), (unix.UNIMPLEMENTED, b"unknown method 9"))
        self.assertEqual(read_frame(self.sock), (unix.OK, b"GetSpec:0"))
        self.sock.sendall(request(1))
        self.assertEqual(read_frame(self.sock), (unix.OK, b"GetSpec:0"))

    def test_a_frame_of_length_zero_or_too_long_is_internal_and_ends_the_connection(self):
        for length in (0, unix.MAX_FRAME + 1):
            with self.subTest(length=length):
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(10)
                s.connect(self.path)
                s.sendall(length.to_bytes(4, "little"))
                status, text = read_frame(s)
                self.assertEqual(status, unix.INTERNAL)
                self.assertIn(f"a frame of {length} bytes", text.decode())
                self.assertEqual(s.recv(1), b"", "the server closed the connection")
                s.close()
        self.assertEqual(self.calls, [], "nothing reached the calls")

    def test_a_path_in_use_is_refused_and_stop_removes_the_socket(self):
        with self.assertRaises(FileExistsError):
            unix.UnixServer(self.path, lambda m, d: (unix.OK, b""))
        self.server.stop()
        self.assertFalse(os.path.exists(self.path))


class LaunchContract(unittest.TestCase):
    def test_serve_listens_on_the_path_serves_and_removes_it_on_sigterm(self):
        d = tempfile.mkdtemp(prefix="psqd-unix-test-")
        self.addCleanup(shutil.rmtree, d)
        path = os.path.join(d, "env.sock")
        proc, line = start_serve("--env", "psqd/Null-v0", "--listen", f"unix:{path}", "--num-envs", "4")
        try:
            self.assertIsNotNone(re.fullmatch(rf"psqd-env-server listening on unix:{re.escape(path)}\n", line), line)
            stub = UnixStub(line[len(LISTENING) :].strip()[len("unix:") :])
            spec = stub.GetSpec(pb.GetSpecRequest())
            self.assertEqual((spec.name, spec.num_envs), ("psqd/Null-v0", 4))
            stub.Reset(pb.ResetRequest(envs=range(4), seeds=range(4)))
            reply = stub.Step(pb.StepRequest(actions=[0.0] * 4 * spec.action_dim))
            self.assertEqual(len(reply.truncated), 4)
            stub.close()
        finally:
            out, err = stop_serve(proc, signal.SIGTERM)
        self.assertEqual(proc.returncode, 0, err)
        self.assertEqual(out, "")
        self.assertFalse(os.path.exists(path), "the socket outlived its server")

    def test_an_empty_or_taken_path_is_one_error_line(self):
        d = tempfile.mkdtemp(prefix="psqd-unix-test-")
        self.addCleanup(shutil.rmtree, d)
        taken = os.path.join(d, "taken")
        open(taken, "w").close()
        for listen, says in (("unix:", "needs the socket's path"), (f"unix:{taken}", "exists")):
            with self.subTest(listen=listen):
                done = run_serve("--env", "psqd/Null-v0", "--listen", listen)
                self.assertNotEqual(done.returncode, 0)
                self.assertEqual(done.stdout, "")
                errors = [l for l in done.stderr.splitlines() if l.startswith("psqd-env-server: error:")]
                self.assertEqual(len(errors), 1, done.stderr)
                self.assertIn(says, errors[0])


if __name__ == "__main__":
    unittest.main()
