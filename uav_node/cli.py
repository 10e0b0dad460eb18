"""`uav-node`: run one UAV's node (uav_node.node) against its vehicle, its swarm and the parties."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(name="uav-node", help="The onboard node of one UAV: caption, command, guard, MAVLink.",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def main() -> None:
    """The onboard node of one UAV."""


@app.command("run")
def run(
    uav_id: Annotated[int, typer.Option("--uav-id", min=0, help="This UAV's index in the scenario's swarm.")],
    config: Annotated[Path, typer.Option("--config", help="The node's JSON configuration (docs/uav-node.md).",
                                         dir_okay=False)],
) -> None:
    """Fly the scenario's mission for UAV N until the mission ends, a stop condition or SIGTERM / SIGINT."""
    from uav_node.config import ConfigError, load_config, missing_files
    from uav_node.mission import Mission
    from uav_node.node import UavNode, install_signal_handlers
    from uav_node.world.scenario import ScenarioError, load_scenario

    try:
        cfg = load_config(config)
        scenario = load_scenario(cfg.scenario)
        Mission(scenario, uav_id, survey_dwell_s=cfg.mission.survey_dwell_s, duration_s=cfg.mission.duration_s,
                ceiling_m=cfg.mission.ceiling_m)
        missing = missing_files(cfg, uav_id)
        if missing:
            raise ConfigError(f"config {config}: " + "; ".join(missing))
    except (ConfigError, ScenarioError, ValueError) as exc:
        typer.echo(f"uav-node: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    if cfg.mavlink.insecure or cfg.swarm.insecure or (cfg.parties is not None and cfg.parties.insecure):
        typer.echo("WARNING: uav-node: an insecure link is configured (unsigned MAVLink or beacons, or plain TCP to "
                   "the parties); tests only", err=True)
    node = UavNode(cfg, uav_id)
    install_signal_handlers(node)
    code = node.run()
    typer.echo(f"uav-{uav_id}: {node.cycle} cycles, stopped: {node.stop_reason}")
    raise typer.Exit(code=code)
