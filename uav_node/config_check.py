"""`privswarm check node`: a UAV node's config, its files, and its mutual-TLS links to the three parties."""

from __future__ import annotations

from pathlib import Path

from protocol.pki.check import CONNECT_TIMEOUT_S, CheckReport, check_own_identity, try_peer
from protocol.pki.deployment import PARTY_ROLES
from uav_node.config import ConfigError, load_config, missing_files


def check_node(config_path: Path, uav: int, timeout_s: float = CONNECT_TIMEOUT_S) -> CheckReport:
    """Check UAV `uav`'s node config (as `uav-node run` would load it) and its links to the parties."""
    report = CheckReport()
    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        report.bad(str(exc))
        return report
    report.good(f"config is valid ({cfg.source} source)")
    missing = missing_files(cfg, uav)
    for m in missing:
        report.bad(f"missing: {m}")
    if missing:
        return report
    role = f"uav-{uav}"
    if cfg.source != "secure" or cfg.parties is None:
        return report
    if cfg.parties.insecure:
        report.bad("parties.insecure: plain TCP to the parties (tests only)")
        return report
    if not check_own_identity(report, Path(cfg.key_dir), role, None):
        return report
    for peer, address in enumerate(cfg.parties.addresses):
        try_peer(report, Path(cfg.key_dir), role, PARTY_ROLES[peer], address, timeout_s)
    return report
