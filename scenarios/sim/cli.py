"""`swarm-sim`: run a scenario's world and watch the swarm, one status line per UAV every simulated second
(or every `--status-every` seconds).  SIGTERM stops it with its report and exit status 0; SIGINT with 130.

By default a scripted companion (`scenarios.sim.demo_flight`) flies the mission waypoints and lands
the swarm at home; `--idle` leaves the UAVs on their pads for an external companion.

MAVLink (on by default, `scenarios.sim.mavlink_vehicle`): UAV i is a MAVLink 2 vehicle listening
on UDP ``--bind``:``--base-port`` + i (127.0.0.1:14580 + i by default, PX4 SITL's onboard
ports), system id 1 + i, frames signed with ``--keys-dir``/mavlink/uav-i.key (without
``--keys-dir``: new keys for this run in a private temporary directory, printed, removed at
exit); ``--insecure-mavlink`` turns signing off.  With MAVLink on, the sockets are serviced every
MAVLINK_SERVICE_S simulated seconds (status lines stay once a second).
"""

from __future__ import annotations

import shutil
import signal
import tempfile
from pathlib import Path
from typing import Annotated

import typer

MAVLINK_SERVICE_S = 0.02  # 50 Hz: above the fastest telemetry stream (10 Hz) and quick to answer commands

app = typer.Typer(
    name="swarm-sim",
    help="The MuJoCo swarm simulator: Skydio X2 quadrotors in a scenario's city block.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def main() -> None:
    """The MuJoCo swarm simulator."""


@app.command("run")
def run(
    scenario: Annotated[str, typer.Option("--scenario", help="A shipped scenario (urban-2 ... urban-16) or a "
                                          "YAML/JSON file.")] = "urban-4",
    realtime: Annotated[bool, typer.Option("--realtime/--fast", help="Pace to wall-clock time, or run as fast as "
                                           "possible.")] = True,
    duration: Annotated[float, typer.Option("--duration", min=0.0, help="Simulated seconds to run.")] = 60.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the gusts (a seed replays exactly).")] = 0,
    idle: Annotated[bool, typer.Option("--idle", help="Leave the UAVs on the ground (no scripted flight).")] = False,
    mavlink: Annotated[bool, typer.Option("--mavlink/--no-mavlink", help="Serve one MAVLink 2 UDP endpoint per "
                                          "UAV (UAV i on BASE_PORT + i, system id 1 + i).")] = True,
    base_port: Annotated[int, typer.Option("--base-port", min=0, max=65535, help="UAV i listens on BASE_PORT + i "
                                           "(default: PX4 SITL's 14580 + i); 0 picks free ports.")] = 14580,
    bind: Annotated[str, typer.Option("--bind", help="Address the MAVLink endpoints listen on.")] = "127.0.0.1",
    keys_dir: Annotated[Path | None, typer.Option("--keys-dir", help="Deployment key directory holding "
                                                  "mavlink/uav-<i>.key (privswarm keys init) for MAVLink "
                                                  "signing; default: new keys for this run, in a "
                                                  "temporary directory.")] = None,
    insecure_mavlink: Annotated[bool, typer.Option("--insecure-mavlink", help="No MAVLink signing: anyone who "
                                                   "reaches the ports can command the UAVs. Tests only.")] = False,
    trace: Annotated[Path | None, typer.Option("--trace", help="Write the ground-truth trace (JSONL: positions, "
                                               "power, energy, obstacles, no-fly zones, collisions) here; see "
                                               "scenarios/sim/trace.py.")] = None,
    trace_hz: Annotated[float, typer.Option("--trace-hz", min=0.1, max=100.0, help="Trace samples per simulated "
                                            "second.")] = 10.0,
    quiet: Annotated[bool, typer.Option("--quiet", help="No per-second status lines (the final report "
                                        "only).")] = False,
    status_every: Annotated[float, typer.Option("--status-every", min=1.0, help="Simulated seconds between "
                                                "status lines (a long run's log, e.g. docker compose logs).")] = 1.0,
    camera_listen: Annotated[str | None, typer.Option("--camera-listen", help="Render each UAV's forward camera "
                                                      "(RGB + segmentation, scenarios.sim.camera) and publish the "
                                                      "frames on Zenoh, listening on this tcp HOST:PORT for the "
                                                      "nodes (needs offscreen GL: MUJOCO_GL=egl).")] = None,
    camera_hz: Annotated[float, typer.Option("--camera-hz", min=0.1, max=30.0, help="Camera frames per simulated "
                                             "second per UAV.")] = 2.0,
) -> None:
    """Run the world and print a one-line status per UAV every simulated second."""
    if camera_listen is not None:
        from scenarios.sim.camera import rendering_unavailable  # sets MUJOCO_GL=egl unless chosen, before mujoco loads

        reason = rendering_unavailable()
        if reason is not None:
            typer.echo(f"swarm-sim: --camera-listen: {reason}", err=True)
            raise typer.Exit(code=2)
    from scenarios.sim.demo_flight import DemoFlight
    from scenarios.sim.swarm_sim import SwarmSim
    from uav_node.world.scenario import ScenarioError

    try:
        sim = SwarmSim(scenario, seed=seed, cameras=camera_listen is not None)
    except ScenarioError as exc:
        typer.echo(f"swarm-sim: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    swarm = None
    run_keys: Path | None = None
    if mavlink:
        from protocol.pki.mavlink_keys import MavlinkKeyError
        from scenarios.sim.mavlink_vehicle import MavlinkSwarm

        if not insecure_mavlink and keys_dir is None:
            from protocol.pki.mavlink_keys import create_mavlink_keys

            run_keys = Path(tempfile.mkdtemp(prefix="swarm-sim-keys-"))  # mode 0700, removed at exit
            create_mavlink_keys(run_keys, sim.n, swarm_key=False)  # vehicles never hold the swarm key
            keys_dir = run_keys
            typer.echo(f"MAVLink: no --keys-dir, signing with new keys for this run in {run_keys} (removed at exit)")
        try:
            swarm = MavlinkSwarm(sim, base_port=base_port, host=bind, key_dir=keys_dir, insecure=insecure_mavlink)
        except (MavlinkKeyError, OSError) as exc:
            _remove(run_keys)
            typer.echo(f"swarm-sim: MAVLink: {exc}", err=True)
            raise typer.Exit(code=2) from exc
        if insecure_mavlink:
            typer.echo("WARNING: --insecure-mavlink: MAVLink signing is OFF; anyone who can reach these UDP ports "
                       "can arm, fly and land the UAVs", err=True)
        for i, (host, port) in enumerate(swarm.addresses):
            typer.echo(f"MAVLink uav-{i}: udp {host}:{port} system id {i + 1} "
                       f"({'signed' if swarm.signed else 'UNSIGNED'})")
    flight = None if idle else DemoFlight(sim)
    tracer = None
    if trace is not None:
        from scenarios.sim.trace import TraceWriter

        tracer = TraceWriter(trace, sim, trace_hz)
    camera = None
    if camera_listen is not None:
        from scenarios.sim.camera import CameraPublisher

        try:
            camera = CameraPublisher(sim, camera_listen, camera_hz)
        except Exception as exc:  # zenoh.ZError (port taken, bad address) or ValueError
            if tracer is not None:
                tracer.close(sim)
            if swarm is not None:
                swarm.close()
            _remove(run_keys)
            typer.echo(f"swarm-sim: camera link on {camera_listen}: {exc}", err=True)
            raise typer.Exit(code=2) from exc
        typer.echo(f"camera: {sim.n} forward cameras at {camera_hz:g} Hz, frames on tcp/{camera_listen}")
    fine_ticks = swarm is not None or camera is not None  # the camera renders one UAV per tick (camera_link)
    second = round(1.0 / MAVLINK_SERVICE_S) if fine_ticks else 1  # ticks per simulated second
    seconds = 0
    ticks = 0

    def on_tick(s: SwarmSim) -> None:
        nonlocal ticks
        if swarm is not None:
            swarm.service()
        if tracer is not None:
            tracer.maybe_write(s)
        if camera is not None:
            camera.maybe_publish(s)
        nonlocal seconds
        ticks += 1
        if ticks % second:
            return
        if flight is not None:
            flight(s)
        seconds += 1
        if quiet or seconds % round(status_every):
            return
        typer.echo(f"t={s.time:7.1f} s")
        for state in s.states():
            typer.echo("  " + state.status_line())

    sc = sim.scenario
    typer.echo(f"{sc.name}: {sim.n} UAVs, {len(sc.buildings)} buildings, {len(sc.dynamic_obstacles)} moving "
               f"obstacles, wind {tuple(sc.wind.mean)} m/s NED, seed {seed}")
    stats = None
    # Explicit handlers: a process started with SIGINT ignored (e.g. from a background job, as CI may do)
    # would otherwise ignore Ctrl-C, and SIGTERM would kill it without the final report.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)
    terminated = False
    try:
        stats = sim.run(duration, realtime=realtime, on_tick=on_tick,
                        tick_s=MAVLINK_SERVICE_S if fine_ticks else 1.0)
    except _Terminated:  # SIGTERM (docker stop, a supervisor): the service was asked to stop; report, exit 0
        terminated = True
        typer.echo(f"stopped (SIGTERM) at t={sim.time:.1f} s; collisions {int(sim.collisions.sum())}")
    except KeyboardInterrupt:  # Ctrl-C / SIGINT: stop cleanly and still report, exit 130
        typer.echo(f"interrupted at t={sim.time:.1f} s; collisions {int(sim.collisions.sum())}")
    finally:
        if tracer is not None:
            tracer.close(sim)
        try:
            if swarm is not None:
                swarm.close()
        finally:
            if camera is not None:
                camera.close()
            _remove(run_keys)
    if stats is not None:
        typer.echo(f"ran {stats.sim_seconds:.1f} simulated s in {stats.wall_seconds:.1f} wall s "
                   f"({stats.speedup:.1f}x real time); collisions {int(sim.collisions.sum())}")
    if camera is not None:
        typer.echo(f"camera: published {camera.frames} frames")
    if swarm is not None:
        for v in swarm.vehicles:
            c = v.counters
            typer.echo(f"MAVLink uav-{v.drone.index}: accepted {c.accepted}, commands {c.commands}, rejected "
                       f"{c.rejected} (unsigned {c.unsigned}, bad signature {c.bad_signature}, replayed "
                       f"{c.replayed}, stale {c.stale_timestamp}, malformed {c.malformed}), unknown {c.unknown}")
    if stats is None and not terminated:
        raise typer.Exit(code=130)


class _Terminated(Exception):
    """SIGTERM, raised in the main thread at its next bytecode (as SIGINT's KeyboardInterrupt is)."""


def _terminate(signum, frame) -> None:  # noqa: ARG001
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second SIGTERM must not break the clean-up
    raise _Terminated()


def _remove(directory: Path | None) -> None:
    if directory is not None:
        shutil.rmtree(directory, ignore_errors=True)
