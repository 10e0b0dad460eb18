"""The node's camera feed: the latest frame of its own forward camera, and what it tells the captioner.

The simulator publishes each UAV's frames on its own key (uav_node.links.camera_link); the feed subscribes to this
UAV's key only, checks every message (uav_node.links.camera_link.decode_frame), keeps the newest good frame and counts
the rest. The captioner's map can name a building the forward rangefinder hits, but not a mover: without the
camera an unidentified hit is taken for a crossing aircraft (uav_node.captioner). With a fresh frame, the
segmentation at the image centre (the ray is the optical axis) says whether it is a ground vehicle or an
aircraft, and the caption and the guard's obstacle estimate use that kind.

A ground vehicle's detour is narrower than a crossing aircraft's, so a wrong label lowers the guard's margin.
The camera is therefore believed only when it sees the same thing as the rangefinder: the centre pixel and most
of the patch round it show one mover class, the centre's depth matches the measured range (DEPTH_MATCH_M), and
the frame is at most about one frame period old (CAMERA_MAX_AGE_S).  The link itself is not authenticated (see
uav_node.links.camera_link): whoever controls the simulator's endpoint controls these labels.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Mapping

from uav_node.captioner import AHEAD_RAY
from uav_node.language.mission_state import ObstacleKind
from uav_node.links.camera_link import (
    CameraFrame,
    CameraFrameError,
    SegClass,
    camera_key,
    centre_class,
    decode_frame,
    link_config,
)
from uav_node.world.frames import CAMERA_POS_FLU, RANGEFINDER_ORIGIN_FLU

log = logging.getLogger(__name__)

CAMERA_MAX_AGE_S = 0.75  # one frame period at the default 2 Hz plus delivery (wall and vehicle seconds)
CAMERA_AHEAD_OF_RANGEFINDER_M = CAMERA_POS_FLU[0] - RANGEFINDER_ORIGIN_FLU[0]  # 0.30 m: depth = range - this
DEPTH_MATCH_M = 3.0  # the range and the centre depth of one object: a mover at 4 m/s moves this much in 0.75 s
# The segmentation classes that name a mover's kind (the map already names buildings, and the node filters its
# own swarm's UAVs out of the hits).
KIND_OF_CLASS = {SegClass.GROUND_VEHICLE: ObstacleKind.GROUND_VEHICLE,
                 SegClass.AIRCRAFT: ObstacleKind.CROSSING_AIRCRAFT}


class CameraFeed:
    """Subscribes to one UAV's frames over the camera link (dials the simulator at `address`, host:port)."""

    def __init__(self, address: str, uav_id: int) -> None:
        import zenoh

        self.uav_id = uav_id
        self._lock = threading.Lock()
        self._latest: CameraFrame | None = None
        self._latest_at = 0.0  # time.monotonic() of its arrival
        self.received = 0
        self.rejected = 0
        self.last_error: str | None = None
        self.session = zenoh.open(link_config(connect=address))
        try:
            self._sub = self.session.declare_subscriber(camera_key(uav_id), self._on_sample)
        except Exception:
            self.session.close()
            raise

    def _on_sample(self, sample) -> None:
        try:
            frame = decode_frame(bytes(sample.payload.to_bytes()), self.uav_id)
        except CameraFrameError as exc:
            with self._lock:
                self.rejected += 1
                first = self.last_error is None
                self.last_error = str(exc)
            if first:
                log.warning("uav-%d camera: frame refused: %s", self.uav_id, exc)
            return
        with self._lock:  # zenoh delivers one publisher's frames in order; a restarted simulator starts at t = 0
            self.received += 1
            self._latest, self._latest_at = frame, time.monotonic()

    def latest(self, now_t: float | None = None, max_age_s: float = CAMERA_MAX_AGE_S) -> CameraFrame | None:
        """The newest frame if it arrived at most `max_age_s` ago and, given `now_t` (the vehicle's clock in
        simulated seconds), was taken at most `max_age_s` before or after it; else None."""
        with self._lock:
            frame, at = self._latest, self._latest_at
        if frame is None or time.monotonic() - at > max_age_s:
            return None
        if now_t is not None and abs(now_t - frame.t_sim) > max_age_s:
            return None
        return frame

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()


def label_front_hit(hits: Mapping[str, object], frame: CameraFrame | None) -> dict:
    """The hits with the forward one's kind taken from the camera when the map and tracker left it unknown and
    the camera sees one mover where the rangefinder measured (see the module docstring)."""
    out = dict(hits)
    front = out.get(AHEAD_RAY)
    if frame is None or front is None or front.kind is not None:
        return out
    kind = KIND_OF_CLASS.get(centre_class(frame.seg))
    if kind is not None and abs(frame.centre_depth_m + CAMERA_AHEAD_OF_RANGEFINDER_M - front.distance_m) <= \
            DEPTH_MATCH_M:
        out[AHEAD_RAY] = dataclasses.replace(front, kind=kind)
    return out
