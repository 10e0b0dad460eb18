"""`operator-station`: runs one of the two operator-station MPC parties (party 0 or 1)."""

from __future__ import annotations

from typing import Annotated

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

app = typer.Typer(help="Operator-station party daemon of a PrivLLMSwarm deployment.", no_args_is_help=True,
                  add_completion=False)


@app.command("run")
def run(
    index: Annotated[int, typer.Option("--index", min=0, max=1,
                                       help="Which operator station: 0 (also the scheduler) or 1.")],
    config: ConfigOpt = None, deployment: DeploymentOpt = None, addresses: AddressesOpt = None,
    bind: BindOpt = None, keys_dir: KeysOpt = None, insecure: InsecureOpt = False,
    op_timeout: TimeoutOpt = None, max_batch: BatchOpt = None, log_level: LogOpt = "INFO",
    model_shares: ModelOpt = None, serve_ops_to_uavs: OpsOpt = False,
) -> None:
    """Serve client requests as operator station INDEX until SIGTERM or Ctrl-C."""
    run_party_daemon(index, config, deployment, addresses, bind, keys_dir, insecure, op_timeout, max_batch,
                     log_level, model_shares, serve_ops_to_uavs=serve_ops_to_uavs)


@app.callback()
def main() -> None:
    """Operator-station party daemon."""
