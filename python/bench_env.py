#!/usr/bin/env python3
"""Env steps per second: Gymnasium envs stepped in a plain Python loop, and the same envs served
by psqd-env-server and stepped from a Python gRPC client.

    python3 python/bench_env.py [--seconds 3] [--num-envs 16] [--envs psqd/PointNav-v0,psqd/Null-v0]

For each env, `local` steps `num_envs` instances made by gymnasium.make, one `env.step` each in a
loop, resetting an instance when its episode ends: the most the server can serve, since it runs
exactly that loop. `served` starts `python/serve.py --env ID --num-envs N` as a subprocess and
steps it through the protocol: one Step call steps every instance; instances whose episode is
over are reset in one Reset call. `grpc-floor` is a server that answers every Step with one
canned reply and steps nothing: what a round trip through gRPC's Python stack costs. All count
env steps (instances × calls). The served lines also give the CPU time per Step call of the
client and of the server (on Linux), which say more than the rate on a machine that is busy
with other work. Prints one JSON object per measurement on stdout.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import psqd_env  # noqa: E402,F401  (registers the envs)


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def action_pool(n, dim, size=64, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, (size, n, dim)).astype(np.float32)


def bench_local(env_id, n, seconds):
    envs = [gym.make(env_id) for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    pool = action_pool(n, envs[0].action_space.shape[0])
    seed = n
    steps = 0
    k = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        acts = pool[k % len(pool)]
        k += 1
        for i, e in enumerate(envs):
            _, _, terminated, truncated, info = e.step(acts[i])
            # The hook's envs end only when every component has; these do only by truncation.
            if truncated or (terminated and "psqd_terminals" not in info):
                e.reset(seed=seed)
                seed += 1
        steps += n
        if (k & 15) == 0 and time.perf_counter() >= deadline:
            break
    return steps / (time.perf_counter() - t0)


def process_cpu_s(pid):
    """User + system CPU seconds of process `pid` so far (Linux), or None."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def start_server(env_id, n, extra=()):
    if env_id == "canned":
        cmd = [sys.executable, os.path.abspath(__file__), "--canned", str(n)]
    else:
        cmd = [sys.executable, os.path.join(HERE, "serve.py"), "--env", env_id, *extra, "--listen", "127.0.0.1:0", "--num-envs", str(n)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    prefix = "psqd-env-server listening on "
    if not line.startswith(prefix):
        proc.kill()
        raise RuntimeError(f"{' '.join(cmd)} did not start: {line!r}")
    return proc, line[len(prefix) :].strip()


def bench_served(env_id, n, seconds, extra=()):
    import grpc

    from psqd_env import proto

    pb, pb_grpc = proto.load()
    proc, addr = start_server(env_id, n, extra)
    try:
        channel = grpc.insecure_channel(addr)
        stub = pb_grpc.EnvServerStub(channel)
        spec = stub.GetSpec(pb.GetSpecRequest())
        per_component = None
        r = len(spec.rewards)
        stub.Reset(pb.ResetRequest(envs=range(n), seeds=range(n)))
        seed = n
        ended = np.zeros((n, r), dtype=bool)
        pool = [pb.StepRequest(actions=a.reshape(-1).tolist()) for a in action_pool(n, spec.action_dim)]
        steps = 0
        k = 0
        server_cpu0, client_cpu0 = process_cpu_s(proc.pid), time.process_time()
        t0 = time.perf_counter()
        deadline = t0 + seconds
        while True:
            reply = stub.Step(pool[k % len(pool)])
            k += 1
            steps += n
            term = np.fromiter(reply.terminated, dtype=bool, count=len(reply.terminated))
            if per_component is None:
                per_component = term.size == n * r and term.size != n
            if per_component:
                ended |= term.reshape(n, r)
                over = ended.all(axis=1)
            else:
                over = term
            over = over | np.fromiter(reply.truncated, dtype=bool, count=n)
            if over.any():
                idx = np.flatnonzero(over).tolist()
                stub.Reset(pb.ResetRequest(envs=idx, seeds=range(seed, seed + len(idx))))
                seed += len(idx)
                ended[idx] = False
            if (k & 15) == 0 and time.perf_counter() >= deadline:
                break
        wall = time.perf_counter() - t0
        server_cpu, client_cpu = process_cpu_s(proc.pid), time.process_time() - client_cpu0
        channel.close()
        out = {"steps_per_s": round(steps / wall), "step_calls_per_s": round(k / wall), "client_cpu_us_per_call": round(client_cpu / k * 1e6)}
        if server_cpu is not None and server_cpu0 is not None:
            out["server_cpu_us_per_call"] = round((server_cpu - server_cpu0) / k * 1e6)
        return out
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def canned_server(n, dim):
    """Serves Step with one canned reply (the size of the null env's), touching no env: what
    gRPC itself costs. Runs in its own process (`bench_env.py --canned N`)."""
    from concurrent import futures

    import grpc

    from psqd_env import proto, wire

    pb, _ = proto.load()
    reply = wire.encode_step_reply(np.zeros(n * dim), np.zeros(n), np.zeros(0), np.zeros(n, bool), np.zeros(n, bool))
    spec = pb.EnvSpecReply(name="canned", obs_dim=dim, action_dim=dim, num_envs=n, rewards=["reward"], horizon=0)
    handler = grpc.method_handlers_generic_handler(
        "psqd.v1.EnvServer",
        {
            "GetSpec": grpc.unary_unary_rpc_method_handler(lambda r, c: spec, pb.GetSpecRequest.FromString, pb.EnvSpecReply.SerializeToString),
            "Reset": grpc.unary_unary_rpc_method_handler(lambda r, c: pb.ResetReply(obs=[0.0] * (len(r.envs) * dim)), pb.ResetRequest.FromString, pb.ResetReply.SerializeToString),
            "Step": grpc.unary_unary_rpc_method_handler(lambda r, c: reply, None, None),
        },
    )
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1), handlers=[handler])
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(f"psqd-env-server listening on 127.0.0.1:{port}", flush=True)
    server.wait_for_termination()


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "--canned":
        return canned_server(int(sys.argv[2]), 2)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--envs", default="psqd/PointNav-v0,psqd/Null-v0")
    ap.add_argument("--no-canned", dest="canned", action="store_false", help="skip the gRPC floor: a server answering Step with a canned reply")
    ap.add_argument("--local-only", action="store_true", help="only the plain loop: no server, no gRPC floor")
    args = ap.parse_args()
    common = {"cpu": cpu_name(), "cores": os.cpu_count(), "num_envs": args.num_envs}
    for env_id in [e for e in args.envs.split(",") if e]:
        rate = bench_local(env_id, args.num_envs, args.seconds)
        print(json.dumps({"bench": f"{env_id}/local", "steps_per_s": round(rate), **common}), flush=True)
        if args.local_only:
            continue
        served = bench_served(env_id, args.num_envs, args.seconds)
        print(json.dumps({"bench": f"{env_id}/served", **served, **common, "load_1min": load()}), flush=True)
    if args.canned and not args.local_only:
        served = bench_served("canned", args.num_envs, args.seconds)
        print(json.dumps({"bench": "grpc-floor/served", **served, **common, "load_1min": load()}), flush=True)


def load():
    """The 1-minute load average: served rates need both processes on a core at once."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


if __name__ == "__main__":
    main()
