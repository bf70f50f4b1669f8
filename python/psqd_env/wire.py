"""The Step call's messages on the wire, encoded and decoded with NumPy: the hot path.

`StepRequest` and `StepReply` are nothing but packed repeated scalars (proto3 packs them by
default), so a message is, per non-empty field, a tag byte, the payload's length as a varint and
the payload: little-endian float32s, or one byte per bool. Building that with `ndarray.tobytes`
skips making a protobuf message from Python lists; protobuf's own serialization of the same
message gives the same bytes (the tests check it). A request in any other encoding (unpacked
floats, unknown fields) is decoded by protobuf itself.
"""

import numpy as np


_F4 = np.dtype("<f4")
# Tags of StepReply's fields 1 to 5, each length-delimited (wire type 2).
_TAGS = tuple(bytes(((number << 3) | 2,)) for number in range(6))


def _varint(n):
    if n < 0x80:
        return bytes((n,))
    if n < 0x4000:
        return bytes(((n & 0x7F) | 0x80, n >> 7))
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def encode_step_reply(obs, rewards, signals, terminated, truncated):
    """`StepReply` (fields 1 to 5) as bytes, from arrays in the reply's order (any shape). An
    empty field is left out, as protobuf leaves it."""
    parts = []
    payloads = (
        np.asarray(obs, dtype=_F4).tobytes(),
        np.asarray(rewards, dtype=_F4).tobytes(),
        np.asarray(signals, dtype=_F4).tobytes(),
        # NumPy stores a bool as one byte, 0 or 1: a packed bool's varint.
        np.asarray(terminated, dtype=bool).tobytes(),
        np.asarray(truncated, dtype=bool).tobytes(),
    )
    for number, payload in enumerate(payloads, 1):
        if payload:
            parts += (_TAGS[number], _varint(len(payload)), payload)
    return b"".join(parts)


def decode_step_request(data, fallback):
    """The `actions` of a serialized `StepRequest`, float32. `fallback(data)` parses what is
    not one packed field 1 (protobuf's `StepRequest.FromString`)."""
    if not data:
        return np.zeros(0, dtype=np.float32)
    if data[0] == 0x0A:
        n, shift, i = 0, 0, 1
        while i < len(data) and i < 11:
            b = data[i]
            n |= (b & 0x7F) << shift
            i += 1
            if b < 0x80:
                if i + n == len(data) and n % 4 == 0:
                    return np.frombuffer(data, dtype="<f4", offset=i).astype(np.float32)
                break
            shift += 7
    actions = fallback(data).actions
    return np.fromiter(actions, dtype=np.float32, count=len(actions))
