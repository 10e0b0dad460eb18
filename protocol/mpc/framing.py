"""Binary wire format for party-to-party and client messages (no pickle).

A frame is a fixed 88-byte little-endian header followed by the raw bytes of
one array.  The receiver validates every header field and the payload size
before allocating, then copies the payload exactly once into a new tensor.

Header layout (offset: field):
  0  magic b"PS" | 2 version u8 | 3 dtype code u8 | 4 ndim u8 | 5 sender u8
  6  receiver u8 | 7 flags u8 (0) | 8 session id (16 bytes) | 24 sequence u64
  32 op label (16 bytes ASCII, NUL padded) | 48 shape (8 x u32) | 80 payload length u64
"""

from __future__ import annotations

import math
import struct

import numpy as np
import torch

from protocol.mpc.errors import FrameError

MAGIC = b"PS"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<2sBBBBBB16sQ16s8IQ")
HEADER_BYTES = HEADER.size  # 88
MAX_DIMS = 8
LABEL_BYTES = 16
SESSION_ID_BYTES = 16

MAX_PAYLOAD_BYTES = 1 << 30
"""1 GiB: larger than any single message of GPT-2 base inference (the largest,
an LM-head output of 32 x 50257 int64, is ~13 MB); anything bigger is refused
before allocation.  It is also the party sessions' zenoh max_message_size
(protocol.net.zenoh_config: one limit for all of a session's links; a daemon's
batch may hold up to 256 requests, whose largest frame is not measured); a UAV's requests are bounded far
tighter (protocol.net.messages.request_bytes_bound, parties.daemon)."""

DTYPE_CODES: dict[torch.dtype, int] = {torch.int64: 1, torch.uint8: 2}
CODE_DTYPES = {code: dtype for dtype, code in DTYPE_CODES.items()}
_NP_DTYPES = {1: np.dtype("<i8"), 2: np.dtype("u1")}


_LABEL_CACHE: dict[str, bytes] = {}
_LABEL_CACHE_MAX = 4096
"""Distinct op labels kept encoded (the engine uses a few dozen; the bound only guards against misuse)."""
_NO_DIMS = (0,) * MAX_DIMS
_MAX_DIM = (1 << 32) - 1


def _label_bytes(label: str) -> bytes:
    """The label's 16-byte wire field, memoised: every frame of a round encodes and checks it."""
    raw = _LABEL_CACHE.get(label)
    if raw is None:
        raw = label.encode("ascii", "replace")[:LABEL_BYTES].ljust(LABEL_BYTES, b"\0")
        if len(_LABEL_CACHE) < _LABEL_CACHE_MAX:
            _LABEL_CACHE[label] = raw
    return raw


def encode_frame(
    tensor: torch.Tensor, *, session_id: bytes, seq: int, sender: int, receiver: int, label: str
) -> bytes:
    """Serialise one tensor into a frame (header and payload copied once, into the returned bytes)."""
    code = DTYPE_CODES.get(tensor.dtype)
    if code is None:
        raise FrameError(f"unsupported dtype on the wire: {tensor.dtype}")
    shape = tensor.shape
    ndim = len(shape)
    if ndim > MAX_DIMS:
        raise FrameError(f"at most {MAX_DIMS} dimensions on the wire, got {ndim}")
    if len(session_id) != SESSION_ID_BYTES:
        raise FrameError("session id must be 16 bytes")
    if ndim and max(shape) > _MAX_DIM:
        raise FrameError("dimension too large for the wire format")
    array = tensor.detach().contiguous().numpy()
    nbytes = array.nbytes
    if nbytes > MAX_PAYLOAD_BYTES:
        raise FrameError(f"payload of {nbytes} bytes exceeds the {MAX_PAYLOAD_BYTES}-byte limit")
    header = HEADER.pack(
        MAGIC, PROTOCOL_VERSION, code, ndim, sender, receiver, 0, session_id, seq, _label_bytes(label),
        *shape, *_NO_DIMS[ndim:], nbytes,
    )
    if not nbytes:
        return header
    return b"".join((header, array.reshape(-1).view(np.uint8)))


def decode_frame(
    frame: bytes | bytearray | memoryview,
    *,
    session_id: bytes,
    seq: int,
    sender: int,
    receiver: int,
    label: str,
    shape: tuple[int, ...] | None,
    dtype: torch.dtype,
) -> torch.Tensor:
    """Validate a frame against what the protocol expects and return its tensor.

    Raises FrameError naming the first field that does not match.
    """
    if len(frame) < HEADER_BYTES:
        raise FrameError(f"truncated frame: {len(frame)} bytes, header needs {HEADER_BYTES}")
    fields = HEADER.unpack_from(frame, 0)
    magic, version, dcode, ndim, f_sender, f_receiver, flags, f_session, f_seq, f_label = fields[:10]
    dims = fields[10 : 10 + MAX_DIMS]
    length = fields[10 + MAX_DIMS]
    if magic != MAGIC:
        raise FrameError("bad magic: not a PrivLLMSwarm frame")
    if version != PROTOCOL_VERSION:
        raise FrameError(f"protocol version {version} not supported (expected {PROTOCOL_VERSION})")
    if flags != 0:
        raise FrameError("unknown frame flags")
    f_dtype = CODE_DTYPES.get(dcode)
    if f_dtype is None:
        raise FrameError(f"unknown dtype code {dcode}")
    if f_dtype != dtype:
        raise FrameError(f"dtype mismatch: expected {dtype}, frame has {f_dtype}")
    if ndim > MAX_DIMS or dims[ndim:] != _NO_DIMS[ndim:]:
        raise FrameError("malformed shape field")
    if f_sender != sender or f_receiver != receiver:
        raise FrameError(
            f"frame addressed {f_sender}->{f_receiver}, expected {sender}->{receiver}"
        )
    if f_session != session_id:
        raise FrameError("frame belongs to a different session")
    if f_seq != seq:
        raise FrameError(f"sequence number {f_seq}, expected {seq} (replayed, lost or reordered frame)")
    if f_label != _label_bytes(label):
        got = f_label.rstrip(b"\0").decode("ascii", "replace")
        raise FrameError(f"op label '{got}', expected '{label}' (parties out of step)")
    f_shape = dims[:ndim]
    if shape is not None and f_shape != shape and f_shape != tuple(shape):
        raise FrameError(f"shape {f_shape}, expected {tuple(shape)}")
    np_dtype = _NP_DTYPES[dcode]
    expected_len = math.prod(f_shape) * np_dtype.itemsize  # Python ints: no overflow
    if length != expected_len or length > MAX_PAYLOAD_BYTES:
        raise FrameError(f"payload length field {length} does not match shape {f_shape}")
    if len(frame) - HEADER_BYTES != length:
        raise FrameError(f"frame carries {len(frame) - HEADER_BYTES} payload bytes, header says {length}")
    array = np.frombuffer(frame, dtype=np_dtype, count=expected_len // np_dtype.itemsize, offset=HEADER_BYTES)
    return torch.from_numpy(array.reshape(f_shape).copy())
