"""Which files of a deployment each role's host gets, and writing each role's own copy of them.

A deployment directory (`parties.deployment.prepare_deployment`) holds every role's keys, every party's weight
share and the CA key: whoever can read it is every party at once.  A role's host gets only:

- a party (operator-station-0/1, compute-server): the CA certificate and the PKI manifest (public), its own
  ``keys/<role>/`` entry, the share manifest and its own ``shares/party-<i>.safetensors``;
- a UAV (uav-<i>): the CA certificate and the PKI manifest, its own ``keys/uav-<i>/``, its vehicle's MAVLink key
  ``keys/mavlink/uav-<i>.key``, the swarm beacons' key ``keys/swarm/swarm.key`` (shared by the UAVs, never given
  to a party or a vehicle: docs/security.md) and ``uav-model/`` (tokenizer and config, no weights);
- the simulator (swarm-sim, the vehicles): the vehicles' MAVLink keys only.

The CA key goes to nobody.  `split_deployment` writes these subsets, in the deployment's own layout, under
OUT/<role>/ (docker compose's setup service: OUT/<role> is that service's own volume).  With `owners`, every file
is given to the role's uid (ROLE_UIDS; the compose file runs each role as its uid) and secrets are mode 0400, so
even a volume mounted by mistake elsewhere is unreadable to another role; public files are 0444.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from protocol.pki.deployment import PARTY_ROLES, uav_name

SIMULATOR = "swarm-sim"
PARTY_UID_BASE, SIMULATOR_UID, UAV_UID_BASE = 10010, 10020, 10030
"""Role uids: parties 10010 + index, the simulator 10020, UAV i 10030 + i (the compose file's `user:`)."""
PUBLIC_KEY_FILES = ("keys/ca.pem", "keys/deployment.json")
UAV_MODEL_PREFIXES = ("tokenizer", "special_tokens")


@dataclass(frozen=True)
class RoleFile:
    """One file a role gets: its path in the deployment directory (the same under the role's own directory)."""

    path: str
    secret: bool


def roles(n_uavs: int) -> list[str]:
    """Every role that gets files: the parties in index order, the UAVs in index order, the simulator."""
    return [*PARTY_ROLES, *(uav_name(i) for i in range(n_uavs)), SIMULATOR]


def role_uid(role: str) -> int:
    """The uid a role's processes run as (and own their files as)."""
    if role in PARTY_ROLES:
        return PARTY_UID_BASE + PARTY_ROLES.index(role)
    if role == SIMULATOR:
        return SIMULATOR_UID
    if role.startswith("uav-") and role[4:].isdigit():
        return UAV_UID_BASE + int(role[4:])
    raise ValueError(f"unknown role {role!r}")


def uav_model_files(work: Path) -> list[str]:
    """The UAVs' model files under `work` (prepare_deployment's uav-model/: tokenizer and config only)."""
    d = Path(work) / "uav-model"
    return sorted(f"uav-model/{f.name}" for f in d.iterdir()
                  if f.is_file() and (f.name.startswith(UAV_MODEL_PREFIXES) or f.name == "config.json"))


def role_files(role: str, n_uavs: int, model_files: list[str]) -> list[RoleFile]:
    """What `role` gets (see the module docstring); `model_files` are the UAVs' model files (uav_model_files)."""
    public = [RoleFile(p, False) for p in PUBLIC_KEY_FILES]
    if role in PARTY_ROLES:
        i = PARTY_ROLES.index(role)
        return [*public, RoleFile(f"keys/{role}/cert.pem", False), RoleFile(f"keys/{role}/key.pem", True),
                RoleFile("shares/manifest.json", False), RoleFile(f"shares/party-{i}.safetensors", True)]
    if role == SIMULATOR:
        return [RoleFile(f"keys/mavlink/uav-{i}.key", True) for i in range(n_uavs)]
    i = role_uid(role) - UAV_UID_BASE
    if i >= n_uavs:
        raise ValueError(f"{role} is not one of the deployment's {n_uavs} UAVs")
    return [*public, RoleFile(f"keys/{role}/cert.pem", False), RoleFile(f"keys/{role}/key.pem", True),
            RoleFile(f"keys/mavlink/{role}.key", True), RoleFile("keys/swarm/swarm.key", True),
            *(RoleFile(p, False) for p in model_files)]


def split_deployment(work: Path, out: Path, n_uavs: int, *, owners: bool = False) -> dict[str, Path]:
    """Write each role's files from the deployment `work` into out/<role>/ (replacing what is there); with
    `owners`, owned by the role's uid (needs root or CAP_CHOWN).  Returns each role's directory."""
    work, out = Path(work), Path(out)
    model = uav_model_files(work)
    done: dict[str, Path] = {}
    for role in roles(n_uavs):
        root = out / role
        for f in role_files(role, n_uavs, model):
            _copy(work / f.path, root / f.path, 0o400 if f.secret else 0o444, role_uid(role) if owners else None)
        done[role] = root
    return done


def _copy(src: Path, dst: Path, mode: int, uid: int | None) -> None:
    """`src` to `dst` atomically, with `mode` from the start and then `uid` (chmod before chown: once the file is
    another uid's, a set-up without CAP_FOWNER may no longer change it); directories stay the set-up's, 0755."""
    dst.parent.mkdir(parents=True, exist_ok=True, mode=0o755)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "wb") as fh, open(src, "rb") as fin:
        shutil.copyfileobj(fin, fh)
    os.chmod(tmp, mode)
    if uid is not None:
        os.chown(tmp, uid, uid)
    os.replace(tmp, dst)
