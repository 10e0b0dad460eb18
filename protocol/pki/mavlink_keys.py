"""MAVLink 2 signing keys of the deployment: one secret per UAV, beside the PKI in the key directory.

Layout (``privswarm keys init DIR`` writes it after the PKI; for a key directory made before,
``python -m protocol.pki.mavlink_keys DIR --uavs N`` adds the missing files)::

    DIR/mavlink/uav-0.key ... DIR/mavlink/uav-<N-1>.key      mode 0600
    DIR/swarm/swarm.key                                      mode 0600 (the swarm beacons' key,
                                                             `protocol.pki.swarm_key`; UAV nodes only)

Each file holds one line: a random passphrase of 43 URL-safe base64 characters (256 bits from
`secrets`).  The MAVLink secret key -- the 32 bytes the signature is computed with -- is the
SHA-256 of that passphrase (ASCII), which is how MAVProxy (``signing key PASSPHRASE``, or a
``~/.mavproxy/signing.keys`` line ``HOST:PORT PASSPHRASE``) and QGroundControl turn a
passphrase into a key, so a ground station can join a signed link with the same file.  The
vehicle (``scenarios.sim.mavlink_vehicle``) and its companion (``uav_node.links.mavlink_client``) both
load it with `load_mavlink_key`.

One key per vehicle, shared by that vehicle's autopilot, its companion and any ground station
allowed to command it: a leaked key compromises that vehicle's link only.  Keys are never
printed; `load_mavlink_key` refuses a file that its group or others can read or write.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from protocol.pki.deployment import read_private_text, write_private_file
from protocol.pki.swarm_key import create_swarm_key

MAVLINK_KEY_DIR = "mavlink"
KEY_BYTES = 32  # MAVLink 2 signing secret length
_PASSPHRASE_RE = re.compile(r"[A-Za-z0-9_-]{32,128}")


class MavlinkKeyError(Exception):
    """A MAVLink key file is missing, malformed or too widely readable."""


@dataclass(frozen=True)
class KeyFile:
    uav: int
    path: Path
    created: bool  # False: the file was already there and was kept


def key_path(key_dir: Path | str, uav: int) -> Path:
    """``<key_dir>/mavlink/uav-<uav>.key``."""
    if isinstance(uav, bool) or not isinstance(uav, int) or uav < 0:
        raise MavlinkKeyError(f"UAV index must be a non-negative integer, got {uav!r}")
    return Path(key_dir) / MAVLINK_KEY_DIR / f"uav-{uav}.key"


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte MAVLink secret of a passphrase: SHA-256 of its ASCII bytes (MAVProxy's derivation)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def create_mavlink_keys(key_dir: Path | str, uav_count: int, *, overwrite: bool = False,
                        swarm_key: bool = True) -> list[KeyFile]:
    """Write a fresh key file for each of UAVs 0 .. uav_count-1 (mode 0600, atomic), and the swarm key.

    An existing file is kept unless `overwrite` (its vehicle and companion may already hold it).  With
    `swarm_key` (and at least one UAV) the swarm beacons' key is created too (`protocol.pki.swarm_key`,
    same rule for an existing file); it is not in the list returned.
    """
    if isinstance(uav_count, bool) or not isinstance(uav_count, int) or uav_count < 0:
        raise MavlinkKeyError(f"uav_count must be a non-negative integer, got {uav_count!r}")
    out = []
    for i in range(uav_count):
        path = key_path(key_dir, i)
        if path.exists() and not overwrite:
            out.append(KeyFile(i, path, False))
            continue
        write_private_file(path, (secrets.token_urlsafe(KEY_BYTES) + "\n").encode("ascii"), 0o600)
        out.append(KeyFile(i, path, True))
    if uav_count:
        os.chmod(Path(key_dir) / MAVLINK_KEY_DIR, 0o700)
        if swarm_key:
            create_swarm_key(key_dir, overwrite=overwrite)
    return out


def load_mavlink_key(key_dir: Path | str, uav: int) -> bytes:
    """The 32-byte signing secret of UAV `uav` from its key file."""
    path = key_path(key_dir, uav)
    text = read_private_text(path, MavlinkKeyError,
                             f"no MAVLink key for uav-{uav}: {path} is missing (create it with `privswarm keys init` "
                             f"or `python -m protocol.pki.mavlink_keys {key_dir} --uavs N`)")
    if not _PASSPHRASE_RE.fullmatch(text):
        raise MavlinkKeyError(f"{path} does not hold a key passphrase (32-128 URL-safe base64 characters)")
    return key_from_passphrase(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocol.pki.mavlink_keys",
                                     description="Create the MAVLink signing key files of a deployment key directory.")
    parser.add_argument("key_dir", type=Path)
    parser.add_argument("--uavs", type=int, default=4, help="number of UAVs (uav-0 .. uav-<N-1>)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing key files")
    args = parser.parse_args(argv)
    for k in create_mavlink_keys(args.key_dir, args.uavs, overwrite=args.overwrite, swarm_key=False):
        print(f"  {'wrote' if k.created else 'kept '} {k.path}")
    if args.uavs:
        s = create_swarm_key(args.key_dir, overwrite=args.overwrite)
        print(f"  {'wrote' if s.created else 'kept '} {s.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
