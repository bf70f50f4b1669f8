"""The stubs are generated from the repository's proto into a cache, never checked in."""

import os
import shutil
import subprocess
import sys
import tempfile
import unittest

from .support import PYTHON_DIR

REPO = os.path.dirname(PYTHON_DIR)

LOAD = "from psqd_env import proto; pb, g = proto.load(); print(pb.__file__); print(pb.EnvSpecReply(name='x').name, hasattr(g, 'EnvServerStub'))"


def load_in_subprocess(**env):
    return subprocess.run([sys.executable, "-c", LOAD], cwd=PYTHON_DIR, env={**os.environ, **env}, capture_output=True, text=True, timeout=120)


class Stubs(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="psqd-proto-test-")
        self.addCleanup(shutil.rmtree, self.tmp, True)

    def test_generated_into_the_cache_once_and_reused(self):
        cache = os.path.join(self.tmp, "cache")
        first = load_in_subprocess(PSQD_STUB_CACHE=cache)
        self.assertEqual(first.returncode, 0, first.stderr)
        path, line = first.stdout.splitlines()
        self.assertTrue(path.startswith(cache), path)
        self.assertEqual(line, "x True")
        self.assertEqual(len(os.listdir(cache)), 1, "one directory, named by the proto's hash")
        second = load_in_subprocess(PSQD_STUB_CACHE=cache)
        self.assertEqual(second.stdout.splitlines()[0], path)

    def test_nothing_generated_is_checked_in(self):
        tracked = subprocess.run(["git", "ls-files", "python"], cwd=REPO, capture_output=True, text=True)
        if tracked.returncode == 0:
            self.assertFalse([f for f in tracked.stdout.split() if f.endswith("_pb2.py") or f.endswith("_pb2_grpc.py")])

    def test_the_proto_directory_can_be_given(self):
        proto_dir = os.path.join(self.tmp, "proto")
        shutil.copytree(os.path.join(REPO, "proto", "psqd"), os.path.join(proto_dir, "psqd"))
        done = load_in_subprocess(PSQD_PROTO_DIR=proto_dir, PSQD_STUB_CACHE=os.path.join(self.tmp, "c"))
        self.assertEqual(done.returncode, 0, done.stderr)
        missing = load_in_subprocess(PSQD_PROTO_DIR=os.path.join(self.tmp, "nowhere"), PSQD_STUB_CACHE=os.path.join(self.tmp, "c2"))
        self.assertNotEqual(missing.returncode, 0)
        self.assertIn("PSQD_PROTO_DIR", missing.stderr)


if __name__ == "__main__":
    unittest.main()
