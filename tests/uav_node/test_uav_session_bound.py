"""A UAV's session to the parties takes only messages of a UAV's size: an oversized put from a party is dropped by
zenoh before reassembly, a normal one arrives (real zenoh sessions over mutual TLS on loopback)."""

from __future__ import annotations

import queue
import time

import pytest
import zenoh

from protocol.bench.processes import free_addresses
from protocol.net import zenoh_config as zc
from protocol.net.zenoh_transport import party_role
from uav_node.links.mpc_client import UAV_MAX_MESSAGE_BYTES, uav_session_settings

pytestmark = pytest.mark.timeout(60)


def test_a_uav_drops_a_message_over_its_bound_and_takes_one_under_it(tmp_path):
    roles = [party_role(i) for i in range(3)]
    ca, certs = zc.write_dev_pki(tmp_path / "pki", [*roles, "uav-0"])
    addresses = free_addresses(3)
    parties = [zenoh.open(zc.party_config(i, addresses, tls=zc.TlsFiles.single(ca, *certs[roles[i]])))
               for i in range(3)]
    uav = zenoh.open(zc.build_config(uav_session_settings(addresses, name="uav-0",
                                                          tls=zc.TlsFiles.single(ca, *certs["uav-0"]))))
    got: queue.SimpleQueue = queue.SimpleQueue()
    sub = uav.declare_subscriber("test/res/uav-0/**", lambda s: got.put(len(s.payload.to_bytes())))
    try:
        pub = parties[1].declare_publisher("test/res/uav-0/r/1")
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, "the UAV's subscriber never matched"
            time.sleep(0.01)
        pub.put(b"\x01" * (UAV_MAX_MESSAGE_BYTES + 4096))  # a rogue party's oversized "result"
        pub.put(b"\x02" * 4096)  # a result of a real command's size, behind it on the same link
        assert got.get(timeout=10) == 4096
        with pytest.raises(queue.Empty):
            got.get(timeout=1.0)
        assert zc.settings_json(uav_session_settings(addresses, name="uav-0", insecure=True))[
            "transport"]["link"]["rx"]["max_message_size"] == UAV_MAX_MESSAGE_BYTES
    finally:
        sub.undeclare()
        uav.close()
        for s in parties:
            s.close()
