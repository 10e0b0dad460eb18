"""Swarm beacons on the air: encrypted (no position or phase in clear), replay-proof, keyed per mission.

Every test uses real `SwarmLink`s on loopback UDP and a real deployment key directory (`init_deployment` +
`create_mavlink_keys`, which writes the swarm key as `privswarm keys init` does); a beacon is captured by a plain
UDP socket standing in for an eavesdropper's radio.
"""

from __future__ import annotations

import os
import shutil
import socket
import stat
import struct
import time

import pytest

from uav_node.language.mission_state import Phase
from uav_node.links.swarm_link import SwarmLink

POS = (123.456, -78.9012, -34.5678)
VEL = (1.25, -2.5, 0.75)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    from protocol.pki.deployment import init_deployment
    from protocol.pki.mavlink_keys import create_mavlink_keys

    d = tmp_path_factory.mktemp("swarm") / "keys"
    init_deployment(d, 3)
    create_mavlink_keys(d, 3)
    return d


def _state(i: int, phase: str = Phase.SURVEY.value):
    return lambda: {"pos": POS if i == 0 else (float(i), 2.0, -8.0), "vel": VEL, "landed": False, "phase": phase,
                    "reached": 7 + i}


def _link(i: int, key_dir, phase: str = Phase.SURVEY.value, **kw) -> SwarmLink:
    return SwarmLink(i, 3, ("127.0.0.1", 0), {}, _state(i, phase), key_dir=key_dir, **kw)


def _capture(link: SwarmLink) -> bytes:
    """One beacon of `link` as an eavesdropper receives it."""
    ear = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ear.bind(("127.0.0.1", 0))
    ear.settimeout(5.0)
    try:
        link.peers = {2: ear.getsockname()}
        link.send_now()
        datagram, _ = ear.recvfrom(65536)
        return datagram
    finally:
        ear.close()


def _clear_encodings(values) -> list[bytes]:
    out: list[bytes] = []
    for v in values:
        for text in {repr(v), str(v), f"{v:.3f}", f"{v:.2f}", f"{v:.1f}", f"{v:g}"}:
            out.append(text.encode())
        for fmt in ("<d", ">d", "<f", ">f"):
            out.append(struct.pack(fmt, v))
    return out


@pytest.mark.parametrize("phase", [p.value for p in Phase])
def test_a_captured_beacon_holds_no_position_velocity_or_phase_in_clear(keys, phase):
    tx = _link(0, keys, phase)
    try:
        datagram = _capture(tx)
    finally:
        tx.close()
    assert len(datagram) > 64
    for needle in _clear_encodings(POS + VEL):
        assert needle not in datagram, needle
    for name in [p.value for p in Phase] + [p.name for p in Phase]:
        assert name.encode() not in datagram and name.upper().encode() not in datagram, name
    for marker in (b'"pos"', b'"phase"', b'"vel"', b'"reached"', b"uav-0"):  # no JSON body, no certificate CN
        assert marker not in datagram, marker


def test_a_senders_beacons_all_have_one_length_whatever_they_say(keys):
    lengths = set()
    for phase in [p.value for p in Phase]:
        for pos in [(0.0, 0.0, 0.0), (-1234.56789012345, 9876.54321098765, -119.987654321)]:
            tx = SwarmLink(0, 3, ("127.0.0.1", 0), {}, lambda phase=phase, pos=pos: {
                "pos": pos, "vel": (-12.3456789012345, 0.0, 1e-7), "landed": phase == "on_ground", "phase": phase,
                "reached": 0 if pos[0] == 0 else 123456}, key_dir=keys)
            try:
                lengths.add(len(_capture(tx)))
            finally:
                tx.close()
    assert len(lengths) == 1, lengths


def test_a_replayed_beacon_is_dropped_and_counted_also_across_a_sender_restart(keys):
    tx, rx = _link(0, keys), _link(1, keys)
    try:
        first = _capture(tx)
        assert rx.receive(first) is not None and rx.peer_states()[0].position == POS
        assert rx.receive(first) is None and rx.counters.replayed == 1
        second = _capture(tx)
        assert rx.receive(second) is not None
        assert rx.receive(first) is None and rx.counters.replayed == 2  # older than the last accepted one
        tx.close()
        tx = _link(0, keys)  # the sender's node restarts: its sequence does not start over
        third = _capture(tx)
        assert rx.receive(third) is not None and rx.counters.accepted == 3
        for old in (first, second, third):
            assert rx.receive(old) is None
        assert rx.counters.replayed == 5
    finally:
        tx.close()
        rx.close()


def test_a_restarted_receiver_refuses_an_old_captured_beacon(keys, monkeypatch):
    import uav_node.links.swarm_link as sl

    tx = _link(0, keys)
    try:
        old = _capture(tx)
    finally:
        tx.close()
    real = time.time
    monkeypatch.setattr(sl.time, "time", lambda: real() + 60)  # a minute later, a receiver with no memory
    rx = _link(1, keys)
    try:
        assert rx.receive(old) is None and rx.counters.stale == 1
    finally:
        rx.close()


def test_a_beacon_under_another_swarm_key_is_dropped_even_with_a_valid_certificate(keys, tmp_path):
    from protocol.pki.swarm_key import create_swarm_key

    other = tmp_path / "other-mission"
    shutil.copytree(keys, other)  # the same certificates, but the next mission's swarm key
    assert create_swarm_key(other, overwrite=True).created
    tx, rx = _link(0, other), _link(1, keys)
    try:
        datagram = _capture(tx)
        assert rx.receive(datagram) is None and rx.counters.undecryptable == 1 and rx.peer_states() == {}
        tampered = bytearray(_capture(_link(0, keys)))
        tampered[len(tampered) // 2] ^= 1
        assert rx.receive(bytes(tampered)) is None and rx.counters.undecryptable == 2
        for junk in (b"", b"PSE1", b"PSE1" + os.urandom(40), os.urandom(900), b"PSB1\x00\x05{}{}{", b"\xff" * 5000):
            assert rx.receive(junk) is None  # dropped and counted, never raised
        assert rx.counters.accepted == 0
    finally:
        tx.close()
        rx.close()


def test_a_swarm_member_cannot_speak_for_another_uav(keys):
    """The swarm key proves membership only; the signature inside binds a beacon to its sender's certificate."""
    from uav_node.links.swarm_link import encode_beacon

    one, rx = _link(1, keys), _link(2, keys)
    try:
        body = {"v": 1, "uav": 0, "n": time.time_ns() // 1000, "t": time.time(), "pos": [9.0, 9.0, -9.0],
                "vel": [0.0, 0.0, 0.0], "landed": False, "phase": "transit", "reached": 5}
        forged = encode_beacon(body, one._signer, one._aead)  # uav-1's key and certificate, claiming uav 0
        assert rx.receive(forged) is None and rx.counters.bad_certificate == 1
        assert rx.receive(encode_beacon(body, None, None)) is None and rx.counters.unsigned == 1
    finally:
        one.close()
        rx.close()


def test_nonces_never_repeat(keys):
    tx = _link(0, keys)
    try:
        nonces = {_capture(tx)[4:16] for _ in range(200)}
    finally:
        tx.close()
    assert len(nonces) == 200


def test_two_nodes_with_the_swarm_key_see_each_others_states(keys):
    a, b = _link(0, keys, rate_hz=20.0), _link(1, keys, Phase.TRANSIT.value, rate_hz=20.0)
    try:
        a.peers, b.peers = {1: b.address}, {0: a.address}
        a.start(), b.start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (a.peer_states() and b.peer_states()):
            time.sleep(0.05)
        sa, sb = b.peer_states()[0], a.peer_states()[1]
        assert (sa.uav, sa.position, sa.velocity, sa.landed, sa.phase, sa.reached) == (0, POS, VEL, False, "survey", 7)
        assert (sb.uav, sb.position, sb.phase, sb.reached) == (1, (1.0, 2.0, -8.0), "transit", 8)
        assert sa.age_s < 3.0 and a.counters.accepted >= 1 and b.counters.accepted >= 1
    finally:
        a.close()
        b.close()


def test_the_swarm_key_file_is_private_and_required(keys, tmp_path):
    from protocol.pki.swarm_key import SwarmKeyError, load_swarm_key, swarm_key_path

    path = swarm_key_path(keys)
    assert path == keys / "swarm" / "swarm.key"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert len(load_swarm_key(keys)) == 32
    bare = tmp_path / "no-swarm-key"
    shutil.copytree(keys, bare)
    shutil.rmtree(bare / "swarm")
    with pytest.raises(SwarmKeyError, match="no swarm key"):
        _link(0, bare)
    loose = tmp_path / "loose"
    shutil.copytree(keys, loose)
    os.chmod(swarm_key_path(loose), 0o644)
    with pytest.raises(SwarmKeyError, match="group or others"):
        _link(0, loose)


def test_keys_init_writes_one_swarm_key_for_the_uavs_and_never_prints_it(tmp_path):
    from typer.testing import CliRunner

    from privswarm.cli import app
    from protocol.pki.mavlink_keys import create_mavlink_keys
    from protocol.pki.swarm_key import load_swarm_key, main, swarm_key_path

    d = tmp_path / "pki"
    result = CliRunner().invoke(app, ["keys", "init", str(d), "--uavs", "2"])
    assert result.exit_code == 0, result.output
    path = swarm_key_path(d)
    assert f"wrote {path}" in result.output and path.read_text().strip() not in result.output
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_swarm_key(d)
    create_mavlink_keys(d, 2)  # adding missing MAVLink keys keeps the mission's swarm key
    assert load_swarm_key(d) == key
    assert main([str(d), "--overwrite"]) == 0 and load_swarm_key(d) != key  # rotated for a new mission
    old = tmp_path / "before-swarm-keys"
    shutil.copytree(d, old)
    shutil.rmtree(old / "swarm")
    assert main([str(old)]) == 0 and len(load_swarm_key(old)) == 32  # added to an older key directory


def test_a_node_config_names_a_missing_swarm_key(keys, tmp_path):
    from uav_node.config import NodeConfig, missing_files

    bare = tmp_path / "keys"
    shutil.copytree(keys, bare)
    shutil.rmtree(bare / "swarm")
    cfg = NodeConfig(scenario="urban-2", key_dir=bare, source="expert")
    assert missing_files(cfg, 0) == [f"swarm beacon key (privswarm keys init): {bare / 'swarm' / 'swarm.key'} "
                                     "does not exist"]
    assert missing_files(NodeConfig(scenario="urban-2", key_dir=keys, source="expert"), 0) == []
    assert missing_files(NodeConfig(scenario="urban-2", key_dir=bare, source="expert",
                                    swarm={"insecure": True}), 0) == []
