"""Camera frames between the simulator and the UAV nodes: what a frame holds, a fixed binary format and the Zenoh link.

A frame is a 28-byte header then the raw RGB (height x width x 3) and segmentation (height x width) bytes: no
pickle, no self-describing object format, every field checked against fixed limits before a byte is used. Each
UAV's frames go on their own key expression (`camera_key`); a node subscribes to its own key only and refuses a
frame that names another UAV.

The link is a Zenoh peer session over plain TCP: the simulator listens, the nodes dial. Frames are sensor data of
the simulated airframe, the stand-in for a camera on the vehicle's own bus (as MAVLink telemetry is); nothing
secret-shared or derived from shares travels here.  Run it on loopback or a private network, as the MAVLink ports.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

MAX_CAMERA_PIXELS = 640 * 480  # the largest frame the wire format accepts (VGA)
CENTRE_PATCH_FRACTION = 0.1  # the central patch that must agree with the centre pixel: 10 x 8 pixels at 96 x 72


class SegClass(IntEnum):
    """What a segmentation pixel shows (uint8 on the wire)."""

    NONE = 0  # sky: no geom
    GROUND = 1
    BUILDING = 2
    GROUND_VEHICLE = 3
    AIRCRAFT = 4
    UAV = 5


SEG_CLASS_COUNT = len(SegClass)


@dataclass(frozen=True)
class CameraFrame:
    """One UAV's view at one simulated instant."""

    uav: int
    t_sim: float  # simulated seconds
    rgb: np.ndarray  # (height, width, 3) uint8
    seg: np.ndarray  # (height, width) uint8 SegClass values
    centre_depth_m: float = float("inf")  # depth of the centre pixel (along the optical axis); inf: nothing

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


MAGIC = b"PSCF"  # PrivLLMSwarm camera frame
VERSION = 1
_HEADER = struct.Struct("<4sBBHHHdd")  # magic, version, reserved (0), uav, width, height, sim time, centre depth
HEADER_BYTES = _HEADER.size
MAX_FRAME_BYTES = HEADER_BYTES + 4 * MAX_CAMERA_PIXELS  # RGB (3 bytes) + label (1 byte) per pixel
MAX_UAVS = 64  # uav_node.language.mission_state's swarm limit
KEY_PREFIX = "privswarm/sim/camera"
DEFAULT_CAMERA_HZ = 2.0  # a low rate, as the issue asks: enough for a 1 s decision period, ~12 ms of render each
MAX_CAMERA_HZ = 30.0
CONNECT_RETRY_MS = (200, 1000)  # a node dialling a simulator that is not up yet: first and longest retry gap


class CameraFrameError(ValueError):
    """A camera message that is not a well-formed frame for this UAV (the message says which check failed)."""


def camera_key(uav: int) -> str:
    return f"{KEY_PREFIX}/uav-{int(uav)}"


def encode_frame(frame: CameraFrame) -> bytes:
    rgb, seg = frame.rgb, frame.seg
    h, w = seg.shape
    if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8 or seg.dtype != np.uint8:
        raise CameraFrameError("a frame is uint8 RGB (h, w, 3) and uint8 segmentation (h, w) of the same size")
    header = _HEADER.pack(MAGIC, VERSION, 0, frame.uav, w, h, frame.t_sim, frame.centre_depth_m)
    return header + np.ascontiguousarray(rgb).tobytes() + np.ascontiguousarray(seg).tobytes()


def decode_frame(payload: bytes, expected_uav: int) -> CameraFrame:
    """Check and decode one frame addressed to `expected_uav`; CameraFrameError on anything else."""
    if len(payload) < HEADER_BYTES:
        raise CameraFrameError(f"camera message of {len(payload)} bytes is shorter than the header")
    magic, version, reserved, uav, w, h, t_sim, depth = _HEADER.unpack_from(payload)
    if magic != MAGIC or version != VERSION or reserved != 0:
        raise CameraFrameError("not a camera frame of this version")
    if uav != expected_uav or uav >= MAX_UAVS:
        raise CameraFrameError(f"camera frame of uav-{uav} on uav-{expected_uav}'s feed")
    if not (1 <= w and 1 <= h and w * h <= MAX_CAMERA_PIXELS):
        raise CameraFrameError(f"camera frame {w}x{h} outside 1..{MAX_CAMERA_PIXELS} pixels")
    if not (math.isfinite(t_sim) and t_sim >= 0.0):
        raise CameraFrameError("camera frame time is not a finite simulated time")
    if not depth >= 0.0:  # also refuses NaN; +inf (nothing on the axis) is allowed
        raise CameraFrameError("camera frame centre depth is negative or not a number")
    if len(payload) != HEADER_BYTES + 4 * w * h:
        raise CameraFrameError(f"camera frame {w}x{h} needs {HEADER_BYTES + 4 * w * h} bytes, got {len(payload)}")
    body = np.frombuffer(payload, dtype=np.uint8, offset=HEADER_BYTES)
    rgb = body[:3 * w * h].reshape(h, w, 3).copy()
    seg = body[3 * w * h:].reshape(h, w).copy()
    if int(seg.max()) >= SEG_CLASS_COUNT:
        raise CameraFrameError("camera frame has segmentation labels outside the known classes")
    return CameraFrame(int(uav), float(t_sim), rgb, seg, float(depth))


def link_config(*, listen: str | None = None, connect: str | None = None):
    """The zenoh.Config of the camera link: a peer listening (simulator) or dialling (node) one tcp host:port."""
    import json

    import zenoh

    from protocol.net.zenoh_config import NodeSettings

    tcp = NodeSettings(insecure=True, name="camera link")  # for its host:port -> "tcp/host:port" check only
    doc = {
        "mode": "peer",
        "listen": {"endpoints": [tcp.endpoint(listen)] if listen else [], "exit_on_failure": True},
        "connect": {"endpoints": [tcp.endpoint(connect)] if connect else [], "timeout_ms": -1,
                    "exit_on_failure": False,
                    "retry": {"period_init_ms": CONNECT_RETRY_MS[0], "period_max_ms": CONNECT_RETRY_MS[1],
                              "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        # Nothing larger than the largest valid frame is even reassembled.
        "transport": {"link": {"rx": {"max_message_size": MAX_FRAME_BYTES}}},
    }
    return zenoh.Config.from_json5(json.dumps(doc))


def centre_class(seg: np.ndarray, fraction: float = CENTRE_PATCH_FRACTION) -> SegClass:
    """What the middle of a segmentation frame shows (the forward rangefinder's ray is the optical axis): the class
    of the centre pixel when the central patch (`fraction` of each side) agrees with it by majority, else NONE (an
    edge between two objects, or sky)."""
    h, w = seg.shape
    dh, dw = max(1, round(h * fraction / 2)), max(1, round(w * fraction / 2))
    patch = seg[h // 2 - dh:h // 2 + dh, w // 2 - dw:w // 2 + dw].ravel()
    counts = np.bincount(patch, minlength=SEG_CLASS_COUNT)[:SEG_CLASS_COUNT]
    centre = int(seg[h // 2, w // 2])
    return SegClass(centre) if 2 * counts[centre] > patch.size else SegClass.NONE
