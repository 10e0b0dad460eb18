"""A short secure mission across the docker-compose topology in Linux network namespaces, under `lan`.

scenarios.testbed.netns.ComposeNetns(mission=True) runs, each in a namespace of its own, the compose commands of the
three party services, of `swarm-sim` and of `uav-0` and `uav-1` (`uav-node run --uav-id i --config
.../node.json`), with deploy/compose/{party,node}.json and what the compose `setup` service's `privswarm
deploy init` makes (certificates for the service names, the shipped model's weight shares, the UAVs'
tokenizer-only model directory).  Nothing is replaced: each node captions its state, shares the prompt at the
source, the parties generate under MPC with the shipped default model (command_model/default), the node
reconstructs, parses, guards and flies the command over signed MAVLink to the simulator in its namespace.

The checks read what the processes wrote (scenarios.testbed.netns_mission): each node's records and the simulator's
trace.  Each UAV's first flown command must equal what the MPC-aware plaintext model answers to the same
caption (uav_node.command_source.PlaintextSource, what the parties compute), its request must have been served
by all three parties, and the simulated vehicle must then have moved toward the plan.  One secure batch of the
shipped model takes well under a minute on loopback here (every request runs all 39 decode steps, ~24k rounds);
the whole module a few minutes.
"""

from __future__ import annotations

import pytest

from scenarios.testbed.netns_mission import MIN_PROGRESS_M, fly_until_commands_flown, read_all
from tests.harness.netns import require_netns, running_topology

UAVS = 2
MISSION_TIMEOUT_S = 420.0
"""From the nodes' start to both UAVs' first flown secure command: node start-up, one or two secure batches
(under a minute each on an idle machine: 39 fixed decode steps, more while other work shares the 2 cores) and
the climb."""


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    require_netns()
    with running_topology(tmp_path_factory.mktemp("netns-mission") / "run", uavs=UAVS, profile="lan",
                          mission=True) as h:
        watch = fly_until_commands_flown(h, MISSION_TIMEOUT_S)
        h.stop_mission()
        yield h, read_all(h, watch)


def test_the_mission_runs_the_compose_services_own_commands(mission):
    h, watch = mission
    assert [s.name for s in h.services] == ["operator-station-0", "operator-station-1", "compute-server",
                                            "uav-0", "uav-1", "swarm-sim"]
    assert len(set(h.ns.values())) == len(h.services)  # one namespace each
    children = h.sup.children
    assert list(children) == ["swarm-sim", "uav-0", "uav-1"]
    for s in [*h.uav_services, h.sim]:
        cmd = children[s.name].command
        assert cmd[:4] == ["ip", "netns", "exec", h.ns[s.name]]
        assert cmd[4].endswith("/" + s.command[0]) and len(cmd) - 4 == len(s.command)
        # the compose command, only its mounted paths moved to the work directory
        for ours, compose in zip(cmd[5:], s.command[1:], strict=True):
            assert ours == compose or compose.startswith(("/secrets", "/data", "/etc/privswarm")), (ours, compose)
    for u in (s.index for s in h.uav_services):
        start = next(r for r in watch.records[u] if r.get("type") == "start")
        assert start["source"] == "secure" and start["mavlink"] == f"swarm-sim:{14580 + u}"
        end = [r for r in watch.records[u] if r.get("type") == "end"]
        assert end and end[-1]["exit_code"] == 0 and "SIGTERM" in end[-1]["reason"], end
        assert children[f"uav-{u}"].returncode == 0, h.log(f"uav-{u}")[-3000:]


def test_each_uav_flies_the_secure_command_the_mpc_aware_plaintext_model_gives(mission):
    from command_model import DEFAULT_MODEL_DIR
    from scenarios.demo.metrics import party_batches
    from uav_node.command_source import PlaintextSource
    from uav_node.language import commands as cmds

    h, watch = mission
    plaintext = PlaintextSource(DEFAULT_MODEL_DIR)
    batches = party_batches(h.logs)
    assert set(watch.flown) == {0, 1}
    for u, flown in sorted(watch.flown.items()):
        rec = flown.record
        expected = plaintext.command(rec["caption"]).text
        assert rec["command"] == expected, (u, rec["caption"], rec["command"], expected)
        cmds.parse(rec["command"])  # the command language's strict parser
        assert rec["parsed"] and rec["timings_ms"]["share_wait"] > 0
        assert len(rec["upload_bytes"]) == 3 and min(rec["upload_bytes"]) > 0  # a share to each party
        # generated under MPC: each party's log names the request in a finished session
        rid = rec["request_id"][:16]
        for party in range(3):
            assert rid in batches[party], (u, party, rid, sorted(batches[party]))
        assert batches[0][rid]["stats"]["rounds"] > 0
        # and flown: the simulated vehicle (trace ground truth) moved toward the plan's first waypoint
        assert flown.progress_m >= MIN_PROGRESS_M, (u, rec["command"], flown)
        print(f"\nuav-{u}: {rec['command']!r} (cycle {rec['cycle']}) after {rec['timings_ms']['cycle'] / 1e3:.1f} s, "
              f"{batches[0][rid]['stats']['rounds']} rounds in a batch of {batches[0][rid]['size']}; "
              f"{flown.start_m:.1f} m -> {flown.closest_m:.1f} m from its first waypoint")


def test_the_nodes_hear_each_others_beacons_across_namespaces(mission):
    _, watch = mission
    for u, other in ((0, 1), (1, 0)):
        heard = [r for r in watch.records[u] if r.get("type") == "cycle" and str(other) in (r.get("peers") or {})]
        assert heard, f"uav-{u} never heard uav-{other}'s beacon"


def test_the_mavlink_client_binds_where_it_can_reach_its_vehicle():
    """A node's MAVLink socket bound to 127.0.0.1 never reached a vehicle on another host (compose's swarm-sim)."""
    from uav_node.links.mavlink_client import default_bind

    assert default_bind("127.0.0.1") == ("127.0.0.1", 0)
    assert default_bind("localhost") == ("127.0.0.1", 0)
    assert default_bind("10.77.0.15") == ("0.0.0.0", 0)
