"""A psqd policy outside psqd: load a file written by `coordinator export` with safetensors and
NumPy, compute each subtask's Q_i(s, a) and the arbiter's allowed set (the intersection of the
indifference spaces of the constraint subtasks), and sample the arbiter's action.

    python psqd_policy.py POLICY.safetensors                 # a demo at a few states
    python psqd_policy.py POLICY.safetensors --query Q.json  # answer a query, JSON out

A query is {"states": [[...], ...], "actions": [[...], ...]}: every action is scored at every
state. The answer holds, per state, "q" (subtask -> one value per action), "allowed" (one
bool per action) and "level" (the state's priority level, as psqd computes it).

Needs: pip install safetensors numpy
"""

import json
import sys

import numpy as np
from safetensors import safe_open

FORMAT = "psqd-policy/1"


class Policy:
    def __init__(self, path):
        with safe_open(path, framework="np") as f:
            meta = f.metadata()
            self.tensors = {name: f.get_tensor(name) for name in f.keys()}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        self.env = meta["env"]
        self.subtasks = json.loads(meta["subtasks"])  # highest priority first
        self.epsilon = json.loads(meta["epsilon"])  # one slack per constraint subtask
        self.activation = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}[meta["activation"]]
        self.obs_dim = int(meta["obs_dim"])
        self.action_dim = int(meta["action_dim"])
        self.proposals = json.loads(meta["proposals"])
        # Per subtask, the largest value its true Q can take (None: no ceiling); a constraint's
        # Q is capped at it before its mask is formed. Older files have no ceilings.
        self.ceilings = json.loads(meta.get("ceilings", "null")) or [None] * len(self.subtasks)

    def layers(self, net):
        out, l = [], 0
        while f"{net}/w{l}" in self.tensors:
            out.append((self.tensors[f"{net}/w{l}"], self.tensors[f"{net}/b{l}"]))
            l += 1
        return out

    def q(self, subtask, state, actions):
        """Q_subtask(state, a) for every row a of actions (K x action_dim): K values."""
        actions = np.asarray(actions, dtype=np.float64)
        state = np.broadcast_to(np.asarray(state, dtype=np.float64), (len(actions), self.obs_dim))
        x = np.concatenate([state, actions], axis=1)
        layers = self.layers(f"q/{subtask}")
        for i, (w, b) in enumerate(layers):
            x = x @ w.astype(np.float64) + b.astype(np.float64)
            if i + 1 < len(layers):  # hidden layers only; the output is linear
                x = self.activation(x)
        return x[:, 0]

    def capped_q(self, i, state, actions):
        """Q of the level's subtask i, capped at its ceiling (as the masks read it)."""
        q = self.q(self.subtasks[i], state, actions)
        c = self.ceilings[i]
        return q if c is None else np.minimum(q, c)

    def allowed(self, state, actions):
        """The arbiter's mask over the candidate actions and the state's priority level.

        Constraint i keeps the actions within epsilon_i of its best candidate, its Q capped at
        its ceiling; the product of the masks is taken level by level while some candidate
        survives. The state's level is one more than the number of constraints that could be
        kept."""
        mask = np.ones(len(actions), dtype=bool)
        for i, eps in enumerate(self.epsilon):
            q = self.capped_q(i, state, actions)
            keep = q >= q.max() - eps
            if not (mask & keep).any():
                return mask, i + 1
            mask &= keep
        return mask, len(self.epsilon) + 1

    def grid(self, rng):
        """The jittered grid of candidate actions psqd proposes: side points for 1-D actions,
        side x side for 2-D ones (psqd runs the grid in no more)."""
        side, std = self.proposals["side"], self.proposals["jitter_std"]
        ticks = np.linspace(-1.0, 1.0, side)
        if self.action_dim == 1:
            g = ticks.reshape(-1, 1)
        elif self.action_dim == 2:
            g = np.stack(np.meshgrid(ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 2)
        else:
            raise ValueError(f"the grid runs with 1-D and 2-D actions, not {self.action_dim}-D")
        g = g + std * rng.standard_normal(g.shape)
        # A coordinate jittered past an edge of [-1, 1] is reflected back across it.
        g = np.where(g > 1.0, 2.0 - g, np.where(g < -1.0, -2.0 - g, g))
        return np.clip(g, -1.0, 1.0)

    def act(self, state, rng):
        """One action of the arbiter: pi(a|s) proportional to 1[a allowed] exp Q_level(s, a)."""
        if self.proposals["kind"] != "grid":
            raise NotImplementedError("this example samples grid proposals only")
        actions = self.grid(rng)
        mask, level = self.allowed(state, actions)
        if level - 1 < len(self.epsilon):  # a constraint's own level reads its capped Q
            q = self.capped_q(level - 1, state, actions)
        else:
            q = self.q(self.subtasks[level - 1], state, actions)
        logits = np.where(mask, q, -np.inf)
        p = np.exp(logits - logits.max())
        return actions[rng.choice(len(actions), p=p / p.sum())]


def main(argv):
    if len(argv) not in (2, 4) or (len(argv) == 4 and argv[2] != "--query"):
        print(__doc__, file=sys.stderr)
        return 2
    policy = Policy(argv[1])
    if len(argv) == 4:
        with open(argv[3]) as f:
            query = json.load(f)
        answer = []
        for s in query["states"]:
            mask, level = policy.allowed(s, query["actions"])
            answer.append({
                "q": {t: policy.q(t, s, query["actions"]).tolist() for t in policy.subtasks},
                "allowed": mask.tolist(),
                "level": level,
            })
        json.dump(answer, sys.stdout)
        return 0
    rng = np.random.default_rng(0)
    print(f"{policy.env}: {' > '.join(policy.subtasks)}, epsilon {policy.epsilon}")
    for s in ([-9.0, -9.0], [0.0, -8.0], [5.0, 5.0]):
        if len(s) != policy.obs_dim:
            s = [0.0] * policy.obs_dim
        actions = policy.grid(rng) if policy.proposals["kind"] == "grid" else rng.uniform(-1, 1, (64, policy.action_dim))
        mask, level = policy.allowed(s, actions)
        print(f"state {s}: {mask.sum()} of {len(actions)} candidates allowed, level {level}, "
              f"action {policy.act(s, rng).round(3).tolist() if policy.proposals['kind'] == 'grid' else '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
