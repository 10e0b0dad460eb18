"""Client <-> party messages: requests carrying input shares, results, errors.

No pickle: a message is a magic tag, a length-prefixed UTF-8 JSON header that a
pydantic model validates (types, sizes, names), then zero or more frames in the
engine's binary frame format (`protocol.mpc.framing`), each checked against the
header before use.

  request  = b"PSRQ" | u8 version | u32 json length | JSON RequestHeader | frames
  result   = b"PSRS" | u8 version | u32 json length | JSON ResultHeader  | frames
  error    = b"PSER" | u8 version | u32 json length | JSON ErrorReport

The public part of a request (program, params, input shapes) is identical at
all three parties and is what they schedule on; the seeds and the full
component differ per party and never leave the party they were sent to.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from typing import Annotated, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protocol.mpc import framing, io
from protocol.mpc.errors import FrameError
from protocol.mpc.io import ClientInput
from protocol.mpc.prg import KEY_BYTES

MESSAGE_VERSION = 1
MAX_HEADER_BYTES = 64 * 1024
"""A request's JSON header (public metadata only) is small; anything larger is refused."""

MAX_INPUT_ELEMENTS = 1 << 24
"""16 Mi elements per input tensor (128 MiB of int64): far above a 1024-token one-hot
prompt over GPT-2's vocabulary is not needed online; a bound keeps allocation safe."""

MAX_INPUTS = 16
RING_ELEMENT_BYTES = 8
"""An int64 element of a ring ("ring") input's full component."""
CLIENT_SENDER = 255  # frame sender id of an outside client
_PREFIX = struct.Struct("<4sBI")
_NAME = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")

Scalar = int | float | str | bool


class InputSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: Annotated[str, Field(max_length=64)]
    shape: Annotated[list[Annotated[int, Field(ge=0, le=1 << 24)]], Field(max_length=framing.MAX_DIMS)]
    frac: Annotated[int, Field(ge=0, le=40)]
    # "ring": an additive share over Z_2^64 (full component: int64, the input's shape); "bits": XOR-shared
    # 0/1 values (full component: bit-packed uint8, io.packed_bytes(shape) bytes), converted by the parties.
    kind: Literal["ring", "bits"] = "ring"

    @field_validator("shape")
    @classmethod
    def _bounded(cls, shape: list[int]) -> list[int]:
        n = 1
        for d in shape:
            n *= d
        if n > MAX_INPUT_ELEMENTS:
            raise ValueError(f"input has {n} elements, at most {MAX_INPUT_ELEMENTS} allowed")
        return shape


class PartyInputPart(BaseModel):
    """The per-party part of one input: hex seeds per component, and which component comes in full."""

    model_config = ConfigDict(extra="forbid")
    seeds: dict[int, Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]]
    full_component: int | None


class RequestHeader(BaseModel):
    model_config = ConfigDict(extra="forbid")
    deployment: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")]
    client: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")]
    request_id: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]
    program: str
    params: dict[Annotated[str, Field(max_length=64)], Scalar | list[Scalar]] = Field(default_factory=dict)
    inputs: Annotated[list[InputSpec], Field(max_length=MAX_INPUTS)]
    parts: Annotated[list[PartyInputPart], Field(max_length=MAX_INPUTS)]

    @field_validator("program")
    @classmethod
    def _program_name(cls, name: str) -> str:
        if not _NAME.match(name):
            raise ValueError("program names are lowercase [a-z0-9._-], at most 64 characters")
        return name

    def public_digest(self) -> str:
        """Hash of what all parties must agree on (not the per-party seeds)."""
        public = {
            "deployment": self.deployment,
            "client": self.client,
            "request_id": self.request_id,
            "program": self.program,
            "params": self.params,
            "inputs": [spec.model_dump() for spec in self.inputs],
        }
        return hashlib.sha256(json.dumps(public, sort_keys=True).encode()).hexdigest()


class ResultHeader(BaseModel):
    model_config = ConfigDict(extra="forbid")
    request_id: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]
    party: Annotated[int, Field(ge=0, le=2)]
    outputs: Annotated[list[InputSpec], Field(max_length=MAX_INPUTS)]


class ErrorReport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    request_id: Annotated[str, Field(max_length=64)]
    party: Annotated[int, Field(ge=-1, le=2)]
    reason: Annotated[str, Field(max_length=500)]


class MessageError(FrameError):
    """A client or party message failed validation."""


def request_bytes_bound(payload_bytes: list[int]) -> int:
    """The largest request message whose full components carry these payload sizes (bytes, one per frame): the
    prefix, the largest JSON header allowed (MAX_HEADER_BYTES) and one frame header per component.

    A party daemon refuses a request longer than the bound of the largest request it serves before decoding
    it (parties.daemon): e.g. for gpt2.generate on the shipped model (128 positions, 2048-token vocabulary)
    the prompt is a bit-packed [1, 128, 2048] one-hot, 32 KiB, so the bound is 9 + 64 KiB + 88 + 32 KiB.
    """
    return _PREFIX.size + MAX_HEADER_BYTES + sum(framing.HEADER_BYTES + n for n in payload_bytes)


def bits_bytes(shape) -> int:
    """Payload bytes of a boolean ("bits") input of `shape` (bit-packed, as the client sends it)."""
    return io.packed_bytes(shape)


def _pack(tag: bytes, header: BaseModel, frames: list[bytes]) -> bytes:
    body = header.model_dump_json().encode()
    return _PREFIX.pack(tag, MESSAGE_VERSION, len(body)) + body + b"".join(frames)


def _unpack(tag: bytes, data: bytes | bytearray | memoryview, model: type[BaseModel]):
    if len(data) < _PREFIX.size:
        raise MessageError("truncated message")
    got_tag, version, length = _PREFIX.unpack_from(data, 0)
    if got_tag != tag:
        raise MessageError(f"unexpected message type {got_tag!r}, expected {tag!r}")
    if version != MESSAGE_VERSION:
        raise MessageError(f"message version {version} not supported")
    if length > MAX_HEADER_BYTES or _PREFIX.size + length > len(data):
        raise MessageError("message header length out of bounds")
    raw = bytes(data[_PREFIX.size : _PREFIX.size + length])
    try:
        header = model.model_validate_json(raw)
    except ValidationError as exc:
        raise MessageError(f"invalid message header: {exc.error_count()} problem(s), first: "
                           f"{exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}") from None
    return header, memoryview(data)[_PREFIX.size + length :]


def _split_frames(rest: memoryview, count: int) -> list[memoryview]:
    frames, pos = [], 0
    for _ in range(count):
        if len(rest) - pos < framing.HEADER_BYTES:
            raise MessageError("message ends before an expected frame")
        length = struct.unpack_from("<Q", rest, pos + framing.HEADER_BYTES - 8)[0]
        if length > framing.MAX_PAYLOAD_BYTES or pos + framing.HEADER_BYTES + length > len(rest):
            raise MessageError("frame length out of bounds")
        end = pos + framing.HEADER_BYTES + length
        frames.append(rest[pos:end])
        pos = end
    if pos != len(rest):
        raise MessageError("trailing bytes after the last frame")
    return frames


# -- requests ---------------------------------------------------------------------
def encode_request(
    *, deployment: str, client: str, request_id: bytes, program: str, params: dict,
    inputs: list[tuple[str, list[ClientInput]]], party: int,
) -> bytes:
    """The request message for `party`, from each input's three ClientInput parts."""
    specs, parts, frames = [], [], []
    for name, per_party in inputs:
        msg = per_party[party]
        specs.append(InputSpec(name=name, shape=list(msg.shape), frac=msg.frac, kind=msg.kind))
        parts.append(PartyInputPart(
            seeds={c: s.hex() for c, s in msg.seeds.items()},
            full_component=None if msg.component is None else msg.component[0],
        ))
        if msg.component is not None:
            frames.append(framing.encode_frame(
                msg.component[1], session_id=request_id, seq=len(frames), sender=CLIENT_SENDER,
                receiver=party, label="input"))
    header = RequestHeader(deployment=deployment, client=client, request_id=request_id.hex(), program=program,
                           params=params, inputs=specs, parts=parts)
    return _pack(b"PSRQ", header, frames)


def decode_request(data: bytes, party: int) -> tuple[RequestHeader, list[ClientInput]]:
    """Validate a request addressed to `party`; returns the header and this party's inputs."""
    header, rest = _unpack(b"PSRQ", data, RequestHeader)
    if len(header.parts) != len(header.inputs):
        raise MessageError("request lists a different number of parts and inputs")
    n_frames = sum(1 for p in header.parts if p.full_component is not None)
    frames = _split_frames(rest, n_frames)
    request_id = bytes.fromhex(header.request_id)
    inputs, frame_idx = [], 0
    for idx, (spec, part) in enumerate(zip(header.inputs, header.parts, strict=True)):
        seeds = {int(c): bytes.fromhex(s) for c, s in part.seeds.items()}
        comps = set(seeds) | ({part.full_component} if part.full_component is not None else set())
        own = io.own_upload_components(party, spec.kind)
        if comps != own or (part.full_component is not None and part.full_component in seeds):
            raise MessageError(f"input '{spec.name}' does not carry exactly this party's two components")
        if any(len(s) != KEY_BYTES for s in seeds.values()):
            raise MessageError("malformed seed")
        if spec.kind == "bits" and spec.frac != 0:
            raise MessageError(f"boolean input '{spec.name}' must have frac 0")
        component = None
        if part.full_component is not None:
            if spec.kind == "bits":
                shape, dtype = (io.packed_bytes(spec.shape),), torch.uint8
            else:
                shape, dtype = tuple(spec.shape), torch.int64
            tensor = framing.decode_frame(
                frames[frame_idx], session_id=request_id, seq=frame_idx, sender=CLIENT_SENDER, receiver=party,
                label="input", shape=shape, dtype=dtype)
            component = (part.full_component, tensor)
            frame_idx += 1
        inputs.append(ClientInput(idx, tuple(spec.shape), spec.frac, seeds, component, spec.kind))
    return header, inputs


# -- results and errors ------------------------------------------------------------------
def encode_result(request_id: bytes, party: int, outputs: list[tuple[str, torch.Tensor, int]]) -> bytes:
    specs = [InputSpec(name=n, shape=list(t.shape), frac=f) for n, t, f in outputs]
    frames = [framing.encode_frame(t, session_id=request_id, seq=k, sender=party, receiver=CLIENT_SENDER,
                                   label="output") for k, (_, t, _) in enumerate(outputs)]
    return _pack(b"PSRS", ResultHeader(request_id=request_id.hex(), party=party, outputs=specs), frames)


def decode_result(data: bytes, request_id: bytes, party: int) -> list[tuple[str, torch.Tensor, int]]:
    header, rest = _unpack(b"PSRS", data, ResultHeader)
    if header.request_id != request_id.hex() or header.party != party:
        raise MessageError("result is for another request or from another party")
    frames = _split_frames(rest, len(header.outputs))
    return [
        (spec.name, framing.decode_frame(f, session_id=request_id, seq=k, sender=party, receiver=CLIENT_SENDER,
                                         label="output", shape=tuple(spec.shape), dtype=torch.int64), spec.frac)
        for k, (spec, f) in enumerate(zip(header.outputs, frames, strict=True))
    ]


def encode_error(request_id: str, party: int, reason: str) -> bytes:
    return _pack(b"PSER", ErrorReport(request_id=request_id[:64], party=party, reason=reason[:500]), [])


def decode_error(data: bytes) -> ErrorReport:
    header, rest = _unpack(b"PSER", data, ErrorReport)
    if len(rest):
        raise MessageError("trailing bytes after an error report")
    return header
