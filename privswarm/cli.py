"""The `privswarm` command: a thin dispatcher to subcommands implemented in the fixed packages.

Each command imports its implementation lazily, so `privswarm --help` and
`privswarm --version` work (and stay fast) even when torch is slow to import or
a subsystem is not written yet.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from command_model import DEFAULT_MODEL_DIR
from command_model.cli import eval_command, train_app
from privswarm import __version__
from scenarios.compare.cli import compare_command
from scenarios.dataset.cli import app as dataset_app
from scenarios.demo.cli import demo_command, report_command, scale_command
from scenarios.sim.bench import bench_sim

app = typer.Typer(
    name="privswarm",
    help="PrivLLMSwarm: privacy-preserving UAV swarm commands with a 3-party MPC engine.",
    no_args_is_help=True,
    add_completion=False,
)

bench_app = typer.Typer(
    help="Benchmarks of the MPC engine and the system built on it.",
    no_args_is_help=True,
)
app.add_typer(bench_app, name="bench")
bench_app.command("sim")(bench_sim)

keys_app = typer.Typer(
    help="Deployment PKI: the CA and the keys and certificates of the parties and UAVs.",
    no_args_is_help=True,
)
app.add_typer(keys_app, name="keys")
deploy_app = typer.Typer(help="Deployment set-up: keys, weight shares and the UAVs' model files in one directory.",
                         no_args_is_help=True)
app.add_typer(deploy_app, name="deploy")
check_app = typer.Typer(help="Validate a party's or a UAV node's config and try its connections (names what is wrong: "
                        "a host not in a certificate, an unreachable endpoint, a clock out of a certificate's "
                        "window).", no_args_is_help=True)
app.add_typer(check_app, name="check-config")

model_app = typer.Typer(
    help="Model import: secret-share a Hugging Face GPT-2 into one weight-share file per party.",
    no_args_is_help=True,
)
app.add_typer(model_app, name="model")
app.add_typer(dataset_app, name="dataset")
app.add_typer(train_app, name="train")
app.command("eval")(eval_command)
app.command("demo")(demo_command)
app.command("scale")(scale_command)
app.command("report")(report_command)
app.command("compare")(compare_command)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"privswarm {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            help="Print the package version and exit.",
            callback=_version_callback,
            is_eager=True,
        ),
    ] = False,
) -> None:
    """PrivLLMSwarm: privacy-preserving UAV swarm commands with a 3-party MPC engine."""


class PartiesMode(str, Enum):
    inprocess = "inprocess"
    processes = "processes"


@bench_app.command("ops")
def bench_ops(
    json_path: Annotated[
        Path | None,
        typer.Option(
            "--json",
            help="Write the benchmark results as JSON to this file; its parent directory is created if missing. "
            "Default: bench-results/ops.json (inprocess) or bench-results/ops-processes.json (processes).",
            dir_okay=False,
        ),
    ] = None,
    quick: Annotated[
        bool,
        typer.Option("--quick", help="Use smaller shapes: a fast smoke test, not a measurement."),
    ] = False,
    parties: Annotated[
        PartiesMode,
        typer.Option(
            "--parties",
            help="inprocess: three party threads over the in-memory transport; processes: three OS processes "
            "over Zenoh with mutual TLS on 127.0.0.1.",
        ),
    ] = PartiesMode.inprocess,
) -> None:
    """Benchmark the engine's basic operations run across the three parties."""
    if json_path is None:
        json_path = Path("bench-results/ops.json" if parties is PartiesMode.inprocess
                         else "bench-results/ops-processes.json")
    if parties is PartiesMode.processes:
        from protocol.bench.processes import run_ops_benchmark_processes

        json_path.parent.mkdir(parents=True, exist_ok=True)
        run_ops_benchmark_processes(json_path=json_path, quick=quick)
        return
    try:
        from protocol.bench.ops import run_ops_benchmark
    except ModuleNotFoundError as exc:
        if exc.name not in ("protocol.bench.ops", "protocol"):
            raise
        typer.echo("privswarm bench ops: the engine benchmark (protocol.bench.ops) is not available yet", err=True)
        raise typer.Exit(code=1) from exc
    json_path.parent.mkdir(parents=True, exist_ok=True)
    run_ops_benchmark(json_path=json_path, quick=quick)


@bench_app.command("transport")
def bench_transport(
    json_path: Annotated[
        Path,
        typer.Option(
            "--json",
            help="Write the benchmark results as JSON to this file; its parent directory is created if missing.",
            dir_okay=False,
        ),
    ] = Path("bench-results/transport.json"),
    quick: Annotated[
        bool,
        typer.Option("--quick", help="Fewer repetitions and bytes: a fast smoke test, not a measurement."),
    ] = False,
) -> None:
    """Secure-multiplication latency and Zenoh (TLS/TCP) vs plain-socket throughput between party processes."""
    from protocol.bench.transport import run_transport_benchmark

    run_transport_benchmark(json_path=json_path, quick=quick)


@bench_app.command("gpt2")
def bench_gpt2(
    config: Annotated[str, typer.Option("--config", help="Model shape: tiny, small (4x256, vocabulary 2048) or "
                                        "base (GPT-2 base: 12x768, vocabulary 50257); random weights.")] = "small",
    prompt: Annotated[int | None, typer.Option("--prompt", min=1, help="Prompt length in tokens (default 32; 75, "
                                               "the captions' median, with a lean --model).")] = None,
    new_tokens: Annotated[int, typer.Option("--new-tokens", min=1, help="Tokens to generate.")] = 16,
    parties: Annotated[str, typer.Option("--parties", help="inprocess (3 threads) or processes (3 OS processes "
                                         "over Zenoh with mutual TLS).")] = "processes",
    public_weights: Annotated[bool, typer.Option("--public-weights", help="Weights in plaintext at the parties "
                                                 "(prompt and output still secret).")] = False,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON to this file "
                                                   "(default bench-results/gpt2.json, with --netem "
                                                   "bench-results/gpt2-netem.json).", dir_okay=False)] = None,
    netem: Annotated[str | None, typer.Option("--netem", help="Network profile(s), comma-separated: lan (1 Gbit/s, "
                                              "0.5 ms), wan (100 Mbit/s, 20 ms), lossy (wan + 50 ms jitter, 1 % "
                                              "loss as retransmission stalls). Runs the compose topology in network "
                                              "namespaces (scenarios.testbed.netns; root) and times secure generation "
                                              "requests from a UAV client per profile.")] = None,
    repeats: Annotated[int, typer.Option("--repeats", min=1, help="With --netem: requests per profile.")] = 1,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Prompts run as one batched forward per step (as "
                                       "the daemons batch several UAVs' requests).")] = 1,
    model: Annotated[Path | None, typer.Option("--model", help="A saved command model directory instead of "
                                               "--config: a lean command model (the shipped one) runs its one "
                                               "fixed pass, a GPT-2 directory its --new-tokens decode steps. "
                                               "With a lean model --prompt defaults to 75 tokens, the captions' "
                                               "median.", file_okay=False)] = None,
    profile: Annotated[bool, typer.Option("--profile", help="Also break each decode round down at every party: "
                                          "compute, encode, send, wait, decode, torch calls and process CPU per "
                                          "round (protocol.mpc.round_profile; slows the run a little).")] = False,
) -> None:
    """Secure GPT-2 prefill and per-token generation time, bytes and rounds by phase, beside transformers."""
    if model is not None:
        from parties.lean_model import is_lean_dir

        if netem is not None:
            raise typer.BadParameter("--model runs the parties as processes; --netem takes --config",
                                     param_hint="--netem")
        if is_lean_dir(model):
            from parties.bench.command import DEFAULT_PROMPT_TOKENS, run_command_benchmark

            run_command_benchmark(model, prompt or DEFAULT_PROMPT_TOKENS, batch, parties,
                                  json_path or Path("bench-results/gpt2.json"))
            return
        config = str(model)
    if netem is not None:
        if batch != 1:
            raise typer.BadParameter("--netem times single requests from one UAV client", param_hint="--batch")
        from scenarios.testbed.bench_netem import run_netem_benchmark
        from scenarios.testbed.netns import NetnsUnavailable

        if public_weights:
            raise typer.BadParameter("--netem serves weight shares through the daemons; no --public-weights",
                                     param_hint="--public-weights")
        profiles = tuple(p.strip() for p in netem.split(",") if p.strip())
        try:
            run_netem_benchmark(config, prompt or 32, new_tokens, profiles, repeats,
                                json_path or Path("bench-results/gpt2-netem.json"))
        except (ValueError, NetnsUnavailable) as exc:
            typer.echo(f"privswarm bench gpt2: {exc}", err=True)
            raise typer.Exit(code=2) from exc
        return
    from parties.bench.gpt2 import run_gpt2_benchmark

    run_gpt2_benchmark(config, prompt or 32, new_tokens, parties, public_weights,
                       json_path or Path("bench-results/gpt2.json"), batch=batch, profile=profile)


@bench_app.command("mission")
def bench_mission(
    profile: Annotated[str, typer.Option("--profile", help="Network profile: lan, wan or lossy "
                                         "(scenarios.testbed.netns.PROFILES).")] = "wan",
    uavs: Annotated[int, typer.Option("--uavs", min=1, help="How many of the compose uav-N services to start.")] = 2,
    timeout: Annotated[float, typer.Option("--timeout", min=1.0, help="Seconds until every UAV's first flown "
                                           "command.")] = 3600.0,
    json_path: Annotated[Path | None, typer.Option("--json", help="Default: bench-results/netns-mission-PROFILE"
                                                   ".json.", dir_okay=False)] = None,
) -> None:
    """One secure mission cycle across the compose topology in network namespaces (root), per profile."""
    from scenarios.testbed.bench_mission import run
    from scenarios.testbed.netns import PROFILES, NetnsUnavailable

    if profile not in PROFILES:
        raise typer.BadParameter(f"one of {', '.join(sorted(PROFILES))}", param_hint="--profile")
    try:
        run(profile, uavs, timeout, json_path or Path(f"bench-results/netns-mission-{profile}.json"))
    except NetnsUnavailable as exc:
        typer.echo(f"privswarm bench mission: {exc}", err=True)
        raise typer.Exit(code=2) from exc


def _parse_host_options(values: list[str]) -> dict[str, list[str]]:
    hosts: dict[str, list[str]] = {}
    for value in values:
        role, sep, host = value.partition("=")
        if not sep or not role.strip() or not host.strip():
            raise typer.BadParameter(f"expected ROLE=HOSTNAME, got {value!r}", param_hint="--host")
        hosts.setdefault(role.strip(), []).append(host.strip())
    return hosts


@deploy_app.command("init")
def deploy_init(
    directory: Annotated[Path, typer.Argument(help="Deployment directory (created): keys/ (PKI and MAVLink keys), "
                                              "shares/ (one weight-share file per party), uav-model/ (tokenizer "
                                              "and config only, for the UAVs). What already exists is kept.",
                                              file_okay=False)],
    uavs: Annotated[int, typer.Option("--uavs", min=1, help="UAVs to issue keys for.")] = 4,
    model_dir: Annotated[Path, typer.Option("--model", help="The command model to share (default: the shipped "
                                            "one).", file_okay=False)] = DEFAULT_MODEL_DIR,
    host: Annotated[list[str] | None, typer.Option("--host", help="Extra SubjectAltName as ROLE=HOSTNAME "
                                                   "(repeatable), as for keys init.",
                                                   metavar="ROLE=HOSTNAME")] = None,
    split_to: Annotated[Path | None, typer.Option("--split-to", help="Also write each role's own files (and no "
                                                  "other's) into SPLIT_TO/<role>/, for that role's host or "
                                                  "container (parties.role_files).", file_okay=False)] = None,
    owners: Annotated[bool, typer.Option("--owners", help="With --split-to: give each role's files to its uid "
                                         "(parties.role_files.role_uid; needs root or CAP_CHOWN).")] = False,
) -> None:
    """Everything a deployment needs before its daemons start (docker compose's one-shot setup service)."""
    from parties.deployment import DeploymentError, prepare_deployment
    from parties.role_files import split_deployment
    from parties.weights import WeightError
    from protocol.pki.deployment import PkiError

    if owners and split_to is None:
        raise typer.BadParameter("--owners needs --split-to", param_hint="--owners")
    try:
        files = prepare_deployment(directory, uavs, model_dir, hosts=_parse_host_options(host or []))
        split = split_deployment(directory, split_to, uavs, owners=owners) if split_to is not None else {}
    except (PkiError, WeightError, DeploymentError, OSError) as exc:
        typer.echo(f"privswarm deploy init: {exc}", err=True)
        raise typer.Exit(code=1) from exc
    for name, path in files.items():
        typer.echo(f"{name}: {path}")
    for role, path in split.items():
        typer.echo(f"{role}: its own files in {path}")
    if not split:
        typer.echo("Give each party only keys/<its role>/, keys/ca.pem, keys/deployment.json, "
                   "shares/party-<i>.safetensors and shares/manifest.json; each UAV keys/uav-<i>/, "
                   "keys/mavlink/uav-<i>.key, keys/swarm/swarm.key, keys/ca.pem, keys/deployment.json and "
                   "uav-model/ (--split-to writes these sets).")


def _print_report(report) -> None:
    for line in report.lines():
        typer.echo(line)
    if not report.passed:
        typer.echo(f"{len(report.failed)} check(s) failed", err=True)
        raise typer.Exit(code=1)


@check_app.command("party")
def check_party_command(
    index: Annotated[int, typer.Option("--index", min=0, max=2, help="The party: 0, 1 (operator stations), "
                                       "2 (compute server).")],
    config: Annotated[Path | None, typer.Option("--config", help="The party's JSON config file.", exists=True,
                                                dir_okay=False)] = None,
    addresses: Annotated[str | None, typer.Option("--addresses", help="Override: comma-separated host:port of "
                                                  "parties 0, 1, 2.")] = None,
    keys_dir: Annotated[Path | None, typer.Option("--keys-dir", help="Override: the deployment key "
                                                  "directory.")] = None,
    timeout: Annotated[float, typer.Option("--timeout", min=0.1, help="Seconds per connection attempt.")] = 3.0,
) -> None:
    """Validate a party daemon's config and try mutual TLS to the two other parties."""
    from parties.config_check import check_party

    overrides = {"addresses": [a.strip() for a in addresses.split(",")] if addresses else None,
                 "keys_dir": str(keys_dir) if keys_dir else None}
    _print_report(check_party(config, index, {k: v for k, v in overrides.items() if v is not None}, timeout))


@check_app.command("node")
def check_node_command(
    uav_id: Annotated[int, typer.Option("--uav-id", min=0, help="The UAV's index.")],
    config: Annotated[Path, typer.Option("--config", help="The node's JSON config file.", exists=True,
                                         dir_okay=False)],
    timeout: Annotated[float, typer.Option("--timeout", min=0.1, help="Seconds per connection attempt.")] = 3.0,
) -> None:
    """Validate a UAV node's config and files, and try mutual TLS to the three parties."""
    from uav_node.config_check import check_node

    _print_report(check_node(config, uav_id, timeout))


@keys_app.command("init")
def keys_init(
    directory: Annotated[
        Path,
        typer.Argument(
            help="Directory to write the PKI into (created if missing): ca.pem, ca-key.pem, deployment.json and "
            "one <role>/cert.pem + <role>/key.pem per party and per UAV.",
            file_okay=False,
        ),
    ],
    uavs: Annotated[
        int,
        typer.Option("--uavs", help="Number of UAVs to issue certificates for (uav-0 .. uav-<N-1>).", min=0),
    ] = 4,
    host: Annotated[
        list[str] | None,
        typer.Option(
            "--host",
            help="Extra SubjectAltName for a role, as ROLE=HOSTNAME (a DNS name or an IP address); repeatable. "
            "Every certificate already holds its role name, localhost and 127.0.0.1.",
            metavar="ROLE=HOSTNAME",
        ),
    ] = None,
    validity_days: Annotated[
        int,
        typer.Option("--validity-days", help="Validity of the CA and of every certificate, in days.", min=1),
    ] = 365,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace an existing PKI in DIRECTORY with a new CA and new keys (every node must then be "
            "re-provisioned). Without it, a directory that already has a ca.pem is refused.",
        ),
    ] = False,
) -> None:
    """Create a deployment CA and a key + certificate for every party and UAV (prints paths, never keys)."""
    from protocol.pki.deployment import PkiError, init_deployment

    hosts = _parse_host_options(host or [])
    try:
        keys = init_deployment(directory, uavs, hosts=hosts, validity_days=validity_days, overwrite=overwrite)
    except PkiError as exc:
        typer.echo(f"privswarm keys init: {exc}", err=True)
        raise typer.Exit(code=1) from exc
    typer.echo(f"deployment {keys.deployment_id}: {len(keys.roles)} roles ({', '.join(keys.roles)})")
    for path in keys.files():
        typer.echo(f"  wrote {path}")
    from protocol.pki.mavlink_keys import create_mavlink_keys  # MAVLink 2 signing keys, one per UAV
    from protocol.pki.swarm_key import create_swarm_key  # the swarm beacons' key, shared by the UAVs only

    for k in create_mavlink_keys(directory, uavs, overwrite=overwrite, swarm_key=False):
        typer.echo(f"  {'wrote' if k.created else 'kept'} {k.path}")
    if uavs:
        s = create_swarm_key(directory, overwrite=overwrite)
        typer.echo(f"  {'wrote' if s.created else 'kept'} {s.path}")
    typer.echo(
        f"Keep {keys.ca_key} offline once the nodes are provisioned; each node needs ca.pem and its own role files "
        "(a UAV also its mavlink/uav-<i>.key and swarm/swarm.key; a party never gets those)."
    )


@model_app.command("share")
def model_share(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Directory to write party-0/1/2.safetensors (mode 0600; each holds only that party's two "
            "components) and manifest.json into; created if missing. Give each party only its own file plus "
            "the manifest.",
            file_okay=False,
        ),
    ],
    model_dir: Annotated[
        Path,
        typer.Argument(
            help="A Hugging Face GPT2LMHeadModel directory on disk: config.json and model.safetensors (or a "
            "sharded model.safetensors.index.json). Nothing is downloaded. Default: the shipped command model.",
            file_okay=False,
        ),
    ] = DEFAULT_MODEL_DIR,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace shares already in the output directory (a new, independent sharing). Without it, a "
            "directory that already holds a manifest or party file is refused.",
        ),
    ] = False,
) -> None:
    """Encode a GPT-2 as fixed point and split it into three weight-share files (prints hashes and paths only)."""
    from parties.weights import WeightError, share_model

    try:
        manifest = share_model(model_dir, out, overwrite=overwrite)
    except WeightError as exc:
        typer.echo(f"privswarm model share: {exc}", err=True)
        raise typer.Exit(code=1) from exc
    c = manifest.config
    typer.echo(f"model hash {manifest.model_hash}")
    typer.echo(f"  GPT-2 n_layer={c.n_layer} n_embd={c.n_embd} n_head={c.n_head} vocab_size={c.vocab_size} "
               f"n_positions={c.n_positions} tied={c.tied}; {len(manifest.weights)} weights, "
               f"{manifest.parameter_count} parameters at {manifest.fixed_point.frac_bits} fractional bits")
    typer.echo(f"  sharing {manifest.sharing_id}")
    for entry in manifest.parties:
        typer.echo(f"  wrote {out / entry.file} (party {entry.party}, sha256 {entry.sha256})")
    typer.echo(f"  wrote {out / 'manifest.json'}")
    typer.echo("Send each party only its own party-<i>.safetensors and the manifest; delete the other copies.")


@model_app.command("info")
def model_info(
    share_dir: Annotated[
        Path,
        typer.Argument(help="A share directory written by `privswarm model share` (holding manifest.json).",
                       file_okay=False),
    ],
    verify: Annotated[
        bool,
        typer.Option(
            "--verify",
            help="Also check the size and SHA-256 of every party file present in the directory against the "
            "manifest (absent files are reported, not an error).",
        ),
    ] = False,
) -> None:
    """Print a share directory's manifest summary (never weight values)."""
    from parties.weights import WeightError, check_party_file, read_manifest

    try:
        manifest = read_manifest(share_dir)
    except WeightError as exc:
        typer.echo(f"privswarm model info: {exc}", err=True)
        raise typer.Exit(code=1) from exc
    c = manifest.config
    typer.echo(f"format {manifest.format} v{manifest.format_version}")
    typer.echo(f"model hash {manifest.model_hash}")
    typer.echo(f"sharing {manifest.sharing_id}")
    typer.echo(f"GPT-2 n_layer={c.n_layer} n_embd={c.n_embd} n_head={c.n_head} n_inner={c.n_inner} "
               f"vocab_size={c.vocab_size} n_positions={c.n_positions} layer_norm_epsilon={c.layer_norm_epsilon} "
               f"activation={c.activation_function} tied={c.tied}")
    typer.echo(f"fixed point: ring 2^{manifest.fixed_point.ring_bits}, {manifest.fixed_point.frac_bits} "
               f"fractional bits; {len(manifest.weights)} weights, {manifest.parameter_count} parameters")
    failed = False
    for entry in manifest.parties:
        line = f"party {entry.party}: {entry.file} components {entry.components} {entry.bytes} bytes sha256 " \
               f"{entry.sha256}"
        if verify:
            if not (share_dir / entry.file).exists():
                line += " [absent]"
            else:
                try:
                    check_party_file(share_dir, manifest, entry.party)
                    line += " [ok]"
                except WeightError as exc:
                    line += f" [FAILED: {exc}]"
                    failed = True
        typer.echo(line)
    if failed:
        raise typer.Exit(code=1)


if __name__ == "__main__":
    app()
