"""What the server's tests share: an in-process server on 127.0.0.1 port 0 (or on a Unix
socket, for a test case whose `transport` is "unix") with a client, and the way to start
`serve.py` as psqd does."""

import os
import shutil
import socket
import subprocess
import sys
import tempfile

import grpc
import numpy as np

from psqd_env import proto, server, unix

from . import fixture_envs  # noqa: F401  (registers psqd-test/…)

pb, pb_grpc = proto.load()
PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SERVE = os.path.join(PYTHON_DIR, "serve.py")
LISTENING = "psqd-env-server listening on "
START, UNIFORM, STATE = pb.RESET_MODE_START, pb.RESET_MODE_UNIFORM, pb.RESET_MODE_STATE


class SocketError(grpc.RpcError):
    """A call over the local socket that was not answered OK, with grpc's `code()` and
    `details()`."""

    def __init__(self, status, details):
        super().__init__(details)
        self._code = next(c for c in grpc.StatusCode if c.value[0] == status)
        self._details = details

    def code(self):
        return self._code

    def details(self):
        return self._details


class UnixStub:
    """A client of `psqd_env.unix`, with the gRPC stub's three methods."""

    def __init__(self, path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(10)
        self.sock.connect(path)

    def call(self, method, request):
        return self.call_raw(method, request.SerializeToString())

    def call_raw(self, method, payload):
        self.sock.sendall(unix.frame(method, payload))
        status, message = read_frame(self.sock)
        if status:
            raise SocketError(status, message.decode())
        return message

    def GetSpec(self, request, timeout=None):
        return pb.EnvSpecReply.FromString(self.call(1, request))

    def Reset(self, request, timeout=None):
        return pb.ResetReply.FromString(self.call(2, request))

    def Step(self, request, timeout=None):
        return pb.StepReply.FromString(self.call(3, request))

    def close(self):
        self.sock.close()


def read_frame(sock):
    """One frame from `sock`: `(status or method byte, message)`."""

    def exactly(n):
        out = b""
        while len(out) < n:
            chunk = sock.recv(n - len(out))
            if not chunk:
                raise EOFError("the connection closed")
            out += chunk
        return out

    n = int.from_bytes(exactly(4), "little")
    body = exactly(n)
    return body[0], body[1:]


class Served:
    """`psqd_env.server` serving in this process, and a client of it, over the test case's
    `transport`: "grpc" (the default) or "unix"."""

    def __init__(self, test, *argv):
        self.test = test
        self.dir = None
        if getattr(test, "transport", "grpc") == "unix":
            self.dir = tempfile.mkdtemp(prefix="psqd-env-test-")
            path = os.path.join(self.dir, "env.sock")
            self.server, self.addr, self.inst = server.start(["--listen", f"unix:{path}", *argv])
            self.channel = None
            self.stub = UnixStub(path)
        else:
            self.server, self.addr, self.inst = server.start(["--listen", "127.0.0.1:0", *argv])
            self.channel = grpc.insecure_channel(self.addr)
            self.stub = pb_grpc.EnvServerStub(self.channel)

    def close(self):
        if self.channel is None:
            self.stub.close()
        else:
            self.channel.close()
        self.server.stop(None)
        if self.dir is not None:
            shutil.rmtree(self.dir)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def spec(self):
        return self.stub.GetSpec(pb.GetSpecRequest(), timeout=10)

    def reset(self, envs, seeds, mode=START, states=()):
        reply = self.stub.Reset(pb.ResetRequest(envs=envs, seeds=seeds, mode=mode, states=np.asarray(states, np.float32).reshape(-1).tolist()), timeout=10)
        return np.array(reply.obs, np.float32).reshape(len(envs), self.inst.obs_dim)

    def step(self, actions):
        """Steps with `actions` `(num_envs, action_dim)`; returns the reply's arrays, shaped
        per instance."""
        n = self.inst.num_envs
        reply = self.stub.Step(pb.StepRequest(actions=np.asarray(actions, np.float32).reshape(-1).tolist()), timeout=10)
        return {
            "obs": np.array(reply.obs, np.float32).reshape(n, -1),
            "rewards": np.array(reply.rewards, np.float32).reshape(n, -1),
            "signals": np.array(reply.signals, np.float32).reshape(n, -1),
            "terminated": np.array(reply.terminated, bool).reshape(n, -1),
            "truncated": np.array(reply.truncated, bool),
        }

    def error(self, code, call, *args, **kwargs):
        """Runs `call` (a method of this object), which must fail with `code`; returns the
        error's details."""
        with self.test.assertRaises(grpc.RpcError) as cm:
            call(*args, **kwargs)
        self.test.assertEqual(cm.exception.code(), code, cm.exception.details())
        return cm.exception.details()

    def refused(self, call, *args, **kwargs):
        return self.error(grpc.StatusCode.INVALID_ARGUMENT, call, *args, **kwargs)


def run_serve(*argv, timeout=120):
    """Runs `serve.py argv` to its end (for servers that must not start)."""
    return subprocess.run([sys.executable, SERVE, *argv], capture_output=True, text=True, timeout=timeout)


def stop_serve(proc, sig):
    """Sends `sig` to a `start_serve` process and waits for its end (killing it if it outlives
    30 s); returns its stdout and stderr from then on."""
    try:
        proc.send_signal(sig)
        return proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def start_serve(*argv):
    """Starts `serve.py argv` (psqd appends `--listen 127.0.0.1:0 --num-envs N`); returns the
    process and the first line of its stdout."""
    proc = subprocess.Popen([sys.executable, SERVE, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline()
