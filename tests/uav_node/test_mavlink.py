"""The MAVLink 2 flight link: real UDP bytes between the simulator and clients in separate processes.

The simulator and its `MavlinkSwarm` run in the test process (so the test reads the drone state
and the vehicle's counters directly), paced at RATE x real time; every client is another
process: pymavlink's own `mavutil` (not our client code), a raw-socket attacker, the companion
client `uav_node.links.mavlink_client`, and MAVProxy.  Clients heartbeat at RATE x 1 Hz, so the
link-loss failsafe sees the 1 Hz a companion sends in real time.  Every port is a free one.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from protocol.pki.mavlink_keys import MavlinkKeyError, create_mavlink_keys, key_path, load_mavlink_key
from scenarios.sim.mavlink_vehicle import MavlinkSwarm
from scenarios.sim.swarm_sim import SwarmSim
from uav_node.world.scenario import parse_scenario

REPO = Path(__file__).resolve().parents[2]
RATE = 4.0  # simulated seconds per wall second
# The venv's script, found without the venv on PATH (CI runs .venv/bin/python -m pytest).
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
HOME = (20.0, 20.0)
SCENARIO = {"name": "mavlink-test", "buildings": [], "swarm": {"size": 1, "homes": [list(HOME)]},
            "mission": {"rtl_altitude": 6.0}}


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MAVLINK20="1", PYTHONPATH=str(REPO))
    env.pop("MAVLINK09", None)
    return env


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    d = tmp_path / "keys"
    create_mavlink_keys(d, 1)
    return d


@pytest.fixture
def signed(key_dir: Path):
    sim = SwarmSim(parse_scenario(SCENARIO), seed=0)
    swarm = MavlinkSwarm(sim, base_port=0, key_dir=key_dir)
    yield sim, swarm, key_dir
    swarm.close()


def _spawn(script: str, *args: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", script, *map(str, args)], cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _drive(sim: SwarmSim, swarm: MavlinkSwarm, proc: subprocess.Popen, *, timeout: float = 60.0,
           watch=None) -> dict:
    """Run the simulator (servicing the MAVLink endpoints every 20 ms) until the client process exits."""
    def tick(s: SwarmSim) -> None:
        swarm.service()
        if watch is not None:
            watch(s)

    deadline = time.monotonic() + timeout
    try:
        while proc.poll() is None:
            assert time.monotonic() < deadline, "client process timed out"
            sim.run(0.25, realtime=True, rate=RATE, on_tick=tick, tick_s=0.02)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, f"client failed:\n{err}"
    return json.loads(out.strip().splitlines()[-1])


# ---------------------------------------------------------------- pymavlink's mavutil as the companion

MAVUTIL_FLIGHT = r"""
import json, math, sys, time
from pymavlink import mavutil
from protocol.pki.mavlink_keys import load_mavlink_key

port, key_dir, rate = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191, dialect="common")
m.setup_signing(load_mavlink_key(key_dir, 0), sign_outgoing=True, link_id=2)
ml = mavutil.mavlink
st = {"pos": None, "armed": None, "acks": {}}
next_hb = 0.0
setpoint = None

def pump(seconds):
    global next_hb
    end = time.monotonic() + seconds
    while True:
        now = time.monotonic()
        if now >= next_hb:
            m.mav.heartbeat_send(ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE)
            if setpoint is not None:  # stream the offboard setpoint with the heartbeat
                m.mav.set_position_target_local_ned_send(0, 1, 1, ml.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                         *setpoint, 0, 0, 0, 0, 0, 0, 0, 0)
            next_hb = now + 1.0 / rate
        if now >= end:
            return
        msg = m.recv_match(blocking=True, timeout=min(0.05, end - now))
        if msg is None:
            continue
        t = msg.get_type()
        if t == "LOCAL_POSITION_NED":
            st["pos"] = (msg.x, msg.y, msg.z)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            st["armed"] = bool(msg.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
            st["mode"] = mavutil.mode_string_v10(msg)
        elif t == "COMMAND_ACK":
            st["acks"][msg.command] = msg.result

def until(cond, timeout):
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise SystemExit(f"timed out: {st}")
        pump(0.05)

def command(cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    for attempt in range(3):
        st["acks"].pop(cmd, None)
        m.mav.command_long_send(1, 1, cmd, attempt, *p)
        end = time.monotonic() + 1.0
        while time.monotonic() < end and cmd not in st["acks"]:
            pump(0.02)
        if cmd in st["acks"]:
            return st["acks"][cmd]
    raise SystemExit(f"no ack for {cmd}")

out = {}
until(lambda: st["pos"] is not None and st["armed"] is not None, 10)
home = st["pos"]
out["arm"] = command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)
out["takeoff"] = command(ml.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, 5.0)
until(lambda: st["pos"][2] < -4.5, 30)
out["after_takeoff"] = st["pos"]
setpoint = (home[0] + 10.0, home[1], -5.0)
pump(0.3)  # a few setpoints first: OFFBOARD needs a live stream, as on PX4
out["offboard"] = command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
until(lambda: st.get("mode") == "OFFBOARD", 5)  # the vehicle's HEARTBEAT reports PX4's OFFBOARD mode
out["offboard_mode"] = st["mode"]
until(lambda: st["pos"][0] > home[0] + 9.0, 30)
out["after_move"] = st["pos"]
setpoint = None
out["rtl"] = command(ml.MAV_CMD_NAV_RETURN_TO_LAUNCH)
until(lambda: math.hypot(st["pos"][0] - home[0], st["pos"][1] - home[1]) < 2.0, 30)
out["after_rtl"] = st["pos"]
out["land"] = command(ml.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
until(lambda: st["armed"] is False and st["pos"][2] > -0.3, 40)
out["after_land"] = st["pos"]
print(json.dumps(out))
"""


def test_pymavlink_client_takes_off_moves_returns_and_lands(signed) -> None:
    sim, swarm, keys = signed
    drone = sim.drone(0)
    seen = {"max_alt": 0.0, "max_x": 0.0, "failsafe": False, "modes": set()}

    def watch(s: SwarmSim) -> None:
        st = drone.state()
        seen["max_alt"] = max(seen["max_alt"], -st.position[2])
        seen["max_x"] = max(seen["max_x"], st.position[0])
        seen["failsafe"] |= st.failsafe
        seen["modes"].add(st.mode)

    out = _drive(sim, swarm, _spawn(MAVUTIL_FLIGHT, swarm.addresses[0][1], keys, RATE), watch=watch)
    for step in ("arm", "takeoff", "offboard", "rtl", "land"):
        assert out[step] == mavlink.MAV_RESULT_ACCEPTED, (step, out)
    assert out["offboard_mode"] == "OFFBOARD"
    assert out["after_takeoff"][2] < -4.5 and out["after_move"][0] > HOME[0] + 9.0
    # The simulator agrees with the telemetry: it really flew there, came back and landed.
    final = drone.state()
    assert seen["max_alt"] > 4.5 and seen["max_x"] > HOME[0] + 9.0
    assert {"TAKEOFF", "POSITION", "RTL", "LAND"} <= seen["modes"] and not seen["failsafe"]
    assert not final.armed and final.landed and not final.crashed
    assert math.hypot(final.position[0] - HOME[0], final.position[1] - HOME[1]) < 2.0
    c = swarm.vehicles[0].counters
    assert c.rejected == 0 and c.errors == 0 and c.commands == 5 and c.setpoints > 0 and c.heartbeats > 0


# ---------------------------------------------------------------- an attacker with raw sockets

ATTACKER = r"""
import hashlib, json, math, socket, struct, sys, time
from pymavlink.dialects.v20 import common as m
from protocol.pki.mavlink_keys import load_mavlink_key
from uav_node.links.mavlink_link import signing_timestamp_now

port, key_dir = int(sys.argv[1]), sys.argv[2]
key = load_mavlink_key(key_dir, 0)
vehicle = ("127.0.0.1", port)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", 0))
sock.settimeout(0.05)

def encoder(signed, link_id=3, timestamp=None):
    mav = m.MAVLink(None, 1, 191)
    if signed:
        mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = key, link_id, True
        mav.signing.timestamp = timestamp if timestamp is not None else signing_timestamp_now()
    return mav

def frame(mav, msg):
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf

def command(cmd, p1=0.0, p2=0.0):
    return m.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)

reader = m.MAVLink(None)
def acks(wait):
    # COMMAND_ACKs that arrive within `wait` seconds (signatures not checked: this script only observes).
    got = []
    end = time.monotonic() + wait
    while time.monotonic() < end:
        try:
            data, _ = sock.recvfrom(65535)
        except socket.timeout:
            continue
        for msg in reader.parse_buffer(data) or []:
            if msg.get_type() == "COMMAND_ACK":
                got.append([msg.command, msg.result])
    return got

def send(buf, wait=0.5):
    sock.sendto(buf, vehicle)
    return acks(wait)

ARM, DISARM = (m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), (m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
good = encoder(True)
out = {}
out["hello"] = send(frame(good, m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)), 0.3)
out["unsigned"] = send(frame(encoder(False), command(*ARM)))

# Tampered: a correctly signed DISARM turned into an ARM (param1 0 -> 1) with a recomputed CRC, so only the
# signature can tell.
buf = bytearray(frame(good, command(*DISARM)))
length = buf[1]
payload = bytearray(buf[10:10 + length]) + bytearray(33 - length)   # MAVLink 2 trims trailing zeros
payload[0:4] = struct.pack("<f", 1.0)
payload = payload.rstrip(b"\0") or b"\0"
body = bytearray([buf[0], len(payload)]) + buf[2:10] + payload
crc = m.x25crc(body[1:])
crc.accumulate(bytes([m.MAVLink_command_long_message.crc_extra]))
tampered = body + struct.pack("<H", crc.crc) + buf[-13:]
out["tampered"] = send(bytes(tampered))

arm = frame(good, command(*ARM))
out["arm"] = send(arm)
out["disarm"] = send(frame(good, command(*DISARM)))
out["replayed"] = send(arm)  # the very bytes that armed it a second ago

# Stale: a correctly signed ARM opening a new stream (link id 9) with a timestamp two minutes old.
old = encoder(True, link_id=9, timestamp=signing_timestamp_now() - 120 * 100000)
out["stale"] = send(frame(old, command(*ARM)))

# Malformed: garbage, a truncated frame, a broken CRC, an unknown incompatibility flag.
valid = bytearray(frame(good, command(*ARM)))
broken_crc = bytearray(valid); broken_crc[-14] ^= 0xFF
bad_flag = bytearray(valid); bad_flag[2] |= 0x02
out["malformed"] = [send(b"\x00\x01garbage\xff" * 5, 0.1), send(bytes(valid[:15]), 0.1),
                    send(bytes(broken_crc), 0.1), send(bytes(bad_flag), 0.1), send(b"", 0.1)]

# An authentic frame of a message id no dialect defines (0x0BCDEF).
payload = b"hello"
body = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0x01, 0, 7, 1, 191, 0xCDEF, 0x0B) + payload + b"\0\0"
block = bytes([4]) + signing_timestamp_now().to_bytes(6, "little")  # its own stream (link id 4)
sig = hashlib.sha256(key + body + block).digest()[:6]
out["unknown"] = send(body + block + sig, 0.2)

out["final_arm"] = send(frame(good, command(*ARM)))  # the vehicle still serves authentic commands
print(json.dumps(out))
"""


def test_unsigned_tampered_replayed_stale_and_malformed_frames_are_rejected_and_counted(signed) -> None:
    sim, swarm, keys = signed
    drone = sim.drone(0)
    armed_seen = []
    out = _drive(sim, swarm, _spawn(ATTACKER, swarm.addresses[0][1], keys),
                 watch=lambda s: armed_seen.append(drone.state().armed))
    arm_ack = [[mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED]]
    assert out["arm"] == arm_ack and out["disarm"] == arm_ack and out["final_arm"] == arm_ack
    for attack in ("unsigned", "tampered", "replayed", "stale", "unknown"):
        assert out[attack] == [], (attack, out)  # no ACK: not executed
    assert all(r == [] for r in out["malformed"])
    c = swarm.vehicles[0].counters
    assert (c.unsigned, c.bad_signature, c.replayed, c.stale_timestamp, c.unknown) == (1, 1, 1, 1, 1), c
    assert c.malformed >= 4 and c.errors == 0
    assert c.commands == 3  # arm, disarm, final arm: nothing else was executed
    # Armed exactly once before the final ARM: the tampered, replayed and stale ARMs did nothing.
    transitions = sum(1 for a, b in zip(armed_seen, armed_seen[1:], strict=False) if b and not a)
    assert transitions == 2 and drone.state().armed


# ---------------------------------------------------------------- the companion client (uav_node)

COMPANION = r"""
import json, math, sys, time
from uav_node.links.mavlink_client import MavlinkClient, MavResult

port, key_dir, rate = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
out = {}
with MavlinkClient.from_key_dir(("127.0.0.1", port), key_dir, 0, heartbeat_hz=rate) as c:
    home = c.wait_for(lambda t: t.position is not None and t.last_heartbeat is not None, 10).position
    out["arm"] = c.arm()
    out["takeoff"] = c.takeoff(4.0)
    c.wait_for(lambda t: t.altitude > 3.7 and t.mode == "AUTO.LOITER", 30, "takeoff")
    target = (home[0] + 8.0, home[1] + 6.0, -4.0)
    out["goto"] = c.goto(*target, speed=3.0)
    out["goto_mode"] = c.wait_for(lambda t: t.mode == "OFFBOARD", 5).mode
    t = c.wait_for(lambda t: math.dist(t.position, target) < 0.5, 30, "goto target")
    time.sleep(1.0)  # hover on the offboard stream; heartbeats keep the failsafe quiet
    out["hover"] = c.telemetry().mode
    out["land"] = c.land()
    t = c.wait_for(lambda t: not t.armed and t.landed_state == 1, 40, "landed")
    out["final"] = {"position": t.position, "mode": t.mode, "battery": t.battery_pct, "voltage": t.battery_voltage,
                    "attitude": t.attitude is not None, "down": t.distances.get(25)}
    out["counters"] = c.counters.as_dict()
out["target"] = target
print(json.dumps(out))
"""


def test_uav_node_client_drives_takeoff_goto_land(signed) -> None:
    sim, swarm, keys = signed
    drone = sim.drone(0)
    failsafe = []
    out = _drive(sim, swarm, _spawn(COMPANION, swarm.addresses[0][1], keys, RATE),
                 watch=lambda s: failsafe.append(drone.state().failsafe))
    for step in ("arm", "takeoff", "goto", "land"):
        assert out[step] == 0, (step, out)
    assert out["goto_mode"] == "OFFBOARD" and out["hover"] == "OFFBOARD"
    final = out["final"]
    assert final["mode"] == "AUTO.LOITER" and 95.0 < final["battery"] <= 100.0 and 14.0 < final["voltage"] < 17.0
    assert final["attitude"] and final["down"] is not None
    target = out["target"]
    assert math.hypot(final["position"][0] - target[0], final["position"][1] - target[1]) < 1.0
    state = drone.state()
    assert not state.armed and state.landed and not any(failsafe)
    assert math.hypot(state.position[0] - target[0], state.position[1] - target[1]) < 1.0
    client = out["counters"]  # what the client rejected of the vehicle's frames: nothing
    assert client["accepted"] > 100
    assert client["unsigned"] == client["bad_signature"] == client["replayed"] == client["malformed"] == 0
    c = swarm.vehicles[0].counters
    assert c.rejected == 0 and c.errors == 0 and c.heartbeats > 0


# ---------------------------------------------------------------- MAVProxy, a real ground station

def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""


_COUNTERS = re.compile(r"MAVLink uav-0: accepted (\d+), commands \d+, rejected (\d+) \(unsigned (\d+),")


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')")
@pytest.mark.parametrize("case", ["signed", "insecure", "keyless"])
def test_mavproxy_connects_and_sees_heartbeat_and_position(tmp_path: Path, key_dir: Path, case: str) -> None:
    """MAVProxy as the ground station: `signed` joins the signed link with the key file (its signing.keys),
    `insecure` talks to an --insecure-mavlink vehicle, `keyless` (no key, signed vehicle) must get nothing."""
    scenario = tmp_path / "scenario.json"
    scenario.write_text(json.dumps(SCENARIO))
    port, listen_port = _free_udp_port(), _free_udp_port()
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", listen_port))
    listener.settimeout(0.2)
    sim_cmd = [sys.executable, "-c", "from scenarios.sim.cli import app; app()", "run", "--scenario", str(scenario),
               "--idle", "--duration", "60", "--base-port", str(port)]
    sim_cmd += ["--insecure-mavlink"] if case == "insecure" else ["--keys-dir", str(key_dir)]
    home = tmp_path / "home"
    (home / ".mavproxy").mkdir(parents=True)
    if case == "signed":  # MAVProxy's per-device passphrase file; SHA-256(passphrase) is the MAVLink key
        (home / ".mavproxy" / "signing.keys").write_text(f"127.0.0.1:{port} {key_path(key_dir, 0).read_text()}")
    env = dict(_env(), HOME=str(home))
    sim_proc = subprocess.Popen(sim_cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
    mp_proc = subprocess.Popen(
        [MAVPROXY, f"--master=udpout:127.0.0.1:{port}", f"--out=udpout:127.0.0.1:{listen_port}", "--daemon",
         "--non-interactive", "--state-basedir", str(tmp_path / "mavproxy")],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen: dict[str, mavlink.MAVLink_message] = {}
    try:
        decoder = mavlink.MAVLink(None)
        deadline = time.monotonic() + (4 if case == "keyless" else 30)
        while time.monotonic() < deadline and not {"HEARTBEAT", "LOCAL_POSITION_NED"} <= set(seen):
            assert sim_proc.poll() is None and mp_proc.poll() is None, "swarm-sim or MAVProxy exited"
            try:
                data, _ = listener.recvfrom(65535)
            except TimeoutError:
                continue
            for msg in decoder.parse_buffer(data) or []:
                if msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
                    seen.setdefault(msg.get_type(), msg)
    finally:
        listener.close()
        mp_log = _stop(mp_proc)
        sim_log = _stop(sim_proc, signal.SIGINT)  # swarm-sim prints its MAVLink counters on Ctrl-C
    logs = f"MAVProxy:\n{mp_log}\nswarm-sim:\n{sim_log}"
    counters = _COUNTERS.search(sim_log)
    assert counters, logs
    accepted, rejected, unsigned = map(int, counters.groups())
    assert f"udp 127.0.0.1:{port} system id 1 ({'UNSIGNED' if case == 'insecure' else 'signed'})" in sim_log
    if case == "keyless":
        assert not seen and "Detected vehicle" not in mp_log, logs  # unsigned frames: no peer, no telemetry
        assert accepted == 0 and unsigned == rejected > 0, logs
        return
    assert {"HEARTBEAT", "LOCAL_POSITION_NED"} <= set(seen), logs
    hb, pos = seen["HEARTBEAT"], seen["LOCAL_POSITION_NED"]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert (pos.x, pos.y) == pytest.approx(HOME, abs=0.1)
    assert "Detected vehicle 1:1" in mp_log, logs
    assert accepted > 0 and rejected == 0, logs
    if case == "insecure":
        assert "WARNING: --insecure-mavlink" in sim_log


# ---------------------------------------------------------------- keys

def test_mavlink_key_files_are_private_and_made_by_keys_init(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from privswarm.cli import app

    result = CliRunner().invoke(app, ["keys", "init", str(tmp_path / "pki"), "--uavs", "2"])
    assert result.exit_code == 0, result.output
    for i in range(2):
        path = key_path(tmp_path / "pki", i)
        assert f"wrote {path}" in result.output and path.read_text().strip() not in result.output
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert len(load_mavlink_key(tmp_path / "pki", i)) == 32
    assert load_mavlink_key(tmp_path / "pki", 0) != load_mavlink_key(tmp_path / "pki", 1)
    kept = create_mavlink_keys(tmp_path / "pki", 2)
    assert not any(k.created for k in kept)  # existing keys are never replaced silently
    os.chmod(key_path(tmp_path / "pki", 1), 0o644)
    with pytest.raises(MavlinkKeyError, match="group or others"):
        load_mavlink_key(tmp_path / "pki", 1)
    with pytest.raises(MavlinkKeyError, match="missing"):
        load_mavlink_key(tmp_path / "pki", 2)
    with pytest.raises(ValueError, match="key directory"):  # signing is the default: no keys, no vehicle
        MavlinkSwarm(SwarmSim(parse_scenario(SCENARIO)), base_port=0)


# ---------------------------------------------------------------- the vehicle's own frames, replayed

def _datagrams(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65535))
        except (BlockingIOError, InterruptedError):
            return out


def test_a_replayed_vehicle_frame_makes_no_telemetry_peer(signed) -> None:
    """A frame the vehicle itself sent (signed, fresh, on a stream the vehicle never received) replayed from any
    address must not make that address a telemetry peer; the ground station that really talks to it still gets
    telemetry."""
    from protocol.pki.mavlink_keys import load_mavlink_key
    from uav_node.links.mavlink_link import signing_timestamp_now

    sim, swarm, keys = signed
    vehicle = swarm.addresses[0]
    gcs_mav = mavlink.MAVLink(None, 255, 190)
    gcs_mav.signing.secret_key, gcs_mav.signing.link_id = load_mavlink_key(keys, 0), 2
    gcs_mav.signing.sign_outgoing, gcs_mav.signing.timestamp = True, signing_timestamp_now()
    gcs, attacker = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (gcs, attacker):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)

        def heartbeat(_s=None) -> None:
            swarm.service()
            if time.monotonic() >= next_hb[0]:
                gcs_mav.signing.timestamp = max(gcs_mav.signing.timestamp, signing_timestamp_now())
                gcs.sendto(bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs_mav)), vehicle)
                next_hb[0] = time.monotonic() + 0.25

        next_hb = [0.0]
        sim.run(0.5 * RATE, realtime=True, rate=RATE, on_tick=heartbeat, tick_s=0.02)
        captured = _datagrams(gcs)
        assert captured, "the ground station got no telemetry"
        attacker.sendto(captured[-1], vehicle)  # one authentic vehicle frame, from a new address
        before = swarm.vehicles[0].link.counters.accepted
        sim.run(2.0 * RATE, realtime=True, rate=RATE, on_tick=heartbeat, tick_s=0.02)
        assert _datagrams(attacker) == []  # no telemetry to the replaying address
        assert len(_datagrams(gcs)) > 10  # the legitimate ground station still streams
        assert swarm.vehicles[0].link.counters.accepted > before  # its heartbeats are still accepted
        assert swarm.vehicles[0].link.counters.own >= 1  # the replay was counted as our own frame
    finally:
        gcs.close()
        attacker.close()
