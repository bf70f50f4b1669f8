#!/usr/bin/env python3
"""PyTorch CPU reference of the psqd learner updates, for the ratio in `cargo bench -p psqd-learner`.

Same shapes and the same work per update as learner/benches/update.rs:
  a  point-nav pretrain update: Q [s||a] 4->32->32->32->1 tanh, batch 64, jittered 20x20 grid
     (400 particles), V(s') = logmeanexp of the target Q over the grid, MSE, Adam, hard target
     copy every 100 steps.
  b  the level-3 constrained update: as (a) plus two frozen constraint nets over the same
     B x 400 rows, indifference masks with the per-state priority level, masked logmeanexp.
  c  planar-arm ASVGD update: Q and sampler 9->256->256->{1,3} tanh, batch 32, 100 particles:
     Stein step of the sampler (RBF kernel, median heuristic, squash correction; the fixed
     particles' sampler forward without a graph) and a Q step with V(s') from 100 sampler
     proposals, polyak tau 0.005.
Prints one JSON line per (case, threads): {"impl": "pytorch", "case", "threads", "updates_per_s"}.
With --serve it measures on request instead: each line "CASE THREADS SECONDS" on stdin is
answered by one such JSON line on stdout, each case keeping its nets and optimiser state
between requests, so the Rust bench can alternate its slices with psqd's.
"""
import argparse
import json
import math
import sys
import time

import torch
import torch.nn as nn


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Replay:
    def __init__(self, n, obs_dim, act_dim, n_sub):
        g = torch.Generator().manual_seed(0)
        self.s = torch.randn(n, obs_dim, generator=g)
        self.a = torch.rand(n, act_dim, generator=g) * 2 - 1
        self.r = -torch.rand(n, n_sub, generator=g)
        self.s2 = torch.randn(n, obs_dim, generator=g)
        self.d = (torch.rand(n, n_sub, generator=g) < 0.01).float()
        self.n = n

    def sample(self, b):
        idx = torch.randperm(self.n)[:b]
        return self.s[idx], self.a[idx], self.r[idx], self.s2[idx], self.d[idx]


def grid_case(n_constraints):
    B, side, gamma, eps = 64, 20, 0.99, 1.0
    K = side * side
    q = mlp([4, 32, 32, 32, 1])
    target = mlp([4, 32, 32, 32, 1])
    target.load_state_dict(q.state_dict())
    cons = [mlp([4, 32, 32, 32, 1]) for _ in range(n_constraints)]
    opt = torch.optim.Adam(q.parameters(), lr=1e-3)
    lin = torch.linspace(-1, 1, side)
    base = torch.stack(torch.meshgrid(lin, lin, indexing="ij"), -1).reshape(K, 2)
    replay = Replay(10_000, 2, 2, 1 + n_constraints)
    k = n_constraints
    state = {"steps": 0}
    neg = torch.finfo(torch.float32).min

    def step():
        s, a, r, s2, d = replay.sample(B)
        with torch.no_grad():
            grid = base + 0.1 * torch.randn(K, 2)
            x = torch.cat([s2[:, None, :].expand(B, K, 2), grid[None].expand(B, K, 2)], -1).reshape(B * K, 4)
            qt = target(x).reshape(B, K)
            allowed = torch.ones(B, K, dtype=torch.bool)
            for c in cons:
                qc = c(x).reshape(B, K)
                ci = qc >= qc.max(1, keepdim=True).values - eps
                prod = allowed & ci
                feasible = prod.any(1, keepdim=True)
                allowed = torch.where(feasible, prod, allowed)
            v = torch.logsumexp(torch.where(allowed, qt, torch.full_like(qt, neg)), 1) - math.log(K)
            y = r[:, k] + gamma * (1 - d[:, k]) * v
        pred = q(torch.cat([s, a], -1)).squeeze(-1)
        loss = ((pred - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        state["steps"] += 1
        if state["steps"] % 100 == 0:
            target.load_state_dict(q.state_dict())

    return step


def asvgd_case():
    B, N, NV, ds, da, gamma, tau = 32, 100, 100, 6, 3, 0.99, 0.005
    q = mlp([ds + da, 256, 256, 1])
    target = mlp([ds + da, 256, 256, 1])
    target.load_state_dict(q.state_dict())
    sampler = mlp([ds + da, 256, 256, da])
    q_opt = torch.optim.Adam(q.parameters(), lr=1e-3)
    s_opt = torch.optim.Adam(sampler.parameters(), lr=1e-4)
    replay = Replay(10_000, ds, da, 1)

    def step():
        s, a, r, s2, d = replay.sample(B)
        # Stein step of the sampler.
        # The N fixed particles need no graph through the sampler: their own forward runs
        # without one, so the backward covers only the N updated particles, as psqd's does.
        zeta = torch.randn(B, 2 * N, da)
        s_n = s[:, None, :].expand(B, N, ds)
        with torch.no_grad():
            fixed = torch.tanh(sampler(torch.cat([s_n, zeta[:, :N]], -1)))
        fixed.requires_grad_(True)
        updated = torch.tanh(sampler(torch.cat([s_n, zeta[:, N:]], -1)))
        logp = q(torch.cat([s[:, None, :].expand(B, N, ds), fixed], -1)).squeeze(-1)
        logp = logp + torch.log(1 - fixed ** 2 + 1e-6).sum(-1)
        g = torch.autograd.grad(logp.sum(), fixed)[0]
        diff = fixed.detach()[:, :, None, :] - updated.detach()[:, None, :, :]
        d2 = (diff ** 2).sum(-1)
        h = torch.clamp(d2.reshape(B, -1).median(1).values / math.log(N), min=1e-3)[:, None, None]
        kappa = torch.exp(-d2 / h)
        kappa_grad = -2 * diff / h[..., None] * kappa[..., None]
        phi = (kappa[..., None] * g[:, :, None, :] + kappa_grad).mean(1)
        surrogate = -(updated * phi.detach()).sum()
        s_opt.zero_grad(set_to_none=True)
        surrogate.backward()
        s_opt.step()
        # Q step with proposals from the sampler.
        with torch.no_grad():
            z2 = torch.randn(B, NV, da)
            a2 = torch.tanh(sampler(torch.cat([s2[:, None, :].expand(B, NV, ds), z2], -1)))
            qt = target(torch.cat([s2[:, None, :].expand(B, NV, ds), a2], -1)).squeeze(-1)
            v = torch.logsumexp(qt, 1) - math.log(NV)
            y = r[:, 0] + gamma * (1 - d[:, 0]) * v
        pred = q(torch.cat([s, a], -1)).squeeze(-1)
        loss = ((pred - y) ** 2).mean()
        q_opt.zero_grad(set_to_none=True)
        loss.backward()
        q_opt.step()
        with torch.no_grad():
            for pt, p in zip(target.parameters(), q.parameters()):
                pt.mul_(1 - tau).add_(p, alpha=tau)

    return step


def measure(step, seconds):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 0.3 * seconds:
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)


def result(case, t, ups):
    return json.dumps({"impl": "pytorch", "case": case, "threads": t, "updates_per_s": ups,
                       "torch": torch.__version__,
                       "capability": torch.backends.cpu.get_cpu_capability()})


def serve(makers):
    """Answers "CASE THREADS SECONDS" lines until stdin closes."""
    steps = {}
    for line in sys.stdin:
        fields = line.split()
        if not fields:
            continue
        try:
            case, t, seconds = fields[0], int(fields[1]), float(fields[2])
            if case not in makers or t < 1 or not seconds > 0:
                raise ValueError
        except (IndexError, ValueError):
            print(json.dumps({"error": f"bad request {line.strip()!r}: want CASE THREADS SECONDS "
                                       f"with CASE in {sorted(makers)}"}), flush=True)
            continue
        torch.set_num_threads(t)
        if case not in steps:
            steps[case] = makers[case]()
        print(result(case, t, measure(steps[case], seconds)), flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", default="1,2")
    p.add_argument("--cases", default="a,b,c")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--serve", action="store_true", help="measure slices on request (see above)")
    args = p.parse_args()
    torch.manual_seed(0)
    makers = {"a": lambda: grid_case(0), "b": lambda: grid_case(2), "c": asvgd_case}
    if args.serve:
        return serve(makers)
    for case in args.cases.split(","):
        for t in [int(x) for x in args.threads.split(",")]:
            torch.set_num_threads(t)
            print(result(case, t, measure(makers[case](), args.seconds)), flush=True)


if __name__ == "__main__":
    main()
