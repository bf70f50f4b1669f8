#!/usr/bin/env python3
"""psqd-env-server: serves a Gymnasium environment to psqd over gRPC (psqd.v1.EnvServer).

    python3 python/serve.py --env psqd/PointNav-v0 --listen 127.0.0.1:0 --num-envs 16

Needs grpcio, grpcio-tools, protobuf, numpy and gymnasium (mo-gymnasium for its envs); see
python/README.md and `--help`.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from psqd_env.server import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
