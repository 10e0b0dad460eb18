"""The swarm key: one symmetric secret per deployment (per mission), shared by the UAV nodes only.

It encrypts and authenticates the swarm beacons between the UAV nodes (`uav_node.links.swarm_link`,
ChaCha20-Poly1305), so a radio eavesdropper does not learn the UAVs' positions and mission phases.
Layout, beside the MAVLink keys (``create_mavlink_keys`` writes it, so ``privswarm keys init`` and
``privswarm deploy init`` do; ``python -m protocol.pki.swarm_key DIR`` adds it to an older key
directory, ``--overwrite`` rotates it for a new mission)::

    DIR/swarm/                  mode 0700
    DIR/swarm/swarm.key         mode 0600: one line, 43 URL-safe base64 characters (32 bytes from `secrets`)

Who gets it: every UAV node (its companion computer), nothing else -- not the parties (they never
see a beacon), not the autopilots (they keep only their ``mavlink/uav-<i>.key``).  Its lifetime is
the key directory's (``privswarm keys init --overwrite`` makes a new one) or until it is rotated;
rotate it for every mission and give the new file to every UAV of that mission.  `load_swarm_key`
refuses a file that its group or others can read or write.  The key is never printed.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from protocol.pki.deployment import read_private_text, write_private_file

SWARM_KEY_DIR = "swarm"
SWARM_KEY_FILE = "swarm.key"
SWARM_KEY_BYTES = 32  # ChaCha20-Poly1305 key length
_KEY_RE = re.compile(r"[A-Za-z0-9_-]{43}")


class SwarmKeyError(Exception):
    """The swarm key file is missing, malformed or too widely readable."""


@dataclass(frozen=True)
class SwarmKeyFile:
    path: Path
    created: bool  # False: the file was already there and was kept


def swarm_key_path(key_dir: Path | str) -> Path:
    """``<key_dir>/swarm/swarm.key``."""
    return Path(key_dir) / SWARM_KEY_DIR / SWARM_KEY_FILE


def create_swarm_key(key_dir: Path | str, *, overwrite: bool = False) -> SwarmKeyFile:
    """Write a fresh swarm key (mode 0600 in a 0700 folder, atomic); an existing one is kept unless `overwrite`."""
    path = swarm_key_path(key_dir)
    if path.exists() and not overwrite:
        return SwarmKeyFile(path, False)
    text = base64.urlsafe_b64encode(secrets.token_bytes(SWARM_KEY_BYTES)).rstrip(b"=") + b"\n"
    write_private_file(path, text, 0o600)
    os.chmod(path.parent, 0o700)
    return SwarmKeyFile(path, True)


def load_swarm_key(key_dir: Path | str) -> bytes:
    """The 32-byte swarm key from its file."""
    path = swarm_key_path(key_dir)
    text = read_private_text(path, SwarmKeyError,
                             f"no swarm key: {path} is missing (create it with `privswarm keys init` or "
                             f"`python -m protocol.pki.swarm_key {key_dir}`, and give the same file to every UAV)")
    if not _KEY_RE.fullmatch(text):
        raise SwarmKeyError(f"{path} does not hold a swarm key (43 URL-safe base64 characters)")
    try:
        key = base64.urlsafe_b64decode(text + "=")
    except (ValueError, binascii.Error):
        raise SwarmKeyError(f"{path} does not hold a swarm key (43 URL-safe base64 characters)") from None
    if len(key) != SWARM_KEY_BYTES:  # pragma: no cover - 43 base64 characters are always 32 bytes
        raise SwarmKeyError(f"{path} does not hold a {SWARM_KEY_BYTES}-byte key")
    return key


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocol.pki.swarm_key",
                                     description="Create (or rotate) the swarm beacon key of a deployment key "
                                                 "directory.")
    parser.add_argument("key_dir", type=Path)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing key (a new mission: give the new file to every UAV)")
    args = parser.parse_args(argv)
    k = create_swarm_key(args.key_dir, overwrite=args.overwrite)
    print(f"  {'wrote' if k.created else 'kept '} {k.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
