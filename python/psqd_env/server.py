"""psqd-env-server: serves `num_envs` instances of a Gymnasium environment over `psqd.v1.EnvServer`.

A psqd actor starts this server and resets and steps the environment through it (the protocol
is `proto/psqd/v1/env.proto`); everything else — acting, batching, pacing — stays in psqd.

Launch contract. psqd runs `<command…> --listen 127.0.0.1:0 --num-envs N` (with
`env_server.protocol = "unix"`, `--listen unix:PATH`: the same calls over a Unix socket,
`psqd_env/unix.py`). The server binds, then prints one line to stdout, `psqd-env-server
listening on HOST:PORT` (the bound port; `unix:PATH` for a socket), and nothing else to stdout; logs go to stderr. It exits 0 on SIGTERM or SIGINT. A server that cannot
serve what it is asked (an unknown env id, an action space that is not a 1-D Box, infinite
action bounds, a reward source the env does not have) exits non-zero before that line, with one
line on stderr starting `psqd-env-server: error:`.

What is served. Actions: psqd acts in [-1, 1]^action_dim; each action is clipped to that box and
mapped affinely onto the env's Box, `low + (a + 1)/2 · (high - low)` (`--identity-actions`
passes it unchanged, for Boxes with infinite bounds). Observations: a Box, flattened row-major
when it has more than one dimension. Rewards (`--rewards`, comma-separated sources, in order):
`reward` (the step's scalar reward, named "reward"), `mo` (MO-Gymnasium's vector reward,
components named r0, r1, … unless `--reward-names` names them), `info:KEY` (the step's numeric
`info[KEY]`, named KEY) and `psqd` (the env's own named vector, the hook below); `--reward-names`
renames all components at once; `--sum NAME=A+B+…` (repeatable) appends a component that is the
sum of named ones, e.g. the scalarised reward of an MO env for psqd's summed-reward baseline.
Signals (`--signals info:KEY,…`): further per-step values from
`info`, named by their keys. The horizon is the env's TimeLimit (`--horizon` replaces it; 0
removes it). Terminals: one per instance, Gymnasium's `terminated`, except for the hook's
per-component terminals. A step whose info lacks a requested key is answered INTERNAL; every
instance's episode is then over (psqd resets them). A request that cannot be served is
INVALID_ARGUMENT and changes nothing.

The hook: a Gymnasium env may offer psqd more through optional attributes of its unwrapped env
(`env.unwrapped`; Gymnasium's wrappers do not forward attributes) and `info` entries:

- `psqd_reward_names` (sequence of str): the names of a reward vector the env reports in every
  step's `info["psqd_rewards"]` (array of that length). Such an env's default `--rewards` is
  `psqd`. `info["psqd_terminals"]` (bools, same length) then gives each component's own
  terminal: the Step reply carries one flag per instance and component, and an episode is over
  when every component has terminated (or it is truncated). Without it, `terminated` is used
  for every component.
- `psqd_signals` (sequence of str): info keys served as signals by default.
- `psqd_state_dim` (int > 0): `reset(seed=…, options={"state": values})` starts an episode from
  `values` (that many floats) and raises ValueError, with the reason, for a state it refuses.
- `psqd_uniform_reset` (bool): `reset(seed=…, options={"uniform": True})` draws the start
  uniformly over the state space (psqd's exploring starts); otherwise UNIFORM is served as START.
- `psqd_fixed_starts` (array `(k, psqd_state_dim)`): evaluation's fixed starts.

`psqd/PointNav-v0` (`psqd_env.point_nav`) is the example.
"""

import argparse
import json
import math
import operator
import signal
import sys
import threading
from concurrent import futures

import numpy as np

PROG = "psqd-env-server"


class ServeError(Exception):
    """What the server cannot serve, found before it listens."""


class Refused(Exception):
    """A request that cannot be served (INVALID_ARGUMENT); nothing was changed."""


class Failed(Exception):
    """The env failed a call it was asked to make (INTERNAL)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ServeError(message)


def parser():
    p = _Parser(
        prog=PROG,
        description="Serves num_envs instances of a Gymnasium environment over psqd.v1.EnvServer.",
        epilog="The module docstring of psqd_env/server.py documents the protocol's details and the hook.",
    )
    p.add_argument("--env", required=True, help="Gymnasium id (MO-Gymnasium's too, if installed), e.g. psqd/PointNav-v0 or mo-mountaincarcontinuous-v0; 'module:id' imports module first")
    p.add_argument("--env-kwargs", default="{}", metavar="JSON", help="keyword arguments for gymnasium.make, a JSON object")
    p.add_argument("--listen", required=True, metavar="HOST:PORT|unix:PATH", help="address to bind, port 0 picking a free one; or unix:PATH, a Unix socket at PATH (the local socket, psqd_env/unix.py)")
    p.add_argument("--num-envs", type=int, default=1, metavar="N", help="instances stepped in lockstep (default 1)")
    p.add_argument("--rewards", metavar="SOURCES", help="comma-separated reward sources: reward, mo, info:KEY, psqd (default: psqd for an env with the hook, else reward)")
    p.add_argument("--reward-names", metavar="A,B,…", help="names of all reward components, in order")
    p.add_argument("--sum", action="append", default=[], metavar="NAME=A+B+…", help="append a reward component NAME, the sum of the named components (repeatable; e.g. summed=r0+r1 for the summed-reward baseline)")
    p.add_argument("--signals", metavar="info:KEY,…", help="comma-separated info entries served as signals")
    p.add_argument("--horizon", type=int, metavar="H", help="truncate episodes after H steps (0: never); default the env's TimeLimit, else 0")
    p.add_argument("--identity-actions", action="store_true", help="pass psqd's actions in [-1, 1] to the env unmapped (for Box action spaces with infinite bounds)")
    p.add_argument("--workers", type=int, default=1, help="gRPC worker threads (default 1; calls are served one at a time anyway)")
    return p


def _split(spec):
    return [s.strip() for s in spec.split(",") if s.strip()]


def _import_env_registrations():
    """Registers psqd's own envs, and MO-Gymnasium's when it is installed."""
    import psqd_env  # noqa: F401  (registers psqd/PointNav-v0 and psqd/Null-v0)

    try:
        import mo_gymnasium  # noqa: F401
    except ImportError:
        pass


def _describe(space):
    return f"{type(space).__module__}.{type(space).__name__}{getattr(space, 'shape', '')}"


class Instances:
    """The `num_envs` instances of one env, with what psqd needs served on top of them."""

    def __init__(self, args):
        import gymnasium as gym

        _import_env_registrations()
        if args.num_envs < 1:
            raise ServeError(f"--num-envs must be at least 1, not {args.num_envs}")
        try:
            kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as e:
            raise ServeError(f"--env-kwargs is not JSON: {e}") from None
        if not isinstance(kwargs, dict):
            raise ServeError("--env-kwargs must be a JSON object")
        if args.horizon is not None:
            if args.horizon < 0:
                raise ServeError(f"--horizon must be at least 0, not {args.horizon}")
            # gymnasium.make: -1 leaves the TimeLimit out.
            kwargs["max_episode_steps"] = args.horizon if args.horizon > 0 else -1
        self.name = args.env
        self.num_envs = args.num_envs
        # One more instance than served: a scratch env for the start-up probe and for trying
        # STATE resets before any served instance is touched. Gymnasium's env checker runs on
        # the scratch instance's probe only, not in every served step.
        try:
            self.scratch = env = gym.make(args.env, **kwargs)
        except Exception as e:  # gymnasium raises many kinds: unknown ids, missing packages, bad kwargs
            raise ServeError(f"cannot make {args.env!r}: {type(e).__name__}: {_one_line(e)}") from None
        base = env.unwrapped
        spec = env.spec
        if args.horizon is not None:
            self.horizon = args.horizon
        else:
            self.horizon = (spec.max_episode_steps if spec is not None else None) or 0

        act = env.action_space
        if not isinstance(act, gym.spaces.Box):
            raise ServeError(f"{args.env}'s action space is {act}, not a gymnasium.spaces.Box: psqd serves continuous actions only")
        if len(act.shape) != 1:
            raise ServeError(f"{args.env}'s action space has shape {act.shape}; psqd serves 1-D Box action spaces only")
        low = np.asarray(act.low, dtype=np.float64)
        high = np.asarray(act.high, dtype=np.float64)
        self.action_dim = int(act.shape[0])
        self.action_dtype = act.dtype
        self.affine = False
        if args.identity_actions:
            self.action_low = np.full(self.action_dim, -1.0)
            self.action_high = np.full(self.action_dim, 1.0)
        else:
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ServeError(f"{args.env}'s action space has infinite bounds (low {low.tolist()}, high {high.tolist()}), which [-1, 1] cannot be mapped onto; --identity-actions passes psqd's actions unmapped")
            # low + (a + 1)/2·(high − low), written so that [-1, 1] maps onto itself exactly.
            self.centre, self.half = (low + high) / 2.0, (high - low) / 2.0
            self.affine = not ((low == -1.0).all() and (high == 1.0).all())
            self.action_low, self.action_high = low, high

        obs = env.observation_space
        if not isinstance(obs, gym.spaces.Box):
            raise ServeError(f"{args.env}'s observation space is {_describe(obs)}, not a gymnasium.spaces.Box")
        self.obs_dim = int(np.prod(obs.shape, dtype=np.int64))
        if self.obs_dim < 1:
            raise ServeError(f"{args.env}'s observation space has shape {obs.shape}")

        # The hook.
        hook_names = getattr(base, "psqd_reward_names", None)
        self.state_dim = int(getattr(base, "psqd_state_dim", 0) or 0)
        self.uniform_reset = bool(getattr(base, "psqd_uniform_reset", False))
        starts = getattr(base, "psqd_fixed_starts", None)
        if starts is None or self.state_dim == 0:
            self.fixed_starts = np.zeros((0, self.state_dim), dtype=np.float32)
        else:
            self.fixed_starts = np.asarray(starts, dtype=np.float32).reshape(-1, self.state_dim)

        sources = _split(args.rewards) if args.rewards else (["psqd"] if hook_names is not None else ["reward"])
        if not sources:
            raise ServeError("--rewards names no reward source")
        self.reward_sources = []
        names = []
        for src in sources:
            if src == "reward":
                self.reward_sources.append(("reward", 1, None))
                names.append("reward")
            elif src == "mo":
                k = self._mo_dim(base)
                self.reward_sources.append(("mo", k, None))
                names.extend(f"r{i}" for i in range(k))
            elif src == "psqd":
                if hook_names is None:
                    raise ServeError(f"--rewards psqd: {args.env} has no psqd_reward_names")
                self.reward_sources.append(("psqd", len(hook_names), None))
                names.extend(str(n) for n in hook_names)
            elif src.startswith("info:") and len(src) > 5:
                self.reward_sources.append(("info", 1, src[5:]))
                names.append(src[5:])
            else:
                raise ServeError(f"unknown reward source {src!r} in --rewards (known: reward, mo, info:KEY, psqd)")
        if args.reward_names:
            given = _split(args.reward_names)
            if len(given) != len(names):
                raise ServeError(f"--reward-names names {len(given)} components, but --rewards {','.join(sources)} has {len(names)}")
            names = given
        if len(set(names)) != len(names):
            raise ServeError(f"reward component names repeat: {names}; --reward-names renames them")
        # Per-component terminals exactly when the rewards are the hook's own vector.
        self.per_component = [s[0] for s in self.reward_sources] == ["psqd"]
        self.num_sourced = len(names)
        self.sums = _sums(args.sum, names) if args.sum else None
        if self.sums is not None:
            if self.per_component:
                raise ServeError("--sum: the rewards are the env's own vector with per-component terminals, and a sum has none; the env can report the sum itself")
            names = names + [s.strip().partition("=")[0].strip() for s in args.sum]
        self.reward_names = names
        self.num_rewards = len(names)

        if args.signals is not None:
            signal_specs = _split(args.signals)
        else:
            signal_specs = [f"info:{k}" for k in getattr(base, "psqd_signals", ())]
        self.signal_keys = []
        for s in signal_specs:
            if not (s.startswith("info:") and len(s) > 5):
                raise ServeError(f"unknown signal {s!r} in --signals (a signal is info:KEY)")
            self.signal_keys.append(s[5:])
        if len(set(self.signal_keys)) != len(self.signal_keys):
            raise ServeError(f"signals repeat: {self.signal_keys}")

        self._reward_of = self._reward_extractor()
        # The one info key the rewards come from, when they come from one: read for every
        # instance at once (`_results`), the per-instance path kept for its error message.
        self._reward_key = self._single_info_key()
        self._probe()
        # The served instances, once the scratch one has shown that it can be served.
        self.envs = [gym.make(args.env, disable_env_checker=True, **kwargs) for _ in range(self.num_envs)]
        n, r = self.num_envs, self.num_rewards
        self.ended = np.zeros((n, r), dtype=bool)  # per component, since the episode's start
        self.over = np.ones(n, dtype=bool)  # no episode running: never reset, or over

    def _mo_dim(self, base):
        space = getattr(base, "reward_space", None)
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 1:
            dim = getattr(base, "reward_dim", None)
            if not isinstance(dim, int):
                raise ServeError(f"--rewards mo: {self.name} has no vector reward (no reward_space or reward_dim: not an MO-Gymnasium env)")
            return dim
        return int(shape[0])

    def _probe(self):
        """Resets the scratch instance and steps it once, so that what the spec promises is
        checked against the env before the server listens."""
        try:
            obs, _ = self.scratch.reset(seed=0)
            self._obs_array([obs], 1)
            self._results([self.scratch.step(self._map(np.zeros((1, self.action_dim), np.float32))[0])])
        except (Failed, KeyError, ValueError, TypeError) as e:
            raise ServeError(f"{self.name} does not serve what was asked: {_one_line(e)}") from None

    # --- what the steps of the instances give ------------------------------------------------

    def _single_info_key(self):
        if len(self.reward_sources) != 1:
            return None
        kind, _, key = self.reward_sources[0]
        return {"psqd": "psqd_rewards", "info": key}.get(kind)

    def _reward_extractor(self):
        """A function of one step's `(reward, info)` giving its reward components: a number or a
        sequence, made into the `(n, num_sourced)` array (the components before any `--sum`) once for all instances; None when they
        are the step's reward itself."""
        name = self.name
        if len(self.reward_sources) == 1:
            kind, _, key = self.reward_sources[0]
            if kind in ("reward", "mo"):
                return None  # the rewards as they are
            if kind == "psqd":
                return lambda reward, info: _info(info, "psqd_rewards", name)
            return lambda reward, info: _info(info, key, name)

        def parts(reward, info):
            out = []
            for kind, k, key in self.reward_sources:
                if kind in ("reward", "mo"):
                    v = np.asarray(reward, dtype=np.float32).reshape(-1)
                elif kind == "psqd":
                    v = np.asarray(_info(info, "psqd_rewards", name), dtype=np.float32).reshape(-1)
                else:
                    v = np.asarray(_info(info, key, name), dtype=np.float32).reshape(-1)
                if v.size != k:
                    raise Failed(f"{name}: reward source {_source_name(kind, key)} has {v.size} values, not {k}")
                out.append(v)
            return np.concatenate(out)

        return parts

    def _obs_array(self, obs, n):
        try:
            o = np.asarray(obs, dtype=np.float32).reshape(n, -1)
        except ValueError:
            o = None
        if o is None or o.shape[1] != self.obs_dim:
            sizes = sorted({np.size(x) for x in obs})
            raise Failed(f"{self.name} returned observations of {sizes} values, not {self.obs_dim}")
        return o

    def _results(self, outs):
        """The steps `outs` (Gymnasium's 5-tuples) of the first `len(outs)` instances as arrays:
        `(obs, rewards, signals, terminated per instance, per-component terminals or None,
        truncated)`."""
        n = len(outs)
        obs, rewards, terminated, truncated, infos = zip(*outs)
        reward_of = self._reward_of
        rew = _gather(infos, self._reward_key) if self._reward_key is not None else None
        if rew is None:
            rew = rewards if reward_of is None else [reward_of(r, info) for r, info in zip(rewards, infos)]
        try:
            rew = np.asarray(rew, dtype=np.float32).reshape(n, self.num_sourced)
        except (ValueError, TypeError):
            sizes = sorted({np.size(x) for x in rew})
            raise Failed(f"{self.name}'s rewards ({','.join(_source_name(k, key) for k, _, key in self.reward_sources)}) have {sizes} values, not {self.num_sourced}") from None
        if self.sums is not None:
            rew = np.concatenate([rew, rew @ self.sums], axis=1)
        keys = self.signal_keys
        if keys:
            sig = _gather(infos, *keys)
            if sig is None:  # a key missing somewhere: say which
                sig = [[_info(info, k, self.name) for k in keys] for info in infos]
            try:
                sig = np.asarray(sig, dtype=np.float32).reshape(n, len(keys))
            except (ValueError, TypeError):
                raise Failed(f"{self.name}'s signals {keys} are not all numbers: {sig[0]}") from None
        else:
            sig = _NO_VALUES
        term = np.asarray(terminated, dtype=bool)
        components = None
        if self.per_component:
            r = self.num_rewards
            flags = list(map(_GET_TERMINALS, infos))
            try:
                components = np.asarray([np.full(r, t) if f is None else f for f, t in zip(flags, terminated)], dtype=bool).reshape(n, r)
            except ValueError:
                raise Failed(f"{self.name}'s info['psqd_terminals'] does not have {r} flags") from None
        return self._obs_array(obs, n), rew, sig, term, components, np.asarray(truncated, dtype=bool)

    def _map(self, actions):
        """psqd's actions `(n, action_dim)` as the env's, clipped to [-1, 1] and mapped (in
        place when they are float32 and the Box is [-1, 1])."""
        a = np.minimum(np.maximum(actions, -1.0, out=actions), 1.0, out=actions)
        if self.affine:
            a = a * self.half + self.centre
        return a if a.dtype == self.action_dtype else a.astype(self.action_dtype)

    # --- the calls ---------------------------------------------------------------------------

    def reset(self, envs, seeds, mode, states):
        """Resets the instances `envs`; returns their observations, `(len(envs), obs_dim)`."""
        n = len(envs)
        for e in envs:
            if e >= self.num_envs:
                raise Refused(f"instance {e} does not exist: the server steps {self.num_envs} instances, 0 to {self.num_envs - 1}")
        if len(set(envs)) != n:
            raise Refused(f"instances repeat in envs {list(envs)}: reset each at most once")
        if len(seeds) != n:
            raise Refused(f"{len(seeds)} seeds for {n} instances: one seed per instance in envs")
        if mode != 2 and len(states) != 0:
            raise Refused("states are given only with mode STATE")
        options = None
        if mode == 1:  # UNIFORM
            options = {"uniform": True} if self.uniform_reset else None
        elif mode == 2:  # STATE
            d = self.state_dim
            if d == 0:
                raise Refused(f"{self.name} cannot start from a given state (state_dim 0)")
            if len(states) != n * d:
                raise Refused(f"{len(states)} state values for {n} instances: {d} per instance")
            states = np.asarray(states, dtype=np.float32).reshape(n, d)
            if not np.isfinite(states).all():
                raise Refused("states are not all finite")
            # Tried on the scratch instance first, so that a refused state changes nothing.
            for k in range(n):
                try:
                    self.scratch.reset(seed=int(seeds[k]), options={"state": states[k]})
                except ValueError as e:
                    raise Refused(f"instance {envs[k]}: {_one_line(e)}") from None
        elif mode != 0:
            raise Refused(f"unknown reset mode {mode}")
        out = np.empty((n, self.obs_dim), dtype=np.float32)
        for k, e in enumerate(envs):
            opts = {"state": states[k]} if mode == 2 else options
            try:
                obs, _ = self.envs[e].reset(seed=int(seeds[k]), options=opts)
                out[k] = self._obs_array([obs], 1)[0]
            except Failed:
                self.over[e] = True
                raise
            except Exception as ex:
                self.over[e] = True
                raise Failed(f"{self.name}.reset of instance {e} failed: {type(ex).__name__}: {_one_line(ex)}") from None
            self.over[e] = False
            self.ended[e] = False
        return out

    def step(self, actions):
        """Steps every instance with its row of `actions` (flat float32, which this changes);
        returns `(obs, rewards, signals, terminated, truncated)`, arrays in the reply's order."""
        n, a = self.num_envs, self.action_dim
        if actions.size != n * a:
            raise Refused(f"{actions.size} action values for {n} instances of action_dim {a}: {n * a} expected")
        actions = actions.reshape(n, a)
        if not np.isfinite(actions).all():
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
            raise Refused(f"actions of instances {bad.tolist()} are not finite: {actions[bad[0]].tolist()}")
        if self.over.any():
            bad = np.flatnonzero(self.over).tolist()
            raise Refused(f"instances {bad} have no episode running (over, or never reset): reset them before stepping")
        outs = []
        try:
            for env, act in zip(self.envs, self._map(actions)):
                outs.append(env.step(act))
            obs, rew, sig, term, components, trunc = self._results(outs)
        except Exception as e:
            # Some instances have stepped, and their results are lost: none is resumable.
            self.over[:] = True
            where = f" (instance {len(outs)})" if len(outs) < n else ""
            msg = str(e) if isinstance(e, Failed) else f"{self.name}.step failed{where}: {type(e).__name__}: {_one_line(e)}"
            raise Failed(f"{msg}; every instance's episode is over: reset them") from None
        if components is not None:
            self.ended |= components
            done = self.ended.all(axis=1)
            term = components
        else:
            done = term
        self.over = done | trunc
        # Truncation is an episode cut short, not one that terminated.
        return obs, rew, sig, term, trunc & ~done


_NO_VALUES = np.zeros(0, dtype=np.float32)
_GET_TERMINALS = operator.methodcaller("get", "psqd_terminals")


def _gather(infos, *keys):
    """`info[key]` of every instance's info (a tuple per info for several keys), or None when
    one lacks a key or is not a mapping: the caller's per-instance path then says which."""
    try:
        return list(map(operator.itemgetter(*keys), infos))
    except (KeyError, TypeError, IndexError):
        return None


def _sums(specs, names):
    """The `(len(names), len(specs))` 0/1 matrix of `--sum NAME=A+B+…` over the components
    `names`: column j adds up the parts of the j-th sum."""
    m = np.zeros((len(names), len(specs)), dtype=np.float32)
    taken = set(names)
    for j, spec in enumerate(specs):
        name, eq, parts = (x.strip() for x in spec.partition("="))
        if not eq or not name or not parts:
            raise ServeError(f"--sum {spec!r} is not NAME=A+B+…")
        if name in taken:
            raise ServeError(f"--sum {spec!r}: a reward component is already named {name!r}")
        taken.add(name)
        for part in (p.strip() for p in parts.split("+")):
            if part not in names:
                raise ServeError(f"--sum {spec!r}: no reward component {part!r} (the components: {', '.join(names)})")
            if m[names.index(part), j]:
                raise ServeError(f"--sum {spec!r} names {part!r} twice")
            m[names.index(part), j] = 1.0
    return m


def _source_name(kind, key):
    return f"info:{key}" if kind == "info" else kind


def _info(info, key, name):
    try:
        return info[key]
    except KeyError:
        have = ", ".join(sorted(map(str, info))) or "none"
        raise Failed(f"{name}'s step info has no {key!r} (its keys: {have})") from None


def _one_line(e):
    return " ".join(str(e).split()) or type(e).__name__


def make_calls(inst):
    """The three calls of `psqd.v1.EnvServer` over `inst`, as `answer(method, request bytes) ->
    (status, reply bytes)`, served one at a time whatever the transport: status 0 and the reply,
    or 3 (INVALID_ARGUMENT: refused, nothing changed) or 13 (INTERNAL: failed) and the reason.
    Step's messages go through `psqd_env.wire`; GetSpec's and Reset's through protobuf."""
    from google.protobuf.message import DecodeError

    from . import wire
    from .proto import load

    pb, _ = load()
    lock = threading.Lock()
    spec = pb.EnvSpecReply(
        name=inst.name,
        obs_dim=inst.obs_dim,
        action_dim=inst.action_dim,
        num_envs=inst.num_envs,
        rewards=inst.reward_names,
        signals=inst.signal_keys,
        horizon=inst.horizon,
        state_dim=inst.state_dim,
        uniform_reset=inst.uniform_reset,
        fixed_starts=inst.fixed_starts.reshape(-1).tolist(),
        action_low=np.asarray(inst.action_low, dtype=np.float32).tolist(),
        action_high=np.asarray(inst.action_high, dtype=np.float32).tolist(),
    ).SerializeToString()

    def reset(data):
        request = pb.ResetRequest.FromString(data)
        obs = inst.reset(list(request.envs), list(request.seeds), request.mode, request.states)
        return pb.ResetReply(obs=obs.reshape(-1).tolist()).SerializeToString()

    def step(data):
        return wire.encode_step_reply(*inst.step(wire.decode_step_request(data, pb.StepRequest.FromString)))

    calls = {"GetSpec": lambda data: spec, "Reset": reset, "Step": step}

    def answer(method, data):
        with lock:
            try:
                return 0, calls[method](data)
            except Refused as e:
                return 3, str(e).encode()
            except DecodeError as e:  # a request protobuf cannot parse: refused, as the Rust server does
                return 3, f"an undecodable request: {_one_line(e)}".encode()
            except Failed as e:
                print(f"{PROG}: {e}", file=sys.stderr, flush=True)
                return 13, str(e).encode()
            except Exception as e:  # an env that raises
                msg = f"{type(e).__name__}: {_one_line(e)}"
                print(f"{PROG}: {msg}", file=sys.stderr, flush=True)
                return 13, msg.encode()

    return answer


def make_handler(answer):
    """The gRPC handler of `psqd.v1.EnvServer` over `answer` (`make_calls`)."""
    import grpc

    codes = {3: grpc.StatusCode.INVALID_ARGUMENT, 13: grpc.StatusCode.INTERNAL}

    def handler(method):
        def call(data, context):
            status, payload = answer(method, data)
            if status:
                context.abort(codes[status], payload.decode())
            return payload

        # Requests and replies pass as bytes: `answer` decodes and encodes them.
        return grpc.unary_unary_rpc_method_handler(call, None, None)

    return grpc.method_handlers_generic_handler("psqd.v1.EnvServer", {m: handler(m) for m in ("GetSpec", "Reset", "Step")})


def start(argv):
    """Builds the instances and starts serving; returns `(server, bound address, instances)`, the
    address `HOST:PORT` or `unix:PATH`. Raises ServeError for what cannot be served."""
    args = parser().parse_args(argv)
    if args.workers < 1:
        raise ServeError(f"--workers must be at least 1, not {args.workers}")
    if args.listen.startswith("unix:"):
        path = args.listen[len("unix:") :]
        if not path:
            raise ServeError("--listen unix: needs the socket's path, e.g. unix:/tmp/env.sock")
        inst = Instances(args)
        from .unix import UnixServer

        try:
            server = UnixServer(path, make_calls(inst)).start()
        except OSError as e:
            raise ServeError(f"cannot listen on {args.listen}: {_one_line(e)}") from None
        return server, f"unix:{path}", inst
    import grpc

    host, sep, port = args.listen.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ServeError(f"--listen {args.listen!r} is not HOST:PORT or unix:PATH")
    inst = Instances(args)
    # No SO_REUSEPORT: a second server on a taken port fails instead of sharing it.
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=args.workers), handlers=[make_handler(make_calls(inst))], options=[("grpc.so_reuseport", 0)])
    try:
        bound = server.add_insecure_port(args.listen)
    except RuntimeError as e:
        raise ServeError(f"cannot listen on {args.listen}: {_one_line(e)}") from None
    if not bound:
        raise ServeError(f"cannot listen on {args.listen}")
    server.start()
    return server, f"{host}:{bound}", inst


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        server, addr, inst = start(argv)
    except ServeError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr, flush=True)
        return 2
    except Exception as e:  # the stubs, an env's constructor, grpc: anything before listening
        print(f"{PROG}: error: {type(e).__name__}: {_one_line(e)}", file=sys.stderr, flush=True)
        return 1
    print(f"{PROG} listening on {addr}", flush=True)
    print(f"{PROG}: serving {inst.num_envs} x {inst.name} on {addr} (rewards {','.join(inst.reward_names)})", file=sys.stderr, flush=True)
    while not stop.wait(0.5):
        pass
    server.stop(grace=1.0).wait()
    for env in inst.envs + [inst.scratch]:
        try:
            env.close()
        except Exception:
            pass
    return 0
