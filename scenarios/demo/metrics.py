"""Metrics of flown demo missions, from what the processes left in each run directory.

Sources (all written by the real processes, `scenarios.demo.run`):
- `uav-logs/uav-N.jsonl`: each node's per-cycle records (uav_node/node.py).  Caption and command
  texts are read here (to compare the secure and plaintext paths) but never copied into the output;
- `logs/<party>.log`: each party's `batch_done` lines: per MPC session the request ids it served and
  its public cost (rounds, bytes and wall ms per phase, bytes per peer; parties/daemon.py);
- `trace.jsonl`: the simulator's ground truth (scenarios/sim/trace.py);
- `run.json`: each process's exit, CPU seconds and peak RSS (scenarios/testbed/supervisor.py).

Definitions (also in the report):
- decision cycle latency: caption + state + tokenize + share_wait + reconstruct + parse + guard +
  MAVLink send (with its ACK), i.e. from the caption to the command sent; `share_wait` splits into
  MPC prefill and decode (the leader's measured phases of the batch the request ran in) and the
  rest (sharing at the source, the network, waiting for the batch, the result messages);
- MPC bytes per request: each party's bytes sent in the batch's session divided by the batch size
  (a batched forward shares every round among its requests);
- trajectory error: the distance from each trace sample of an airborne UAV to the polyline the
  guard approved (from the position at approval through the plan's waypoints; a refused command's
  plan is holding the position where it was refused, unless the node's failsafe flew a return home
  instead, whose plan it then is), while that plan is the latest decision.  A decision counts from
  when and where the node judged it (its `judged_at`), not from its caption: a secure command
  arrives ~15 s after the caption, and the vehicle flies the previous plan until then;
- formation spacing error: for each pair of airborne members that both fly a mission leg in formation
  (phase transit), their horizontal distance minus the distance between their slots in the formation in
  force (the scenario's, then the last approved SetFormation); mean, std and variance over pairs and samples.
  Slots keep the full swarm's indices (uav_node/world/geometry.py), so a member that went home leaves a gap and
  the others are still judged against their own slots;
- obstacle encounter: an airborne UAV within ENCOUNTER_RADIUS_M of a building box or a moving
  obstacle; avoided if the UAV had no contact with that obstacle during the encounter;
- energy: rotor + avionics energy drawn from each battery (the simulator's power model,
  scenarios/sim/battery.py) and compute energy = CPU seconds x CPU_WATTS_PER_CORE.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from protocol.pki.deployment import PARTY_ROLES

ENCOUNTER_RADIUS_M = 10.0  # the guard's obstacle clearance band (uav_node/guard.py keeps >= 5 m) doubled
CPU_WATTS_PER_CORE = 15.0
"""Estimated power of one busy server core (W): a 2-socket Xeon at ~200-250 W TDP over 16-28 cores is
~8-15 W/core; the upper end, so compute energy is not understated.  An estimate, not a measurement:
this VM exposes no RAPL counters.  Override with --cpu-watts."""
FORMATION_PHASES = ("transit",)  # flying the legs in formation (formation_change is the transient of forming)
MPC_PHASES = ("setup", "input", "prefill", "decode")  # the parties' top label paths (parties/daemon.py, gpt2.py)
LATENCY_PARTS = ("caption", "share", "mpc_prefill", "mpc_decode", "reconstruct", "guard", "mavlink")
_BATCH_RX = re.compile(r"event=batch_done session=(\S+) requests=(\d+) ms=(\S+) ids=(\S*) stats=(\{.*\})\s*$")


def read_jsonl(path: Path) -> list[dict]:
    out = []
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                line = line.strip()
                if line:
                    try:
                        out.append(json.loads(line))
                    except json.JSONDecodeError:
                        continue
    except FileNotFoundError:
        pass
    return out


def _pct(values: list[float], q: float) -> float | None:
    return None if not values else float(np.percentile(values, q))


def _summary(values: list[float], digits: int = 3) -> dict[str, Any]:
    if not values:
        return {"n": 0}
    r = lambda v: None if v is None else round(float(v), digits)  # noqa: E731
    return {"n": len(values), "mean": r(statistics.fmean(values)), "median": r(statistics.median(values)),
            "p95": r(_pct(values, 95)), "min": r(min(values)), "max": r(max(values))}


def party_batches(log_dir: Path) -> dict[int, dict[str, dict]]:
    """{party: {request id prefix: batch}} from each party's batch_done lines."""
    out: dict[int, dict[str, dict]] = {}
    for party, name in enumerate(PARTY_ROLES):
        by_request: dict[str, dict] = {}
        try:
            lines = (log_dir / f"{name}.log").read_text(errors="replace").splitlines()
        except FileNotFoundError:
            lines = []
        for line in lines:
            m = _BATCH_RX.search(line)
            if not m:
                continue
            try:
                stats = json.loads(m.group(5))
            except json.JSONDecodeError:
                continue
            batch = {"session": m.group(1), "size": int(m.group(2)), "ms": float(m.group(3)), "stats": stats}
            for rid in filter(None, m.group(4).split(",")):
                by_request[rid] = batch
        out[party] = by_request
    return out


def _phase(stats: dict, name: str, key: str) -> float:
    """A phase's rounds/bytes (summed over the label paths under it) or wall ms (inclusive: the phase's own
    path, e.g. "gpt2.generate/decode" or "input", whose time already contains its nested paths')."""
    phases = stats.get("phases", {})
    matching = {k: v for k, v in phases.items() if name in k.split("/")}
    if key == "ms":
        own = [v.get("ms", 0.0) for k, v in matching.items() if k.split("/")[-1] == name]
        return float(sum(own)) if own else float(max((v.get("ms", 0.0) for v in matching.values()), default=0.0))
    return float(sum(v.get(key, 0) for v in matching.values()))


def cycle_rows(records: list[dict], batches: dict[int, dict[str, dict]]) -> list[dict]:
    """One row per decision cycle that asked the source: latency parts, bytes, rounds, decision (no texts)."""
    rows = []
    for r in records:
        if r.get("type") != "cycle" or "caption" not in r:
            continue
        t = r.get("timings_ms", {})
        share_wait = t.get("share_wait")
        row: dict[str, Any] = {
            "uav": r["uav"], "cycle": r["cycle"], "t": r.get("t_vehicle"), "phase": r.get("phase"),
            "caption_chars": r.get("caption_chars"), "prompt_tokens": r.get("prompt_tokens"),
            "generated_tokens": r.get("generated_tokens"), "decision": r.get("decision"),
            "refusal_reason": r.get("refusal_reason"), "parsed": r.get("parsed"),
            "command_kind": r.get("command_kind"), "agrees_with_expert": r.get("agrees_with_expert"),
            "error_type": r.get("error_type"),
        }
        lat = {"caption": t.get("caption", 0.0) + t.get("state", 0.0) + t.get("observe", 0.0),
               "reconstruct": t.get("reconstruct_detokenize", 0.0), "guard": t.get("parse", 0.0) + t.get("guard", 0.0),
               "mavlink": t.get("mavlink_send", 0.0)}
        rid = (r.get("request_id") or "")[:16]
        batch = {p: batches.get(p, {}).get(rid) for p in range(3)} if rid else {}
        leader = batch.get(0)
        if share_wait is not None:
            lat["share"] = t.get("tokenize", 0.0) + share_wait
            if leader is not None:
                pre = _phase(leader["stats"], "prefill", "ms")
                dec = _phase(leader["stats"], "decode", "ms")
                lat["mpc_prefill"], lat["mpc_decode"] = pre, dec
                lat["share"] = max(0.0, lat["share"] - pre - dec)
        elif "generate" in t:  # the plaintext source: local generation in place of the MPC
            lat["share"] = t.get("tokenize", 0.0)
            lat["mpc_decode"] = t["generate"]
        row["latency_ms"] = {k: round(v, 3) for k, v in lat.items()}
        row["decision_ms"] = round(sum(lat.values()), 3)
        row["cycle_ms"] = t.get("cycle")
        if r.get("upload_bytes"):
            row["upload_bytes"] = r["upload_bytes"]
            row["result_bytes"] = r.get("result_bytes")
        if leader is not None:
            row["batch_size"] = leader["size"]
            row["rounds"] = leader["stats"].get("rounds")
            mpc = {}
            for p in range(3):
                b = batch.get(p)
                if b is None:
                    continue
                size = max(1, b["size"])
                mpc[str(p)] = {"input": _phase(b["stats"], "input", "bytes") / size,
                               "prefill": _phase(b["stats"], "prefill", "bytes") / size,
                               "decode": _phase(b["stats"], "decode", "bytes") / size,
                               "setup": _phase(b["stats"], "setup", "bytes") / size,
                               "total": float(b["stats"].get("bytes", 0)) / size,
                               "to": {k: v / size for k, v in b["stats"].get("bytes_to", {}).items()}}
            row["mpc_bytes"] = mpc
        rows.append(row)
    return rows


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(p - (a + s * ab)))


def _polyline_dist(p: np.ndarray, pts: np.ndarray) -> float:
    if len(pts) == 1:
        return float(np.linalg.norm(p - pts[0]))
    return min(_seg_dist(p, pts[k], pts[k + 1]) for k in range(len(pts) - 1))


def _box_dist(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def _in_force(record: dict) -> tuple[float, Any]:
    """(vehicle time, position) from which a cycle's decision is in force.

    A decision takes effect when the node judged it, from where the vehicle was then (uav_node/node.py records
    both as judged_at); until then the vehicle flies the previous plan.  A failsafe taken on the cycle's own
    state (lost link) has no later judgement: its caption time and position."""
    judged = record.get("judged_at") or {}
    return judged.get("t_vehicle", record["t_vehicle"]), judged.get("position", record.get("position"))


def trajectory_metrics(records_by_uav: dict[int, list[dict]], samples: list[dict]) -> dict:
    """Trajectory error against the approved plans (see the module docstring)."""
    errors: list[float] = []
    per_uav: dict[int, list[float]] = defaultdict(list)
    for uav, recs in records_by_uav.items():
        plans = []  # (t, polyline)
        for r in recs:
            if r.get("type") != "cycle" or r.get("t_vehicle") is None:
                continue
            t, pos = _in_force(r)
            if r.get("plan_waypoints"):  # an approved command, or a failsafe return the node flew on its own
                plans.append((t, np.array([pos] + r["plan_waypoints"], dtype=float)))
            elif r.get("landed") or r.get("kept"):  # on the ground, or a failsafe return already under way
                continue
            elif (r.get("decision") in ("refused", "observation_error")
                  or str(r.get("failsafe", "")).endswith("_hold")):
                plans.append((t, np.array([pos], dtype=float)))
        if not plans:
            continue
        times = [p[0] for p in plans]
        last = max((r for r in recs if r.get("type") == "cycle" and r.get("t_vehicle") is not None),
                   key=lambda r: r["t_vehicle"])
        # After the node's last cycle the vehicle flies what the node's shutdown told it (land, hold): no plan.
        until = last["t_vehicle"] + (last.get("timings_ms", {}).get("cycle") or 0.0) / 1e3
        for s in samples:
            if uav >= len(s["pos"]) or s["landed"][uav] or s["t"] > until:
                continue
            k = int(np.searchsorted(times, s["t"], side="right")) - 1
            if k < 0:
                continue
            d = _polyline_dist(np.asarray(s["pos"][uav], dtype=float), plans[k][1])
            errors.append(d)
            per_uav[uav].append(d)
    return {"error_m": _summary(errors), "per_uav_mean_m": {u: round(statistics.fmean(v), 3)
                                                             for u, v in sorted(per_uav.items()) if v}}


def _phase_at(records: list[dict], t: float) -> str | None:
    phase = None
    for r in records:
        if r.get("type") == "cycle" and r.get("t_vehicle") is not None:
            if r["t_vehicle"] > t:
                break
            phase = r.get("phase")
    return phase


def formation_timeline(records_by_uav: dict[int, list[dict]], initial) -> list[tuple[float, Any]]:
    """[(t, FormationLayout)]: the scenario's formation, then each approved SetFormation (any member's)."""
    from uav_node.language import commands as cmds
    from uav_node.world.geometry import FormationLayout

    out = [(-math.inf, FormationLayout.of(initial))] if initial is not None else []
    changes = []
    for recs in records_by_uav.values():
        for r in recs:
            if r.get("type") == "cycle" and r.get("decision") == "approved" and r.get("command_kind") == "formation":
                try:
                    t, _ = _in_force(r)
                    changes.append((t, FormationLayout.of(cmds.parse(r["command"]))))
                except (cmds.CommandParseError, KeyError, TypeError):
                    continue
    return out + sorted(changes, key=lambda c: c[0])


def _ideal_distances(layout, n: int) -> np.ndarray:
    """(n, n) distances between the members' slots of `layout` (heading does not change them)."""
    from uav_node.world.geometry import slot_body

    slots = np.array([slot_body(layout.shape, n, i, layout.spacing_m) for i in range(n)])
    return np.linalg.norm(slots[:, None, :] - slots[None, :, :], axis=-1)


def formation_metrics(records_by_uav: dict[int, list[dict]], samples: list[dict], initial=None) -> dict:
    """Formation keeping: for each pair of airborne members that both fly a formation phase, the horizontal
    distance minus the distance between their slots in the formation in force (rotation-free shape error),
    plus each such member's nearest-neighbour distance; and the minimum separation over all airborne samples.
    Members that left (home, inspecting, landed) drop out of the pairs instead of voiding the sample: the
    mission sends one UAV home early, which would otherwise leave no sample at all."""
    timeline = formation_timeline(records_by_uav, initial)
    errors: list[float] = []
    nn_all: list[float] = []
    min_sep = math.inf
    n = len(records_by_uav)
    cycles = {u: [r for r in recs if r.get("type") == "cycle" and r.get("t_vehicle") is not None]
              for u, recs in records_by_uav.items()}
    idx = dict.fromkeys(cycles, 0)
    phase = dict.fromkeys(cycles)
    for s in samples:
        pos = np.asarray(s["pos"], dtype=float)
        airborne = [i for i in range(len(pos)) if not s["landed"][i]]
        for u in cycles:  # advance each UAV's phase to this sample's time
            while idx[u] < len(cycles[u]) and cycles[u][idx[u]]["t_vehicle"] <= s["t"]:
                phase[u] = cycles[u][idx[u]].get("phase")
                idx[u] += 1
        if len(airborne) > 1:
            d3 = np.linalg.norm(pos[airborne][:, None, :] - pos[airborne][None, :, :], axis=-1)
            min_sep = min(min_sep, float(d3[np.triu_indices(len(airborne), 1)].min()))
        flying = [u for u in airborne if u < n and phase.get(u) in FORMATION_PHASES]
        if n < 2 or len(flying) < 2 or not timeline:
            continue
        layout = [lay for t, lay in timeline if t <= s["t"]][-1]
        d = np.linalg.norm(pos[flying][:, None, :2] - pos[flying][None, :, :2], axis=-1)
        ideal = _ideal_distances(layout, n)[np.ix_(flying, flying)]
        errors.extend((d - ideal)[np.triu_indices(len(flying), 1)].tolist())
        np.fill_diagonal(d, np.inf)
        nn_all.extend(float(x) for x in d.min(axis=1))
    return {
        "phases": list(FORMATION_PHASES), "pair_samples": len(errors),
        "spacing_error_mean_abs_m": round(statistics.fmean(abs(e) for e in errors), 3) if errors else None,
        "spacing_error_mean_m": round(statistics.fmean(errors), 3) if errors else None,
        "spacing_std_m": round(statistics.pstdev(errors), 3) if len(errors) > 1 else None,
        "spacing_variance_m2": round(statistics.pvariance(errors), 3) if len(errors) > 1 else None,
        "nearest_neighbour_m": _summary(nn_all),
        "min_separation_m": None if math.isinf(min_sep) else round(min_sep, 3),
    }


def obstacle_metrics(scenario, samples: list[dict], collisions: list[dict]) -> dict:
    """Encounters with buildings and moving obstacles, and how many ended without a contact."""
    # Identified by their MuJoCo geom names (scenarios/sim/mjcf.py), which is what a collision event names.
    boxes = []
    for k, b in enumerate(scenario.buildings):
        lo = np.array([b.x - b.size_x / 2, b.y - b.size_y / 2, -b.height])
        hi = np.array([b.x + b.size_x / 2, b.y + b.size_y / 2, 0.0])
        boxes.append((f"building{k}", lo, hi))
    movers = [f"obstacle{k}" for k in range(len(scenario.dynamic_obstacles))]
    names = {f"building{k}": b.name or f"building{k}" for k, b in enumerate(scenario.buildings)}
    names |= {f"obstacle{k}": o.name for k, o in enumerate(scenario.dynamic_obstacles)}
    active: dict[tuple[int, str], float] = {}
    encounters: list[dict] = []
    for s in samples:
        for u, p in enumerate(s["pos"]):
            p = np.asarray(p, dtype=float)
            near = set()
            if not s["landed"][u]:
                near |= {name for name, lo, hi in boxes if _box_dist(p, lo, hi) < ENCOUNTER_RADIUS_M}
                for name, q in zip(movers, s.get("obstacles", []), strict=False):
                    if float(np.linalg.norm(p - np.asarray(q))) < ENCOUNTER_RADIUS_M:
                        near.add(name)
            for name in near:
                active.setdefault((u, name), s["t"])
            for key in [k for k in active if k[0] == u and k[1] not in near]:
                encounters.append({"uav": u, "obstacle": key[1], "t0": active.pop(key), "t1": s["t"]})
    end_t = samples[-1]["t"] if samples else 0.0
    encounters += [{"uav": u, "obstacle": name, "t0": t0, "t1": end_t} for (u, name), t0 in active.items()]

    def hit(e: dict) -> bool:
        return any(c["uav"] == e["uav"] and c["other"] == e["obstacle"] and e["t0"] - 1.0 <= c["t"] <= e["t1"] + 1.0
                   for c in collisions)

    avoided = sum(1 for e in encounters if not hit(e))
    return {"encounter_radius_m": ENCOUNTER_RADIUS_M, "encounters": len(encounters), "avoided": avoided,
            "success_rate": None if not encounters else round(avoided / len(encounters), 4),
            "by_obstacle": dict(sorted(_count(names[e["obstacle"]] for e in encounters).items()))}


def failsafe_counts(records: list[dict]) -> dict[str, int]:
    """The failsafes the nodes took, by name: those of the decision cycle (in its records) and those of the failsafe
    timer while a command was awaited (records of their own, "type": "failsafe"; uav_node.failsafe)."""
    return _count(r["failsafe"] for r in records if r.get("type") in ("cycle", "failsafe") and r.get("failsafe"))


def _count(items) -> dict[str, int]:
    out: dict[str, int] = defaultdict(int)
    for x in items:
        out[x] += 1
    return dict(out)


def nfz_metrics(samples: list[dict]) -> dict:
    incursions, inside_s = 0, 0.0
    prev: dict[int, set] = defaultdict(set)
    period = None
    for k, s in enumerate(samples):
        if k:
            period = s["t"] - samples[k - 1]["t"]
        for u, zones in enumerate(s.get("nfz", [])):
            now = set(zones)
            incursions += len(now - prev[u])
            if now and period:
                inside_s += period
            prev[u] = now
    return {"incursions": incursions, "seconds_inside": round(inside_s, 2)}


def _plaintext_check(records: list[dict], model_dir: Path | None) -> dict:
    """Re-run the plaintext (MPC-aware) model on every secure cycle's caption: agreement and its latency.

    Greedy decoding is deterministic, so each distinct caption is run once (a UAV holding a leg captions the same
    text for many cycles); every cycle still counts, and the latency is over the distinct runs."""
    from command_model import DEFAULT_MODEL_DIR
    from uav_node.command_source import PlaintextSource

    source = PlaintextSource(Path(model_dir or DEFAULT_MODEL_DIR))
    same, total, latency, agree_expert = 0, 0, [], 0
    answers: dict[str, object] = {}
    for r in records:
        if r.get("type") != "cycle" or "caption" not in r or r.get("command") is None:
            continue
        res = answers.get(r["caption"])
        if res is None:
            res = answers[r["caption"]] = source.command(r["caption"])
            latency.append(sum(res.timings_ms.values()))
        total += 1
        same += res.text == r["command"]
        agree_expert += res.text == r.get("expert")
    return {"cycles": total, "distinct_captions": len(answers), "same_command": same,
            "agreement": round(same / total, 4) if total else None,
            "plaintext_agrees_with_expert": round(agree_expert / total, 4) if total else None,
            "plaintext_generate_ms": _summary(latency)}


def record_coverage(run_dir: Path, records: dict[int, list[dict]], rows: list[dict],
                    batches: dict[int, dict[str, dict]], source: str) -> dict:
    """Whether the nodes' records hold every cycle the parties served (so a report cannot be silently empty).

    Served requests are the request ids in the leader's (party 0's) batch_done lines; a cycle is recorded
    when a node's record carries its request id."""
    uav_logs = run_dir / "uav-logs"
    served = set(batches.get(0, {})) if source == "secure" else set()
    recorded = {(r.get("request_id") or "")[:16] for u in records for r in records[u]
                if r.get("type") == "cycle" and r.get("request_id")}
    return {"uav_logs": str(uav_logs), "party_logs": str(run_dir / "logs"),
            "nodes_with_records": sum(1 for recs in records.values() if recs), "nodes": len(records),
            "cycles_recorded": len(rows), "requests_served": len(served),
            "served_not_recorded": len(served - recorded)}


def coverage_problems(m: dict) -> list[str]:
    """What is missing from one mission's records, in words naming where it looked (empty when complete)."""
    rec = m["records"]
    problems = []
    if rec["nodes_with_records"] == 0:
        problems.append(f"no node's records could be read: looked for uav-N.jsonl in {rec['uav_logs']}")
    elif rec["cycles_recorded"] == 0:
        problems.append(f"the nodes recorded no decision cycle (records in {rec['uav_logs']})")
    if rec["served_not_recorded"]:
        problems.append(f"the parties served {rec['requests_served']} request(s) (batch_done lines in "
                        f"{rec['party_logs']}) but {rec['served_not_recorded']} of them are in no node's "
                        f"record in {rec['uav_logs']}")
    return problems


def run_metrics(run, *, plaintext_check: bool, model_dir: Path | None, cpu_watts: float,
                source: str = "secure") -> dict:
    from uav_node.world.scenario import load_scenario

    run_dir = Path(run.run_dir)
    scenario = load_scenario(run.scenario)
    records = {u: read_jsonl(run_dir / "uav-logs" / f"uav-{u}.jsonl") for u in range(run.n_uavs)}
    trace = read_jsonl(run_dir / "trace.jsonl")
    samples = [s for s in trace if s.get("type") == "sample"]
    collisions = [c for c in trace if c.get("type") == "collision"]
    end = next((x for x in trace if x.get("type") == "end"), None)
    batches = party_batches(run_dir / "logs")
    rows = [row for u in range(run.n_uavs) for row in cycle_rows(records[u], batches)]
    all_records = [r for u in range(run.n_uavs) for r in records[u]]
    decisions = _count(row["decision"] for row in rows)
    refusals = _count(row["refusal_reason"] for row in rows if row["refusal_reason"])
    failsafes = failsafe_counts(all_records)
    valid = sum(1 for row in rows if row["parsed"])
    answered = sum(1 for row in rows if row["parsed"] is not None)
    ended = {}
    for u, recs in records.items():
        last = next((r for r in reversed(recs) if r.get("type") == "cycle"), {})
        ended[u] = {"ended": bool(last.get("ended")), "end_reason": last.get("end_reason"),
                    "reached": last.get("reached"), "steps": last.get("steps"), "phase": last.get("phase")}
    steps = max((e["steps"] or 0) for e in ended.values()) if ended else 0
    completed = bool(ended) and all(e["ended"] for e in ended.values()) and any(
        (e["reached"] or 0) >= steps > 0 for e in ended.values())
    energy_j = (end or (samples[-1] if samples else {})).get("energy_j", [])
    procs = run.processes
    party_cpu = {n: p.get("cpu_s") for n, p in procs.items() if not n.startswith("uav-") and n != "swarm-sim"}
    commands = max(1, sum(1 for row in rows if row["decision"] not in ("source_error", "stopped")))
    compute_j = sum(v for v in party_cpu.values() if v) * cpu_watts
    latency = {part: _summary([row["latency_ms"][part] for row in rows if part in row["latency_ms"]])
               for part in LATENCY_PARTS}
    comm: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    pair: dict[str, float] = defaultdict(float)
    for row in rows:
        for p, up in enumerate(row.get("upload_bytes") or []):
            comm[f"uav->party{p}"]["upload"] += up
        for p, down in enumerate(row.get("result_bytes") or []):
            comm[f"party{p}->uav"]["result"] += down
        for p, b in (row.get("mpc_bytes") or {}).items():
            for phase in MPC_PHASES:
                comm[f"party{p}"][phase] += b[phase]
            comm[f"party{p}"]["total"] += b["total"]
            for q, v in b["to"].items():
                pair[f"{p}->{q}"] += v
    out = {
        "run": run.as_dict(), "source": source,
        "records": record_coverage(run_dir, records, rows, batches, source),
        "cycles": len(rows), "decisions": decisions, "refusals": refusals, "failsafes": failsafes,
        "command_validity": round(valid / answered, 4) if answered else None,
        "agreement_with_expert": round(sum(1 for row in rows if row["agrees_with_expert"]) / answered, 4)
        if answered else None,
        "every_cycle_parsed_or_refused_with_reason": all(
            row["parsed"] or row["decision"] in ("refused", "source_error", "stopped", "observation_error")
            and (row["refusal_reason"] or row["error_type"] or row["decision"] != "refused") for row in rows),
        "latency_ms": latency,
        # a cycle cut short by the source failing or by a stop signal sent no command: not a decision latency
        "decision_ms": _summary([row["decision_ms"] for row in rows
                                 if row["decision"] not in ("source_error", "stopped")]),
        "caption_chars": _summary([row["caption_chars"] for row in rows if row["caption_chars"] is not None]),
        "prompt_tokens": _summary([row["prompt_tokens"] for row in rows if row["prompt_tokens"] is not None]),
        "rounds_per_batch": _summary([row["rounds"] for row in rows if row.get("rounds") is not None]),
        "batch_size": _summary([row["batch_size"] for row in rows if row.get("batch_size") is not None]),
        "communication_bytes": {k: {kk: round(vv) for kk, vv in v.items()} for k, v in comm.items()},
        "communication_by_pair_bytes": {k: round(v) for k, v in sorted(pair.items())},
        "trajectory": trajectory_metrics(records, samples),
        "formation": formation_metrics(records, samples, scenario.mission.formation),
        "collisions": {"count": len(collisions), "by_other": _count(c["other"] for c in collisions),
                       "events": collisions[:50]},
        "obstacles": obstacle_metrics(scenario, samples, collisions),
        "no_fly_zones": nfz_metrics(samples),
        "mission": {"completed": completed, "steps": steps, "per_uav": ended,
                    "sim_seconds": samples[-1]["t"] if samples else None},
        "energy": {"rotor_j_per_uav": energy_j, "rotor_j_total": round(sum(energy_j), 1),
                   "compute_cpu_s_per_party": party_cpu, "cpu_watts_per_core": cpu_watts,
                   "compute_j_total": round(compute_j, 1), "compute_j_per_command": round(compute_j / commands, 2)},
        "memory_peak_mb": {n: p.get("peak_rss_mb") for n, p in procs.items()},
        "cycle_rows": rows,
    }
    if plaintext_check:
        out["plaintext_check"] = _plaintext_check(all_records, model_dir)
    return out


def mission_metrics(runs, settings, *, plaintext_check: bool = True, model_dir: Path | None = None,
                    cpu_watts: float = CPU_WATTS_PER_CORE) -> dict:
    per_run = [run_metrics(r, plaintext_check=plaintext_check and settings.source == "secure",
                           model_dir=model_dir, cpu_watts=cpu_watts, source=settings.source) for r in runs]
    return {"scenario": settings.scenario, "source": settings.source, "period_s": settings.period_s,
            "missions": per_run, "machine": _machine()}


def _machine() -> dict:
    import os
    import platform

    from protocol.bench.machine import cpu_model

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()}
