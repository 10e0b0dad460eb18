"""`privswarm bench mission`: one secure mission cycle across the compose topology in namespaces, per profile.

The same run as tests/system/test_netns_mission.py (scenarios.testbed.netns.ComposeNetns with mission=True: the compose
commands of the three parties, swarm-sim and uav-0 .. uav-(n-1), each in its own namespace, the shipped
default model served from weight shares), under the profile given from the start: it waits until every UAV
has flown its first secure command (scenarios.testbed.netns_mission) and reports, per UAV, that cycle as the node
recorded it (caption to command sent over MAVLink, and its share_wait: sharing, the parties' session,
results) beside the parties' public figures of the batch it ran in (rounds, session ms at party 0, prefill
and decode ms, batch size), and whether the command equals the MPC-aware plaintext model's for the same
caption.  Prints the machine and its load, writes JSON.  Root needed (ip netns).

    privswarm bench mission --profile wan
    privswarm bench mission --profile lan --json bench-results/netns-mission-lan.json

A benchmark: it prints figures and never asserts (under wan one cycle takes minutes, too long for the tests).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from protocol.bench.ops import machine_facts, write_report
from scenarios.demo.metrics import cycle_rows, party_batches
from scenarios.testbed.netns import PROFILES, ComposeNetns
from scenarios.testbed.netns_mission import fly_until_commands_flown, read_all

DEFAULT_TIMEOUT_S = 3600.0
"""From the nodes' start to every UAV's first flown command: under wan a batch of the shipped model is ~5k
rounds x (20 ms one-way delay + the computation), i.e. minutes; room for a loaded machine."""


def run(profile: str, uavs: int, timeout_s: float, json_path: Path | None) -> dict:
    from command_model import DEFAULT_MODEL_DIR
    from uav_node.command_source import PlaintextSource

    load_start = [round(v, 2) for v in os.getloadavg()]
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="privswarm-netns-mission-") as tmp:
        h = ComposeNetns(Path(tmp) / "run", uavs=uavs, profile=profile, mission=True)
        h.start()
        try:
            startup_s = time.monotonic() - started
            watch = fly_until_commands_flown(h, timeout_s)
            h.stop_mission()
            read_all(h, watch)
            batches = party_batches(h.logs)
        finally:
            h.close()
    plaintext = PlaintextSource(DEFAULT_MODEL_DIR)
    rows = []
    for u, flown in sorted(watch.flown.items()):
        rec = flown.record
        (row,) = cycle_rows([rec], batches)
        leader = batches[0].get(rec["request_id"][:16])
        rows.append({
            "uav": u, "cycle": rec["cycle"], "command": rec["command"],
            "same_as_plaintext": rec["command"] == plaintext.command(rec["caption"]).text,
            "cycle_s": round(rec["timings_ms"]["cycle"] / 1e3, 3),
            "share_wait_s": round(rec["timings_ms"]["share_wait"] / 1e3, 3),
            "latency_ms": row["latency_ms"], "batch_size": row.get("batch_size"), "rounds": row.get("rounds"),
            "session_s_party0": None if leader is None else round(leader["ms"] / 1e3, 3),
            "ms_per_round": None if leader is None else round(leader["ms"] / leader["stats"]["rounds"], 2),
            "upload_bytes": rec["upload_bytes"], "result_bytes": rec["result_bytes"],
            "progress_m": round(flown.progress_m, 2)})
    machine = machine_facts()
    machine["transport"] = ("3 party daemons, swarm-sim and the UAV nodes each in its own network namespace "
                            "(scenarios.testbed.netns); zenoh mTLS through the delay relay, tbf rate on every veth")
    machine["load_average_at_start"] = load_start
    machine["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]  # other work on the machine
    report = {"profile": {"name": profile, **vars(PROFILES[profile])}, "uavs": uavs, "model": str(DEFAULT_MODEL_DIR),
              "machine": machine, "startup_s": round(startup_s, 1), "mission_wall_s": round(watch.wall_s, 1),
              "cycles": rows, "wall_s": round(time.monotonic() - started, 1)}
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']}, python "
          f"{machine['python']}, load average {load_start} at the start, {machine['load_average_at_end']} at the end")
    print(f"profile {profile}: {vars(PROFILES[profile])}; start-up {startup_s:.0f} s, first flown command of every "
          f"UAV after {watch.wall_s:.0f} s")
    for r in rows:
        print(f"  uav-{r['uav']}: {r['command']!r} (cycle {r['cycle']}, same as plaintext: {r['same_as_plaintext']}) "
              f"cycle {r['cycle_s']:.1f} s, share_wait {r['share_wait_s']:.1f} s; batch of {r['batch_size']}: "
              f"{r['rounds']} rounds, {r['session_s_party0']} s at party 0 ({r['ms_per_round']} ms per round); "
              f"moved {r['progress_m']:.1f} m toward the plan")
    return write_report(report, json_path)
