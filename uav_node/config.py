"""The node's configuration (`uav-node run --config FILE`): validated on its own, so that `privswarm check node`
and the deployment tools load a node's file exactly as the node does, without the node's flight code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from command_model import DEFAULT_MODEL_DIR


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Port = Annotated[int, Field(ge=1, le=65535)]


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected host:port, got {text!r}")
    return host, int(port)


class MavlinkSettings(_Cfg):
    host: str = "127.0.0.1"
    base_port: Port = 14580  # UAV N's vehicle listens on host:base_port + N (swarm-sim run, PX4 SITL)
    endpoint: str | None = None  # "host:port": this vehicle's endpoint, overriding host / base_port
    insecure: bool = False  # unsigned MAVLink (a vehicle run with --insecure-mavlink); tests only
    ack_timeout_s: Annotated[float, Field(gt=0, le=30)] = 1.0

    def address(self, uav: int) -> tuple[str, int]:
        if self.endpoint is not None:
            return _address(self.endpoint)
        if self.base_port + uav > 65535:
            raise ValueError(f"base_port {self.base_port} + UAV {uav} is not a port")
        return self.host, self.base_port + uav

    @model_validator(mode="after")
    def _check(self) -> MavlinkSettings:
        if self.endpoint is not None:
            _address(self.endpoint)
        return self


class PartySettings(_Cfg):
    """The MPC deployment, as the party daemons were started (`--deployment`, `--addresses`)."""

    deployment: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")] = "default"
    addresses: Annotated[list[str], Field(min_length=3, max_length=3)]
    insecure: bool = False  # plain TCP to daemons run with --insecure; tests only
    wait_s: Annotated[float, Field(gt=0, le=600)] = 30.0  # for the three parties at start-up
    timeout_s: Annotated[float, Field(gt=0, le=3600)] = 600.0  # one secure generation

    @model_validator(mode="after")
    def _check(self) -> PartySettings:
        for a in self.addresses:
            _address(a.split("/", 1)[-1])
        return self


class SwarmSettings(_Cfg):
    """Position beacons between the UAV nodes (uav_node.links.swarm_link)."""

    enabled: bool = True
    host: str = "127.0.0.1"
    base_port: Port = 15580  # UAV j's node listens on host:base_port + j
    peers: dict[int, str] | None = None  # explicit "host:port" per UAV index (default: host:base_port + j)
    bind: str | None = None  # this node's "host:port" (default: its entry)
    insecure: bool = False  # unsigned, unencrypted beacons; tests only
    rate_hz: Annotated[float, Field(gt=0, le=50)] = 4.0

    def address(self, uav: int) -> tuple[str, int]:
        if self.peers is not None and uav in self.peers:
            return _address(self.peers[uav])
        return self.host, self.base_port + uav


class MissionSettings(_Cfg):
    survey_dwell_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    duration_s: Annotated[float, Field(gt=0)] | None = None  # mission time after which the swarm returns home
    ceiling_m: Annotated[float, Field(gt=0, le=120)] = 120.0
    clock: Literal["vehicle", "wall"] = "vehicle"  # vehicle: its boot time (simulated time under swarm-sim)


class StopSettings(_Cfg):
    on_mission_end: bool = True  # exit once the mission has ended (landed after flying, or stood down)
    max_cycles: Annotated[int, Field(ge=1)] | None = None
    max_wall_s: Annotated[float, Field(gt=0)] | None = None


class NodeConfig(_Cfg):
    """`uav-node run --config FILE`: a JSON object with these fields (relative paths: from the file's folder)."""

    scenario: str  # a shipped scenario name (urban-2 ...) or a YAML / JSON file
    key_dir: Path  # the deployment key directory (privswarm keys init): mavlink/uav-N.key, uav-N/, ca.pem, swarm/
    source: Literal["secure", "plaintext", "expert"]
    model_dir: Path = DEFAULT_MODEL_DIR  # secure: only its tokenizer files (and config.json) are read
    model_positions: Annotated[int, Field(ge=8)] | None = None  # secure, when model_dir has no config.json
    period_s: Annotated[float, Field(gt=0, le=600)] = 1.0
    log_dir: Path = Path("uav-logs")
    mavlink: MavlinkSettings = MavlinkSettings()
    parties: PartySettings | None = None  # required for source "secure"
    swarm: SwarmSettings = SwarmSettings()
    mission: MissionSettings = MissionSettings()
    stop: StopSettings = StopSettings()
    on_shutdown: Literal["none", "hold", "land", "rtl"] = "hold"  # what an airborne vehicle is told at exit
    # After this many consecutive cycles without a command from the source (parties unreachable, refusing,
    # timing out), an airborne UAV returns home on its own, through the guard (the standard lost-link
    # procedure, as the expert's rule 5 would decide); null: keep flying the last approved plan, then hover.
    lost_link_cycles: Annotated[int, Field(ge=1)] | None = 5
    # The simulator's camera link (swarm-sim --camera-listen), host:port: the forward camera's segmentation names
    # what the forward rangefinder hit when the map cannot (uav_node.camera_feed); null: no camera.
    camera_address: str | None = None

    @field_validator("camera_address")
    @classmethod
    def _camera_host_port(cls, value: str | None) -> str | None:
        if value is not None:
            from protocol.net.zenoh_config import NodeSettings

            NodeSettings(insecure=True, name="camera link").endpoint(value)  # ValueError: expected host:port
        return value

    @model_validator(mode="after")
    def _check(self) -> NodeConfig:
        if self.source == "secure" and self.parties is None:
            raise ValueError("source 'secure' needs 'parties' (deployment and the three party addresses)")
        return self


class ConfigError(ValueError):
    """The node's configuration file does not load or validate; the message names the field."""


def _format_errors(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<top level>"
        lines.append(f"{loc}: {err['msg']}")
    return "; ".join(lines)


def load_config(path: Path | str) -> NodeConfig:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"config {path}: cannot read: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"config {path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config {path}: must hold a JSON object")
    base = path.resolve().parent
    for key in ("key_dir", "model_dir", "log_dir"):
        if isinstance(data.get(key), str) and not Path(data[key]).is_absolute():
            data[key] = str(base / data[key])
    scen = data.get("scenario")
    if isinstance(scen, str) and scen.lower().endswith((".yaml", ".yml", ".json")) and not Path(scen).is_absolute():
        data["scenario"] = str(base / scen)
    try:
        return NodeConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"config {path}: {_format_errors(exc)}") from None


def missing_files(cfg: NodeConfig, uav: int) -> list[str]:
    """What the configuration needs on disk for UAV `uav` and is not there (empty: all present)."""
    kd, role = Path(cfg.key_dir), f"uav-{uav}"
    need: list[tuple[Path, str]] = []
    if not cfg.mavlink.insecure:
        need.append((kd / "mavlink" / f"{role}.key", "MAVLink signing key (privswarm keys init)"))
    if (cfg.swarm.enabled and not cfg.swarm.insecure) or (cfg.source == "secure" and not cfg.parties.insecure):
        need += [(kd / "ca.pem", "deployment CA certificate"), (kd / role / "cert.pem", f"{role} certificate"),
                 (kd / role / "key.pem", f"{role} private key")]
    if cfg.swarm.enabled and not cfg.swarm.insecure:
        need.append((kd / "swarm" / "swarm.key", "swarm beacon key (privswarm keys init)"))
    if cfg.source in ("secure", "plaintext"):
        need.append((Path(cfg.model_dir) / "tokenizer.json", "the command model's tokenizer"))
    if cfg.source == "plaintext":
        need.append((Path(cfg.model_dir) / "model.safetensors", "the command model's weights (plaintext source)"))
    out = [f"{what}: {path} does not exist" for path, what in need if not path.is_file()]
    if any("tokenizer" in m or "weights" in m for m in out) and Path(cfg.model_dir) == DEFAULT_MODEL_DIR:
        out.append("the shipped default model (command_model/default) is not there: give model_dir, or train one "
                   "(privswarm train sft)")
    return out
