"""`compute-server`: runs the compute-server MPC party (party 2)."""

from __future__ import annotations

import typer

from parties.daemon_cli import (
    AddressesOpt,
    BatchOpt,
    BindOpt,
    ConfigOpt,
    DeploymentOpt,
    InsecureOpt,
    KeysOpt,
    LogOpt,
    ModelOpt,
    OpsOpt,
    TimeoutOpt,
    run_party_daemon,
)

app = typer.Typer(help="Compute-server party daemon of a PrivLLMSwarm deployment.", no_args_is_help=True,
                  add_completion=False)


@app.command("run")
def run(
    config: ConfigOpt = None, deployment: DeploymentOpt = None, addresses: AddressesOpt = None,
    bind: BindOpt = None, keys_dir: KeysOpt = None, insecure: InsecureOpt = False,
    op_timeout: TimeoutOpt = None, max_batch: BatchOpt = None, log_level: LogOpt = "INFO",
    model_shares: ModelOpt = None, serve_ops_to_uavs: OpsOpt = False,
) -> None:
    """Serve client requests as the compute server (party 2) until SIGTERM or Ctrl-C."""
    run_party_daemon(2, config, deployment, addresses, bind, keys_dir, insecure, op_timeout, max_batch, log_level,
                     model_shares, serve_ops_to_uavs=serve_ops_to_uavs)


@app.callback()
def main() -> None:
    """Compute-server party daemon."""
