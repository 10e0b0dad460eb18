"""`privswarm check party`: a party's daemon config, its key directory and share files, and its links to the peers."""

from __future__ import annotations

from pathlib import Path

from parties.daemon import load_config
from protocol.pki.check import CONNECT_TIMEOUT_S, CheckReport, check_own_identity, split_address, try_peer
from protocol.pki.deployment import PARTY_ROLES


def check_party(config_path: Path | None, party: int, overrides: dict | None = None,
                timeout_s: float = CONNECT_TIMEOUT_S) -> CheckReport:
    """Check party `party`'s daemon config (as `operator-station run` / `compute-server run` would load it)."""
    report = CheckReport()
    try:
        cfg = load_config(config_path, {"party": party, **(overrides or {})})
    except ValueError as exc:
        report.bad(str(exc))
        return report
    report.good(f"config is valid for party {party} ({PARTY_ROLES[party]})")
    if cfg.insecure:
        report.bad("insecure: plain TCP without TLS or access control (tests only)")
        return report
    if cfg.keys_dir is None:
        report.bad("keys_dir is not set (privswarm keys init)")
        return report
    if cfg.model_shares is not None:
        shares = Path(cfg.model_shares)
        if (shares / "manifest.json").is_file() and (shares / f"party-{party}.safetensors").is_file():
            report.good(f"model shares: {shares} holds the manifest and party-{party}.safetensors")
        else:
            report.bad(f"model shares: {shares} lacks manifest.json or party-{party}.safetensors")
    role = PARTY_ROLES[party]
    own_host, _ = split_address(cfg.addresses[party])
    if not check_own_identity(report, Path(cfg.keys_dir), role, own_host):
        return report
    for peer in range(3):
        if peer != party:
            try_peer(report, Path(cfg.keys_dir), role, PARTY_ROLES[peer], cfg.addresses[peer], timeout_s)
    return report
