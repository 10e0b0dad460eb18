"""Wire format (protocol.mpc.framing): round trips, every validation, and a fuzz test."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest
import torch

from protocol.mpc import framing
from protocol.mpc.errors import FrameError
from protocol.mpc.framing import HEADER, HEADER_BYTES, decode_frame, encode_frame

SID = bytes(range(16))
OTHER_SID = bytes(range(1, 17))
META = {"session_id": SID, "seq": 7, "sender": 1, "receiver": 2, "label": "reshare"}

# field indices in HEADER.unpack(...) output
F_MAGIC, F_VERSION, F_DTYPE, F_NDIM, F_SENDER, F_RECEIVER, F_FLAGS, F_SESSION, F_SEQ, F_LABEL = range(10)
F_DIMS = 10
F_LENGTH = 18


def frame_of(t: torch.Tensor, **over) -> bytes:
    return encode_frame(t, **{**META, **over})


def decode(frame, shape, dtype, **over):
    return decode_frame(frame, **{**META, **over}, shape=shape, dtype=dtype)


def patch(frame: bytes, **fields) -> bytes:
    """Rewrite header fields of a valid frame (payload kept)."""
    vals = list(HEADER.unpack_from(frame, 0))
    for name, value in fields.items():
        if name == "dims":
            vals[F_DIMS : F_DIMS + 8] = list(value) + [0] * (8 - len(value))
        else:
            vals[globals()["F_" + name.upper()]] = value
    return HEADER.pack(*vals) + frame[HEADER_BYTES:]


def test_header_size():
    assert HEADER_BYTES == 88 == HEADER.size


SHAPES = [(), (0,), (1,), (5,), (3, 4), (2, 0, 3), (2, 3, 4, 5), (1, 2, 1, 2, 1, 2, 1, 2)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [torch.int64, torch.uint8])
def test_round_trip(shape, dtype):
    g = torch.Generator().manual_seed(3)
    if dtype == torch.int64:
        t = torch.randint(-(1 << 63), (1 << 63) - 1, shape, generator=g, dtype=torch.int64)
    else:
        t = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    f = frame_of(t)
    assert isinstance(f, bytes)
    assert len(f) == HEADER_BYTES + t.numel() * t.element_size()
    for blob in (f, bytearray(f), memoryview(f)):
        back = decode(blob, shape, dtype)
        assert back.dtype == dtype and tuple(back.shape) == shape
        assert torch.equal(back, t)
    assert torch.equal(decode(f, None, dtype), t)  # shape taken from the frame


def test_round_trip_extremes_and_non_contiguous():
    t = torch.tensor([[-(1 << 63), (1 << 63) - 1, 0], [-1, 1, 12345]], dtype=torch.int64).T  # non-contiguous
    back = decode(frame_of(t), (3, 2), torch.int64)
    assert torch.equal(back, t)
    # payload is little-endian int64
    f = frame_of(torch.tensor([1, -2], dtype=torch.int64))
    assert f[HEADER_BYTES:] == struct.pack("<qq", 1, -2)


def test_decoded_tensor_owns_its_memory():
    f = bytearray(frame_of(torch.arange(4, dtype=torch.int64)))
    back = decode(f, (4,), torch.int64)
    f[HEADER_BYTES:] = bytes(len(f) - HEADER_BYTES)
    assert back.tolist() == [0, 1, 2, 3]


def test_header_fields_layout():
    f = frame_of(torch.zeros((2, 3), dtype=torch.uint8))
    assert f[:2] == b"PS"
    assert f[2] == framing.PROTOCOL_VERSION
    assert (f[5], f[6]) == (1, 2)
    assert f[8:24] == SID
    assert struct.unpack_from("<Q", f, 24)[0] == 7
    assert f[32:48] == b"reshare".ljust(16, b"\0")
    assert struct.unpack_from("<8I", f, 48) == (2, 3, 0, 0, 0, 0, 0, 0)
    assert struct.unpack_from("<Q", f, 80)[0] == 6


# -- encode-side validation ------------------------------------------------------
def test_encode_rejects_unsupported_dtype():
    with pytest.raises(FrameError, match="dtype"):
        frame_of(torch.zeros(3, dtype=torch.float32))


def test_encode_rejects_too_many_dims():
    with pytest.raises(FrameError, match="dimensions"):
        frame_of(torch.zeros((1,) * 9, dtype=torch.uint8))


def test_encode_rejects_bad_session_id():
    with pytest.raises(FrameError, match="session"):
        frame_of(torch.zeros(3, dtype=torch.uint8), session_id=b"short")


# -- decode-side validation: each field --------------------------------------------
T = torch.arange(6, dtype=torch.int64).reshape(2, 3)
GOOD = encode_frame(T, **META)


def test_good_frame_decodes():
    assert torch.equal(decode(GOOD, (2, 3), torch.int64), T)


@pytest.mark.parametrize("cut", [0, 1, 10, HEADER_BYTES - 1])
def test_truncated_header(cut):
    with pytest.raises(FrameError, match="truncated frame"):
        decode(GOOD[:cut], (2, 3), torch.int64)


@pytest.mark.parametrize("cut", [HEADER_BYTES, HEADER_BYTES + 1, len(GOOD) - 1])
def test_truncated_payload(cut):
    with pytest.raises(FrameError, match="payload bytes"):
        decode(GOOD[:cut], (2, 3), torch.int64)


def test_extra_payload_bytes():
    with pytest.raises(FrameError, match="payload bytes"):
        decode(GOOD + b"\0", (2, 3), torch.int64)


def test_bad_magic():
    with pytest.raises(FrameError, match="bad magic"):
        decode(b"XS" + GOOD[2:], (2, 3), torch.int64)


@pytest.mark.parametrize("version", [0, 2, 255])
def test_wrong_version(version):
    with pytest.raises(FrameError, match="version"):
        decode(patch(GOOD, version=version), (2, 3), torch.int64)


def test_unknown_flags():
    with pytest.raises(FrameError, match="flags"):
        decode(patch(GOOD, flags=1), (2, 3), torch.int64)


def test_wrong_session():
    with pytest.raises(FrameError, match="different session"):
        decode(GOOD, (2, 3), torch.int64, session_id=OTHER_SID)


@pytest.mark.parametrize("expected_seq", [6, 8, 0])
def test_wrong_sequence_replay_or_gap(expected_seq):
    with pytest.raises(FrameError, match="sequence number 7"):
        decode(GOOD, (2, 3), torch.int64, seq=expected_seq)


def test_replayed_frame_rejected_at_next_sequence():
    first = frame_of(T, seq=0)
    decode(first, (2, 3), torch.int64, seq=0)
    with pytest.raises(FrameError, match="replayed"):
        decode(first, (2, 3), torch.int64, seq=1)


@pytest.mark.parametrize("over", [{"sender": 0}, {"receiver": 0}, {"sender": 2, "receiver": 1}])
def test_wrong_sender_or_receiver(over):
    with pytest.raises(FrameError, match="addressed 1->2"):
        decode(GOOD, (2, 3), torch.int64, **over)


@pytest.mark.parametrize("label", ["trunc", "reshar", "reshare2", ""])
def test_wrong_label(label):
    with pytest.raises(FrameError, match="op label 'reshare'"):
        decode(GOOD, (2, 3), torch.int64, label=label)


@pytest.mark.parametrize("shape", [(3, 2), (6,), (2, 3, 1), (1, 2, 3), ()])
def test_shape_mismatch(shape):
    with pytest.raises(FrameError, match="shape"):
        decode(GOOD, shape, torch.int64)


def test_dtype_mismatch():
    with pytest.raises(FrameError, match="dtype mismatch"):
        decode(GOOD, (2, 3), torch.uint8)
    with pytest.raises(FrameError, match="dtype mismatch"):
        decode(frame_of(torch.zeros(4, dtype=torch.uint8)), (4,), torch.int64)


@pytest.mark.parametrize("code", [0, 3, 255])
def test_unknown_dtype_code(code):
    with pytest.raises(FrameError, match="unknown dtype code"):
        decode(patch(GOOD, dtype=code), (2, 3), torch.int64)


@pytest.mark.parametrize("fields", [{"ndim": 9}, {"ndim": 255}, {"ndim": 1}, {"dims": (2, 3, 0, 0, 0, 0, 0, 5)}])
def test_malformed_shape_field(fields):
    with pytest.raises(FrameError, match="malformed shape"):
        decode(patch(GOOD, **fields), None, torch.int64)


@pytest.mark.parametrize("length", [0, 8, 47, 49, 96])
def test_payload_length_field_lies(length):
    # the header's length field disagrees with its shape (payload itself unchanged)
    with pytest.raises(FrameError, match="payload length field"):
        decode(patch(GOOD, length=length), (2, 3), torch.int64)


def test_header_shape_lies_about_payload():
    # shape and length agree with each other, not with the bytes carried
    lie = patch(GOOD, dims=(2, 4), length=64)
    with pytest.raises(FrameError, match="payload bytes"):
        decode(lie, None, torch.int64)


@pytest.mark.parametrize("length", [framing.MAX_PAYLOAD_BYTES + 8, 1 << 40, (1 << 64) - 1])
def test_oversized_length_field(length):
    with pytest.raises(FrameError, match="length"):
        decode(patch(GOOD, length=length), (2, 3), torch.int64)


def test_oversized_but_consistent_header_refused_before_allocation():
    # 2^31 int64 elements = 16 GiB: shape and length agree, over the 1 GiB limit
    huge = patch(GOOD, ndim=1, dims=(1 << 31,), length=1 << 34)[:HEADER_BYTES]
    with pytest.raises(FrameError, match="length"):
        decode(huge, None, torch.int64)
    with pytest.raises(FrameError, match="length"):
        decode(huge, (1 << 31,), torch.int64)


def test_shape_whose_element_count_overflows_int64_is_rejected():
    # (2^16)^4 = 2^64 elements: the element count must not wrap around to 0 and let
    # an 88-byte frame claim a 2^64-element tensor.  Must be a FrameError.
    frame = patch(frame_of(torch.zeros(0, dtype=torch.uint8)), ndim=4, dims=(1 << 16,) * 4, length=0)
    with pytest.raises(FrameError):
        decode(frame, None, torch.uint8)


# -- fuzz ---------------------------------------------------------------------------
def _mutate(rnd: random.Random, base: bytes) -> bytes:
    kind = rnd.randrange(6)
    b = bytearray(base)
    if kind == 0:  # bit flips
        for _ in range(rnd.randint(1, 4)):
            pos = rnd.randrange(len(b))
            b[pos] ^= 1 << rnd.randrange(8)
        return bytes(b)
    if kind == 1:  # truncation
        return bytes(b[: rnd.randrange(len(b) + 1)])
    if kind == 2:  # random bytes of random length
        return rnd.randbytes(rnd.choice([0, 1, 50, 87, 88, 89, 100, 136, 300]))
    if kind == 3:  # random header bytes overwritten
        for _ in range(rnd.randint(1, 6)):
            b[rnd.randrange(HEADER_BYTES)] = rnd.randrange(256)
        return bytes(b)
    if kind == 4:  # random values in header fields (keeps the frame well-formed-ish)
        vals = list(HEADER.unpack_from(base, 0))
        idx = rnd.choice([F_DTYPE, F_NDIM, F_SEQ, F_LENGTH] + list(range(F_DIMS, F_DIMS + 8)))
        if idx in (F_DTYPE, F_NDIM):
            vals[idx] = rnd.choice([0, 1, 2, 3, 8, 9, 255])
        elif idx >= F_DIMS and idx < F_DIMS + 8:
            vals[idx] = rnd.choice([0, 1, 2, 3, 6, 255, 1 << 16, (1 << 32) - 1])
        else:
            vals[idx] = rnd.choice([0, 1, 48, (1 << 63), (1 << 64) - 1, rnd.getrandbits(64)])
        return HEADER.pack(*vals) + base[HEADER_BYTES:]
    # appended / inserted garbage
    pos = rnd.randrange(len(b) + 1)
    return bytes(b[:pos] + rnd.randbytes(rnd.randint(1, 16)) + b[pos:])


def test_fuzz_decode_only_raises_frame_error():
    rnd = random.Random(12345)
    bases = [
        (encode_frame(T, **META), (2, 3), torch.int64),
        (encode_frame(torch.arange(5, dtype=torch.uint8), **META), (5,), torch.uint8),
        (encode_frame(torch.zeros((), dtype=torch.int64), **META), (), torch.int64),
        (encode_frame(torch.zeros((0, 4), dtype=torch.uint8), **META), (0, 4), torch.uint8),
    ]
    outcomes = {"ok": 0, "FrameError": 0}
    for i in range(10_000):
        base, shape, dtype = bases[i % len(bases)]
        frame = _mutate(rnd, base)
        want_shape = shape if rnd.random() < 0.5 else None
        want_dtype = dtype if rnd.random() < 0.9 else rnd.choice([torch.int64, torch.uint8])
        try:
            out = decode_frame(frame, **META, shape=want_shape, dtype=want_dtype)
        except FrameError:
            outcomes["FrameError"] += 1
            continue
        except Exception as exc:  # pragma: no cover - this is the failure being tested for
            pytest.fail(f"decode_frame raised {type(exc).__name__}: {exc} on frame {frame[:96].hex()}")
        # anything accepted must be exactly consistent with its header and length
        outcomes["ok"] += 1
        assert out.dtype == want_dtype
        assert len(frame) == HEADER_BYTES + out.numel() * out.element_size()
        assert np.frombuffer(frame, dtype=np.uint8, offset=HEADER_BYTES).tobytes() == out.numpy().tobytes()
    print(outcomes)
    assert outcomes["FrameError"] > 5_000 and outcomes["ok"] > 200, outcomes
