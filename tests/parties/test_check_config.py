"""`privswarm check-config`: against three real party daemons (mutual TLS) and a real TLS listener."""

from __future__ import annotations

import json
import socket
import ssl
import threading

import pytest

from parties.config_check import check_party
from tests.harness.daemons import Daemons
from uav_node.config_check import check_node


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    from protocol.pki.mavlink_keys import create_mavlink_keys

    d = Daemons(tmp_path_factory.mktemp("check"), uavs=1)
    create_mavlink_keys(d.keys.directory, 1)
    try:
        d.start()
        yield d
    finally:
        d.close()


def _party_config(tmp_path, d: Daemons, addresses=None):
    path = tmp_path / "party.json"
    path.write_text(json.dumps({"deployment": d.deployment, "party": 0, "addresses": addresses or d.addresses,
                                "keys_dir": str(d.keys.directory)}))
    return path


def test_a_correct_party_config_passes_every_check(tmp_path, deployment):
    report = check_party(_party_config(tmp_path, deployment), 0)
    assert report.passed, report.lines()
    text = "\n".join(report.lines())
    assert "operator-station-1 at" in text and "compute-server at" in text and "mutual TLS" in text


def test_a_node_config_passes_and_checks_all_three_parties(tmp_path, deployment):
    path = tmp_path / "node.json"
    path.write_text(json.dumps({"scenario": "urban-2", "key_dir": str(deployment.keys.directory), "source": "secure",
                                "parties": {"deployment": deployment.deployment, "addresses": deployment.addresses}}))
    report = check_node(path, 0)
    assert report.passed, report.lines()
    assert sum("mutual TLS as uav-0 verified" in line for line in report.lines()) == 3


def test_out_of_order_addresses_are_named(tmp_path, deployment):
    a = deployment.addresses
    report = check_party(_party_config(tmp_path, deployment, [a[0], a[2], a[1]]), 0)
    assert any("answers as compute-server, expected operator-station-1" in f for f in report.failed), report.lines()


def test_an_unreachable_peer_is_named(tmp_path, deployment):
    with socket.socket() as s:  # a port with nobody listening
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    a = deployment.addresses
    report = check_party(_party_config(tmp_path, deployment, [a[0], a[1], dead]), 0)
    assert report.failed == [f for f in report.failed if f.startswith(f"compute-server at {dead}: unreachable")]
    assert len(report.failed) == 1


def test_a_certificate_without_the_dialled_host_is_named(tmp_path, deployment):
    """A real TLS listener on 127.0.0.2 presenting compute-server's certificate (which names 127.0.0.1 only)."""
    keys = deployment.keys.directory
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(str(keys / "compute-server" / "cert.pem"), str(keys / "compute-server" / "key.pem"))
    server = socket.socket()
    server.bind(("127.0.0.2", 0))
    server.listen(1)
    port = server.getsockname()[1]

    def serve():
        conn, _ = server.accept()
        with conn, pytest.raises(ssl.SSLError):
            ctx.wrap_socket(conn, server_side=True)  # the client aborts the handshake on the name

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        a = deployment.addresses
        report = check_party(_party_config(tmp_path, deployment, [a[0], a[1], f"127.0.0.2:{port}"]), 0)
    finally:
        t.join(5)
        server.close()
    (failure,) = report.failed
    assert f"compute-server at 127.0.0.2:{port}: its certificate does not name 127.0.0.2" in failure
    assert "--host compute-server=127.0.0.2" in failure


def test_own_address_missing_from_own_certificate_and_a_bad_config_are_named(tmp_path, deployment):
    a = deployment.addresses
    report = check_party(_party_config(tmp_path, deployment, ["127.0.0.9:7447", a[1], a[2]]), 0)
    assert any("operator-station-0's certificate does not name 127.0.0.9" in f for f in report.failed)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"party": 0, "addresses": a[:2]}))
    (failure,) = check_party(bad, 0).failed
    assert "addresses" in failure
