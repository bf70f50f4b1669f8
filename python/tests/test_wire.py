"""Step's hand-made wire format is protobuf's."""

import struct
import unittest

import numpy as np

from psqd_env import wire

from .support import pb


class Wire(unittest.TestCase):
    def test_replies_are_the_bytes_protobuf_makes(self):
        rng = np.random.default_rng(0)
        # Up to payloads of over 16 KiB, whose lengths take three bytes.
        for n, r, k in [(1, 1, 0), (16, 5, 1), (3, 2, 2), (200, 3, 0), (700, 2, 1)]:
            with self.subTest(n=n, r=r, k=k):
                obs = rng.normal(size=(n, 7)).astype(np.float32)
                rewards = rng.normal(size=(n, r)).astype(np.float32)
                signals = rng.normal(size=(n, k)).astype(np.float32)
                terminated = rng.random((n, r)) < 0.5
                truncated = rng.random(n) < 0.5
                mine = wire.encode_step_reply(obs, rewards, signals, terminated, truncated)
                theirs = pb.StepReply(
                    obs=obs.ravel().tolist(),
                    rewards=rewards.ravel().tolist(),
                    signals=signals.ravel().tolist(),
                    terminated=terminated.ravel().tolist(),
                    truncated=truncated.tolist(),
                ).SerializeToString()
                self.assertEqual(mine, theirs)
                back = pb.StepReply.FromString(mine)
                np.testing.assert_array_equal(np.array(back.obs, np.float32), obs.ravel())
                self.assertEqual(list(back.terminated), terminated.ravel().tolist())
        self.assertEqual(wire.encode_step_reply(*[np.zeros(0)] * 5), b"")

    def test_requests_in_any_encoding_are_decoded(self):
        actions = np.array([0.5, -1.0, 3.25, 1e-7] * 40, np.float32)
        packed = pb.StepRequest(actions=actions.tolist()).SerializeToString()
        np.testing.assert_array_equal(wire.decode_step_request(packed, self.fail_fallback), actions)
        self.assertEqual(wire.decode_step_request(b"", self.fail_fallback).size, 0)
        # Unpacked (each float its own tag) and with an unknown field: protobuf decodes them.
        unpacked = b"".join(b"\x0d" + struct.pack("<f", v) for v in actions[:3])
        np.testing.assert_array_equal(wire.decode_step_request(unpacked, pb.StepRequest.FromString), actions[:3])
        unknown = pb.StepRequest(actions=[1.0, 2.0]).SerializeToString() + b"\x10\x01"
        np.testing.assert_array_equal(wire.decode_step_request(unknown, pb.StepRequest.FromString), [1.0, 2.0])
        decoded = wire.decode_step_request(packed, self.fail_fallback)
        decoded[0] = 9.0  # writable, not a view of the message

    def fail_fallback(self, data):
        self.fail("a packed request took the slow path")


if __name__ == "__main__":
    unittest.main()
