"""A deployment's files before its daemons start: the PKI and MAVLink keys, the weight shares, the UAVs' model files.

Each party then gets only its own key directory, the CA certificate and its own share file; each UAV its own key,
its MAVLink key, the CA certificate and the tokenizer and config of the model (never the weights).
"""

from __future__ import annotations

import shutil
from pathlib import Path


class DeploymentError(RuntimeError):
    """A deployment directory that cannot serve the swarm asked for (the message says what to do)."""


def prepare_deployment(work: Path, n_uavs: int, model_dir: Path,
                       hosts: dict[str, list[str]] | None = None) -> dict[str, Path]:
    """Keys, weight shares and the UAVs' model files (tokenizer + config only) under `work`; what exists is kept.

    `privswarm deploy init` (docker compose's setup service) and the demo both use this.  Paths come back
    absolute, so they can be handed to processes that run elsewhere."""
    from parties.weights import share_model
    from protocol.pki.deployment import init_deployment
    from protocol.pki.mavlink_keys import create_mavlink_keys
    from protocol.pki.swarm_key import create_swarm_key

    work, model_dir = Path(work).resolve(), Path(model_dir).resolve()
    keys = work / "keys"
    if not (keys / "ca.pem").exists():
        init_deployment(keys, n_uavs, hosts=hosts)
        create_mavlink_keys(keys, n_uavs)
    create_swarm_key(keys)  # kept if present: a deployment made before the beacons were encrypted gets one
    missing = [i for i in range(n_uavs) if not (keys / f"uav-{i}" / "cert.pem").exists()
               or not (keys / "mavlink" / f"uav-{i}.key").exists()]
    if missing:
        raise DeploymentError(f"deployment {work} has no keys for UAV(s) {missing}: give a new --deployment directory "
                        f"(or none) for a swarm of {n_uavs}")
    shares = work / "shares"
    if not (shares / "manifest.json").exists():
        share_model(model_dir, shares)
    uav_model = work / "uav-model"
    uav_model.mkdir(parents=True, exist_ok=True)
    for f in Path(model_dir).iterdir():
        if f.is_file() and (f.name.startswith(("tokenizer", "special_tokens")) or f.name == "config.json"):
            shutil.copy(f, uav_model / f.name)
    return {"keys": keys, "shares": shares, "uav_model": uav_model}
