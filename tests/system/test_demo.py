"""`privswarm demo`: a short secure mission through the real processes, its report, and a party killed mid-run.

The demo is started as the user starts it (the installed `privswarm` console script), so these tests
exercise the three party daemons over mutual TLS, swarm-sim with MAVLink 2 signing, the uav-node
processes with the secure source and the shipped command model, and the report written from what
those processes logged.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from scenarios.demo.metrics import formation_metrics, nfz_metrics, obstacle_metrics, read_jsonl, trajectory_metrics
from scenarios.demo.run import UAV_NODE_NICE
from tests.harness.daemons import script
from tests.system.conftest import alive, child_env
from uav_node.world.scenario import load_scenario

DEMO_TIMEOUT_S = 900


def test_readme_command_with_a_relative_report_writes_every_served_cycle(tmp_path):
    """The README's command form (`privswarm demo --report demo-report`, a relative path) from a directory that is
    neither the repo nor the deployment: the nodes' records must land in the report, with every cycle the parties
    served, and the end of the run prints the three summary lines and the report's path."""
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    proc = subprocess.run([script("privswarm"), "demo", "--scenario", "urban-2", "--max-cycles", "3",
                           "--report", "demo-report", "--no-progress"], capture_output=True, text=True, env=child_env(),
                          timeout=DEMO_TIMEOUT_S, cwd=cwd)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = cwd / "demo-report"
    assert f"report: {report / 'report.md'}" in proc.stdout
    tail = proc.stdout.splitlines()[-4:]
    assert tail[0].startswith("mission not completed (limit)"), tail  # --max-cycles stops it mid-mission
    assert tail[1].startswith("decision cycle: median ") and " over 6 cycles" in tail[1], tail
    assert tail[2] == "secure = plaintext: 6 of 6 cycles (100.0 %)", tail
    for name in ("metrics.json", "cycles.json", "report.md", "trajectories_3d.png", "formation_spacing.png",
                 "latency_breakdown.png", "communication.png"):
        assert (report / name).stat().st_size > 100, name
    metrics = json.loads((report / "metrics.json").read_text())
    (m,) = metrics["missions"]
    rows = json.loads((report / "cycles.json").read_text())["0"]
    run_dir = Path(m["run"]["run_dir"])

    # Every process exited and none is left behind.
    procs = m["run"]["processes"]
    assert set(procs) == {"operator-station-0", "operator-station-1", "compute-server", "swarm-sim", "uav-0",
                          "uav-1"}
    assert not [n for n, p in procs.items() if alive(p["pid"])]
    assert all(p["cpu_s"] > 0 and p["peak_rss_mb"] > 10 for p in procs.values()), procs
    assert {n: p["nice"] for n, p in procs.items()} == {n: UAV_NODE_NICE if n.startswith("uav-") else 0
                                                          for n in procs}

    # Stopped by --max-cycles before its mission ended, an airborne node told its UAV to hold, not to land.
    ends = [r for u in range(2) for r in read_jsonl(run_dir / "uav-logs" / f"uav-{u}.jsonl") if r["type"] == "end"]
    assert len(ends) == 2 and all(e["on_shutdown"] in ([], ["hold:ACCEPTED"]) for e in ends), ends
    assert any(e["on_shutdown"] for e in ends), ends

    # Every request the parties served (their own batch_done lines) is a row of the report.
    served = [rid for line in (run_dir / "logs" / "operator-station-0.log").read_text().splitlines()
              if "event=batch_done" in line for rid in line.split(" ids=")[1].split(" ")[0].split(",") if rid]
    assert len(served) == len(set(served)) == 6
    assert m["records"]["requests_served"] == 6 and m["records"]["served_not_recorded"] == 0

    # Three cycles per node, each through the secure path, each joined with the parties' batch records.
    assert m["cycles"] == len(rows) == 6
    assert m["every_cycle_parsed_or_refused_with_reason"]
    for row in rows:
        assert row["parsed"] or (row["decision"] == "refused" and row["refusal_reason"]), row
        assert row["batch_size"] >= 1 and row["rounds"] > 100, row
        assert set(row["mpc_bytes"]) == {"0", "1", "2"}
        assert row["decision_ms"] == pytest.approx(sum(row["latency_ms"].values()), abs=0.01)
        assert row["latency_ms"]["mpc_decode"] > 0 and row["latency_ms"]["mpc_prefill"] > 0
        assert len(row["upload_bytes"]) == 3 and min(row["upload_bytes"]) > 0
        # the prompt's one-hot goes bit-packed, once: a seed + T*V/8 bytes to party 1 (which relays the component
        # to party 2), seeds only to parties 0 and 2
        packed = (row["prompt_tokens"] * 2048 + 7) // 8
        assert packed < row["upload_bytes"][1] < packed + 2048
        assert row["upload_bytes"][0] < 2048 and row["upload_bytes"][2] < 2048
    # Per-phase bytes add up to the totals: rows -> mission totals, and each batch's phases -> its total.
    for p in range(3):
        total = sum(row["mpc_bytes"][str(p)]["total"] for row in rows)
        assert m["communication_bytes"][f"party{p}"]["total"] == pytest.approx(total, abs=len(rows))
        phases = sum(m["communication_bytes"][f"party{p}"][k] for k in ("setup", "input", "prefill", "decode"))
        assert phases == pytest.approx(total, rel=1e-6)
        assert sum(row["upload_bytes"][p] for row in rows) == m["communication_bytes"][f"uav->party{p}"]["upload"]
    pair_total = sum(m["communication_by_pair_bytes"].values())
    party_total = sum(m["communication_bytes"][f"party{p}"]["total"] for p in range(3))
    assert pair_total == pytest.approx(party_total, abs=10)

    # The secure path gave the plaintext model's commands (the MPC-aware functions are exact here).
    pc = m["plaintext_check"]
    assert pc["cycles"] == 6 and pc["agreement"] == 1.0

    # Ground truth from the simulator: collisions in the metrics are the trace's.
    trace = read_jsonl(run_dir / "trace.jsonl")
    assert m["collisions"]["count"] == sum(1 for x in trace if x["type"] == "collision")
    assert trace[0]["type"] == "header" and trace[-1]["type"] == "end"

    # Texts stay in the UAV's own log: neither the captions nor the commands reach the report.
    records = [r for u in range(2) for r in read_jsonl(run_dir / "uav-logs" / f"uav-{u}.jsonl") if "caption" in r]
    assert len(records) == 6
    published = (report / "metrics.json").read_text() + (report / "cycles.json").read_text() + (
        report / "report.md").read_text()
    for r in records:
        assert r["caption"] not in published and r["command"] not in published
    text = (report / "report.md").read_text()
    assert "Table II" in text and "Table III" in text and "| 2 |" in text

    # `privswarm report` rebuilds the same figures from the run directory alone.
    from scenarios.demo.run import rebuild_report

    again = rebuild_report(report, plaintext_check=False)["missions"][0]
    for key in ("cycles", "decisions", "communication_bytes", "trajectory", "formation", "collisions", "no_fly_zones"):
        assert json.loads(json.dumps(again[key], default=str)) == m[key], key

    # ... also from a moved copy (the run directory is where run.json is now); and a copy whose node records are
    # gone is refused with a message naming where it looked, not reported as an empty mission.
    moved = tmp_path / "moved-report"
    shutil.copytree(report, moved)
    rebuilt = subprocess.run([script("privswarm"), "report", "moved-report", "--no-plaintext-check"],
                             capture_output=True, text=True, env=child_env(), timeout=300, cwd=tmp_path)
    assert rebuilt.returncode == 0, rebuilt.stdout[-2000:] + rebuilt.stderr[-2000:]
    assert json.loads((moved / "metrics.json").read_text())["missions"][0]["cycles"] == 6
    for f in (moved / "mission" / "uav-logs").glob("*.jsonl"):
        f.unlink()
    empty = subprocess.run([script("privswarm"), "report", str(moved), "--no-plaintext-check"],
                           capture_output=True, text=True, env=child_env(), timeout=300, cwd=tmp_path)
    assert empty.returncode == 1, empty.stdout[-2000:] + empty.stderr[-2000:]
    assert f"no node's records could be read: looked for uav-N.jsonl in {moved / 'mission' / 'uav-logs'}" in \
        empty.stderr, empty.stderr
    assert "the parties served 6 request(s)" in empty.stderr, empty.stderr


def test_killing_a_party_ends_the_demo_with_a_clear_message_and_no_orphans(tmp_path):
    report = tmp_path / "report"
    demo = subprocess.Popen([script("privswarm"), "demo", "--scenario", "urban-2", "--max-cycles", "50",
                             "--report", str(report), "--no-progress", "--no-plaintext-check"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(), cwd=tmp_path)
    try:
        pid_file = report / "mission" / "processes.json"
        deadline = time.monotonic() + 180
        while True:  # wait until both nodes run and one has asked the parties for a command
            assert demo.poll() is None, demo.stdout.read()
            assert time.monotonic() < deadline, "the demo did not start its nodes in time"
            table = json.loads(pid_file.read_text()) if pid_file.exists() else {}
            log = report / "mission" / "logs" / "compute-server.log"
            if "uav-1" in table and log.exists() and "event=request" in log.read_text():
                break
            time.sleep(0.5)
        os.kill(table["compute-server"]["pid"], signal.SIGKILL)
        out, _ = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 1, out
    assert "compute-server died (killed by SIGKILL); stopping the demo" in out, out
    deadline = time.monotonic() + 10
    while [n for n, e in table.items() if alive(e["pid"])] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [n for n, e in table.items() if alive(e["pid"])], "orphaned processes"
    run = json.loads((report / "mission" / "run.json").read_text())
    assert run["ended"] == "failed" and run["processes"]["compute-server"]["exit"] == "killed by SIGKILL"
    assert (report / "report.md").exists()  # what was flown before the failure is still reported


# ---------------------------------------------------------------- metric definitions on hand-made traces


def _sample(t, pos, landed=None, nfz=None, obstacles=()):
    n = len(pos)
    return {"type": "sample", "t": t, "pos": pos, "landed": landed or [False] * n, "nfz": nfz or [[] for _ in pos],
            "obstacles": list(obstacles)}


def test_trajectory_error_is_the_distance_to_the_approved_polyline_until_the_nodes_last_cycle():
    recs = {0: [
        {"type": "cycle", "t_vehicle": 0.0, "decision": "approved", "position": [0, 0, -10],
         "plan_waypoints": [[10, 0, -10]], "timings_ms": {"cycle": 100}},
        {"type": "cycle", "t_vehicle": 5.0, "decision": "continue", "position": [5, 0, -10],
         "timings_ms": {"cycle": 100}},
    ]}
    samples = [_sample(1.0, [[2, 1, -10]]), _sample(2.0, [[4, -2, -10]]), _sample(9.0, [[4, 40, -10]])]
    out = trajectory_metrics(recs, samples)
    assert out["error_m"]["n"] == 2  # the sample after the last cycle (+ its duration) is not judged
    assert out["error_m"]["mean"] == pytest.approx(1.5)
    assert out["error_m"]["max"] == pytest.approx(2.0)


def test_trajectory_error_follows_the_failsafe_return_of_a_refused_command():
    """A command refused below the return reserve sends the vehicle home on the node's own plan: that plan is
    the reference (not holding where it was refused), and a later refusal that keeps the return keeps it."""
    recs = {0: [
        {"type": "cycle", "t_vehicle": 0.0, "decision": "refused", "refusal_reason": "low_battery",
         "position": [10, 0, -20], "failsafe": "low_battery_return", "plan_waypoints": [[0, 0, -20], [0, 0, -5]],
         "timings_ms": {"cycle": 100}},
        {"type": "cycle", "t_vehicle": 4.0, "decision": "refused", "refusal_reason": "low_battery",
         "position": [6, 0, -20], "failsafe": "low_battery_return", "kept": "Return to home",
         "timings_ms": {"cycle": 100}},
        {"type": "cycle", "t_vehicle": 8.0, "decision": "refused", "refusal_reason": "into_building",
         "position": [2, 0, -20], "timings_ms": {"cycle": 100}},
    ]}
    samples = [_sample(2.0, [[8, 1, -20]]), _sample(6.0, [[4, 0, -21]]), _sample(8.05, [[2, 0.5, -20]])]
    out = trajectory_metrics(recs, samples)
    assert out["error_m"]["n"] == 3
    assert out["error_m"]["max"] == pytest.approx(1.0)  # on the way home, 1 m off it; then held, 0.5 m off
    assert out["error_m"]["mean"] == pytest.approx((1.0 + 1.0 + 0.5) / 3, abs=1e-3)


def test_trajectory_error_takes_a_decision_from_when_and_where_the_node_judged_it():
    """The secure demo, cycle 3: a take-off caption at 17.6 m, refused 13 s later at 25 m, held there.  Until the
    judgement the vehicle flies the previous plan; the hold is at the judged position, not the caption's."""
    recs = {0: [
        {"type": "cycle", "t_vehicle": 0.0, "decision": "approved", "position": [0, 0, 0],
         "judged_at": {"t_vehicle": 2.0, "position": [0, 0, 0]}, "plan_waypoints": [[0, 0, -25]],
         "timings_ms": {"cycle": 2100}},
        {"type": "cycle", "t_vehicle": 10.0, "decision": "refused", "refusal_reason": "wrong_flight_state",
         "position": [0, 0, -17.6], "judged_at": {"t_vehicle": 23.0, "position": [0, 0, -25]},
         "timings_ms": {"cycle": 13100}},
    ]}
    samples = [_sample(1.0, [[0, 0, 0]]), _sample(12.0, [[0.5, 0, -20]]), _sample(23.05, [[0, 0.2, -25]])]
    out = trajectory_metrics(recs, samples)
    assert out["error_m"]["n"] == 2  # before the first judgement no plan is in force
    assert out["error_m"]["max"] == pytest.approx(0.5)  # climbing on the take-off plan, 0.5 m off it
    assert out["error_m"]["mean"] == pytest.approx((0.5 + 0.2) / 2)


def test_formation_error_compares_pair_distances_with_the_formation_in_force():
    from types import SimpleNamespace

    line = SimpleNamespace(shape="line", spacing=6.0, heading_deg=0.0)  # slots at y = 0, +6, -6
    recs = {u: [{"type": "cycle", "t_vehicle": 0.0, "phase": "transit"},
                {"type": "cycle", "t_vehicle": 10.0, "phase": "returning"}] for u in range(3)}
    samples = [_sample(1.0, [[0, 0, -20], [0, 6.5, -20], [0, -6, -20]]),
               _sample(11.0, [[0, 0, -20], [0, 2, -20], [0, 30, -20]])]  # not in formation any more
    out = formation_metrics(recs, samples, line)
    assert out["pair_samples"] == 3
    errors = [0.5, 0.0, 0.5]  # pairs (0, 1), (0, 2), (1, 2): 6.5 - 6, 6 - 6, 12.5 - 12
    assert out["spacing_error_mean_abs_m"] == pytest.approx(np.mean(np.abs(errors)), abs=1e-3)
    assert out["spacing_std_m"] == pytest.approx(float(np.std(errors)), abs=1e-3)
    assert out["min_separation_m"] == pytest.approx(2.0)  # separation counts every airborne sample
    # an approved SetFormation changes the reference: a V of 6 m has different slot distances than the line
    recs[0].insert(1, {"type": "cycle", "t_vehicle": 0.5, "phase": "transit", "decision": "approved",
                       "command_kind": "formation",
                       "command": "Form a V formation with 6 m spacing, heading 0 degrees"})
    changed = formation_metrics(recs, samples, line)
    assert changed["pair_samples"] == 3 and changed["spacing_error_mean_abs_m"] != out["spacing_error_mean_abs_m"]


def test_formation_error_keeps_judging_the_members_left_when_one_goes_home():
    from types import SimpleNamespace

    line = SimpleNamespace(shape="line", spacing=6.0, heading_deg=0.0)  # slots at y = 0, +6, -6
    recs = {u: [{"type": "cycle", "t_vehicle": 0.0, "phase": "transit"}] for u in range(3)}
    recs[1].append({"type": "cycle", "t_vehicle": 5.0, "phase": "returning"})
    samples = [_sample(1.0, [[0, 0, -20], [0, 6.5, -20], [0, -6, -20]]),
               _sample(6.0, [[0, 0, -20], [40, 40, -20], [0, -7, -20]]),  # member 1 flies home
               _sample(9.0, [[0, 0, -20], [40, 40, 0], [0, -5, -20]], landed=[False, True, False])]
    out = formation_metrics(recs, samples, line)
    # sample 1: three pairs as before; samples 2 and 3: only the pair (0, 2), against their own slots (6 m apart)
    errors = [0.5, 0.0, 0.5, 1.0, -1.0]
    assert out["pair_samples"] == 5
    assert out["spacing_error_mean_m"] == pytest.approx(np.mean(errors), abs=1e-3)
    assert out["spacing_std_m"] == pytest.approx(float(np.std(errors)), abs=1e-3)
    assert out["nearest_neighbour_m"]["n"] == 3 + 2 + 2


def test_no_fly_zone_incursions_count_entries_not_samples():
    samples = [_sample(t, [[0, 0, -20]], nfz=[z]) for t, z in
               [(0.0, []), (0.1, ["NFZ-1"]), (0.2, ["NFZ-1"]), (0.3, []), (0.4, ["NFZ-1"])]]
    out = nfz_metrics(samples)
    assert out["incursions"] == 2
    assert out["seconds_inside"] == pytest.approx(0.3)


def test_obstacle_encounters_and_avoidance():
    sc = load_scenario("urban-2")
    k, b = max(enumerate(sc.buildings), key=lambda kb: kb[1].height)
    near = [b.x, b.y, -(b.height + 4.0)]  # 4 m above the tallest roof: within the radius of that building only
    far = [b.x, b.y, -(b.height + 40.0)]
    movers = [[0, 0, 0]] * len(sc.dynamic_obstacles)
    samples = [_sample(t, [p], obstacles=movers) for t, p in [(0, far), (1, near), (2, near), (3, far), (4, near)]]
    name = b.name or f"building{k}"
    clean = obstacle_metrics(sc, samples, [])
    assert clean["encounters"] == 2 and clean["avoided"] == 2 and clean["by_obstacle"] == {name: 2}
    hit = obstacle_metrics(sc, samples, [{"t": 1.5, "uav": 0, "other": f"building{k}", "speed": 2.0}])  # geom name
    assert hit["avoided"] == 1 and hit["success_rate"] == 0.5


def test_ctrl_c_stops_every_process_and_still_reports(tmp_path):
    """SIGINT (what Ctrl-C sends) mid-mission; the expert source keeps this one free of the parties."""
    report = tmp_path / "report"
    demo = subprocess.Popen([script("privswarm"), "demo", "--scenario", "urban-2", "--source", "expert",
                             "--report", str(report), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(), cwd=tmp_path)
    try:
        records = report / "mission" / "uav-logs" / "uav-1.jsonl"
        deadline = time.monotonic() + 120
        while not (records.exists() and '"type": "cycle"' in records.read_text()):
            assert demo.poll() is None, demo.stdout.read()
            assert time.monotonic() < deadline, "no decision cycle within 120 s"
            time.sleep(0.3)
        table = json.loads((report / "mission" / "processes.json").read_text())
        demo.send_signal(signal.SIGINT)
        out, _ = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 1 and "interrupted (Ctrl-C or SIGTERM): stopping every process" in out, out
    assert set(table) == {"swarm-sim", "uav-0", "uav-1"}
    assert not [n for n, e in table.items() if alive(e["pid"])], "orphaned processes"
    assert (report / "report.md").exists() and json.loads((report / "metrics.json").read_text())["missions"]


def test_scale_flies_each_size_and_plots_the_figures(tmp_path):
    report = tmp_path / "scale"
    done = subprocess.run([script("privswarm"), "scale", "--sizes", "2,3", "--source", "expert", "--max-cycles", "2",
                           "--report", str(report), "--no-progress"], capture_output=True, text=True, env=child_env(),
                          timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    rows = json.loads((report / "scaling.json").read_text())
    assert [r["uavs"] for r in rows] == [2, 3]
    for r in rows:
        m = json.loads((report / f"size-{r['uavs']}" / "metrics.json").read_text())["missions"][0]
        assert r["cycles"] == m["cycles"] == 2 * r["uavs"]
        assert m["run"]["n_uavs"] == r["uavs"]
    assert (report / "scaling.png").stat().st_size > 1000
    text = (report / "report.md").read_text()
    assert "| 2 |" in text and "| 3 |" in text


def test_progress_counts_take_off_steps_return_and_landing_and_estimates_time_left_from_the_pace():
    from scenarios.demo.progress import mission_progress, time_left_s

    plan = {"steps": 5}
    assert mission_progress({**plan, "phase": "on_ground", "reached": 0}) == 0.0
    assert mission_progress({**plan, "phase": "formation_change", "reached": 0}) == 1 / 8  # airborne: take-off done
    assert mission_progress({**plan, "phase": "transit", "reached": 3}) == 4 / 8
    assert mission_progress({**plan, "phase": "returning", "reached": 2}) == 6 / 8  # sent home early: steps skipped
    assert mission_progress({**plan, "phase": "at_home", "reached": 5}) == 7 / 8
    assert mission_progress({**plan, "phase": "at_home", "reached": 5, "ended": True}) == 1.0
    assert time_left_s([0.0, 0.0], 30.0) is None
    assert time_left_s([0.5, 0.25], 60.0) == pytest.approx(60.0 * (1 - 0.375) / 0.375)
    assert time_left_s([1.0, 1.0], 60.0) == 0.0
