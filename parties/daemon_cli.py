"""Shared command-line options of the party daemons (operator station, compute server)."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help="JSON config file (fields of parties.daemon.DaemonConfig); flags below override it.",
    exists=True, dir_okay=False)]
DeploymentOpt = Annotated[str | None, typer.Option(
    "--deployment", help="Deployment name: the key prefix privswarm/<deployment>/ shared by all nodes.")]
AddressesOpt = Annotated[str | None, typer.Option(
    "--addresses", help="Comma-separated host:port of parties 0, 1, 2 (operator stations, compute server).")]
BindOpt = Annotated[str | None, typer.Option(
    "--bind", help="Address to listen on, if not this party's entry in --addresses (e.g. 0.0.0.0:7447).")]
KeysOpt = Annotated[Path | None, typer.Option(
    "--keys-dir", help="Deployment key directory written by `privswarm keys init` (CA, this party's cert/key).")]
InsecureOpt = Annotated[bool, typer.Option(
    "--insecure", help="Plain TCP without TLS or access control. Shares cross the network unencrypted: tests only.")]
TimeoutOpt = Annotated[float | None, typer.Option(
    "--op-timeout", help="Seconds to wait for a peer's message before failing the batch (default 30).")]
BatchOpt = Annotated[int | None, typer.Option(
    "--max-batch", help="Most requests run together in one MPC session (default 8).")]
ModelOpt = Annotated[Path | None, typer.Option(
    "--model-shares", help="Share directory from `privswarm model share`; serves command.generate (a lean command "
    "model) or gpt2.generate (a GPT-2) requests.")]
OpsOpt = Annotated[bool, typer.Option(
    "--serve-ops-to-uavs", help="Serve the engine's ops.* programs to UAV identities (benchmarks and tests only; "
    "by default a UAV may call only the model programs).")]
LogOpt = Annotated[str, typer.Option("--log-level", help="Logging level: DEBUG, INFO, WARNING or ERROR.")]


def run_party_daemon(
    party: int, config: Path | None, deployment: str | None, addresses: str | None, bind: str | None,
    keys_dir: Path | None, insecure: bool, op_timeout: float | None, max_batch: int | None, log_level: str,
    model_shares: Path | None = None, serve_ops_to_uavs: bool = False,
) -> None:
    """Validate the configuration and serve until SIGTERM/SIGINT."""
    logging.basicConfig(level=log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from parties.daemon import load_config, serve_forever

    overrides = {
        "party": party, "deployment": deployment, "bind": bind, "keys_dir": str(keys_dir) if keys_dir else None,
        "insecure": True if insecure else None, "op_timeout_s": op_timeout, "max_batch": max_batch,
        "model_shares": str(model_shares) if model_shares else None,
        "serve_ops_to_uavs": True if serve_ops_to_uavs else None,
        "addresses": [a.strip() for a in addresses.split(",")] if addresses else None,
    }
    try:
        cfg = load_config(config, overrides)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if cfg.insecure:
        logging.getLogger("privswarm.party").warning("running with --insecure: no TLS, no access control")
    if cfg.serve_ops_to_uavs:
        logging.getLogger("privswarm.party").warning("serving the engine's ops.* to UAV identities "
                                                     "(serve_ops_to_uavs): benchmarks and tests only")
    serve_forever(cfg)
