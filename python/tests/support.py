"""What the server's tests share: an in-process server on 127.0.0.1 port 0 with a client, and
the way to start `serve.py` as psqd does."""

import os
import subprocess
import sys

import grpc
import numpy as np

from psqd_env import proto, server

from . import fixture_envs  # noqa: F401  (registers psqd-test/…)

pb, pb_grpc = proto.load()
PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SERVE = os.path.join(PYTHON_DIR, "serve.py")
LISTENING = "psqd-env-server listening on "
START, UNIFORM, STATE = pb.RESET_MODE_START, pb.RESET_MODE_UNIFORM, pb.RESET_MODE_STATE


class Served:
    """`psqd_env.server` serving in this process, and a client of it."""

    def __init__(self, test, *argv):
        self.test = test
        self.server, self.addr, self.inst = server.start(["--listen", "127.0.0.1:0", *argv])
        self.channel = grpc.insecure_channel(self.addr)
        self.stub = pb_grpc.EnvServerStub(self.channel)

    def close(self):
        self.channel.close()
        self.server.stop(None)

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


def start_serve(*argv):
    """Starts `serve.py argv` (psqd appends `--listen 127.0.0.1:0 --num-envs N`); returns the
    process and the first line of its stdout."""
    proc = subprocess.Popen([sys.executable, SERVE, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline()
