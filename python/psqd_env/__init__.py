"""psqd's environments served by another process, in Python.

Importing the package registers two Gymnasium environments:

- `psqd/PointNav-v0`: psqd's built-in point-nav task, ported (`psqd_env.point_nav`);
- `psqd/Null-v0`: an environment that does nothing, for benchmarks (`psqd_env.null_env`).

`psqd_env.server` serves any Gymnasium environment over `psqd.v1.EnvServer`; `python/serve.py`
is its command line. `psqd_env.proto.load()` returns the generated gRPC stubs.
"""

import gymnasium as gym

from . import null_env, point_nav

POINT_NAV_ID = "psqd/PointNav-v0"
NULL_ID = "psqd/Null-v0"

if POINT_NAV_ID not in gym.registry:
    gym.register(POINT_NAV_ID, entry_point=point_nav.PointNavEnv, max_episode_steps=point_nav.HORIZON)
if NULL_ID not in gym.registry:
    gym.register(NULL_ID, entry_point=null_env.NullEnv, max_episode_steps=null_env.HORIZON)
