"""The client side of the parties' request protocol (used by UAV nodes, tests, benchmarks).

A client secret-shares its inputs at the source (seed-compressed, see
protocol.mpc.io), sends each party only that party's part, and reconstructs the
outputs from the three parties' re-randomised components.  No party ever sees
an input or an output in the clear.
"""

from __future__ import annotations

import os
import queue
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from protocol.mpc import io
from protocol.mpc.errors import ProtocolError
from protocol.mpc.ring import FRAC_BITS, decode
from protocol.net import messages
from protocol.net.keys import KeySpace
from protocol.pki.deployment import PARTY_ROLES


class MpcRequestError(ProtocolError):
    """The parties refused or failed a request (the reason names no secret)."""


PRESENCE_SETTLE_S = 2.0
"""How long a call waits for a party that is not present before it refuses to send: the liveliness view can lag a
party's (re)start by a moment."""
PARTY_LOSS_GRACE_S = 3.0
"""How long a call in flight waits after a party's liveliness token goes before it fails on its own: the surviving
parties' error, which names the cause, usually arrives first (they see the link close at once)."""
POLL_S = 0.25


UAV_MAX_MESSAGE_BYTES = 1 << 20
"""The largest message a UAV's party links take (zenoh's max_message_size: larger ones are dropped on receipt,
before they are reassembled). What a UAV receives is small: a model program's result is its tokens, (1, T) int64
in two components (T <= 128 positions: under 4 KB with headers), an error report is at most a few hundred
characters, and the parties' liveliness tokens are tiny; 1 MiB is 250 times the largest, so a rogue or broken
party cannot make a UAV reassemble up to the engine's 1 GiB frame bound (the default for party links)."""


def uav_session_settings(addresses, *, name: str, tls=None, insecure: bool = False):
    """zenoh settings of a UAV's session to the three parties: a listener-less peer with a direct link to each
    party, its received messages bounded by UAV_MAX_MESSAGE_BYTES."""
    from protocol.net import zenoh_config as zc

    return zc.client_settings(tuple(addresses), tls=tls, insecure=insecure, name=name,
                              tuning=zc.LinkTuning(max_message_size=UAV_MAX_MESSAGE_BYTES))


@dataclass
class CallStats:
    """What one call cost the client: bytes uploaded to and received from each party, and wall time.

    `request_id` (public: it names the request on the wire) lets a report join this call with the
    parties' `batch_done` log lines.
    """

    upload_bytes: list[int] = field(default_factory=list)
    result_bytes: list[int] = field(default_factory=lambda: [0, 0, 0])
    seconds: float = 0.0
    request_id: str = ""


class MpcClient:
    def __init__(self, session: Any, deployment: str, name: str) -> None:
        from protocol.net.zenoh_transport import PartyPresence

        self.session = session
        self.deployment = deployment
        self.name = name
        self.keys = KeySpace(deployment)
        self.presence = PartyPresence(session, deployment, name)
        self.last = CallStats()

    def wait_for_parties(self, timeout_s: float = 30.0) -> None:
        missing = self.presence.wait_for(PARTY_ROLES, timeout_s)
        if missing:
            raise MpcRequestError(f"parties not reachable within {timeout_s:.0f} s: {sorted(missing)}")

    def missing_parties(self) -> set[str]:
        """The party roles whose liveliness token this client does not see now."""
        return set(PARTY_ROLES) - self.presence.alive()

    def close(self) -> None:
        self.presence.close()

    def call(
        self, program: str, inputs: dict[str, torch.Tensor], params: dict | None = None, *,
        frac: int = FRAC_BITS, timeout_s: float = 60.0, raw: bool = False, boolean: tuple[str, ...] = (),
    ) -> dict[str, torch.Tensor]:
        """Run `program` on secret inputs; returns decoded float64 outputs (ring values if raw).

        Inputs named in `boolean` must hold only 0 and 1; they are XOR-shared with bit-packed components
        (io.client_share_bits: 1/64 of the upload) and the parties convert them to arithmetic shares.
        """
        import zenoh

        started = time.perf_counter()
        request_id = os.urandom(16)
        rid = request_id.hex()
        shared = [(name, io.client_share_bits(value, request_id, idx) if name in boolean
                   else io.client_share(value, request_id, idx, frac)) for idx, (name, value) in
                  enumerate(inputs.items())]
        replies: queue.SimpleQueue = queue.SimpleQueue()
        subs = [
            self.session.declare_subscriber(self.keys.client_key(kind, self.name, rid, "*"),
                                            lambda s, k=kind: replies.put((k, str(s.key_expr), s.payload.to_bytes())))
            for kind in ("res", "err")
        ]
        pubs = [self.session.declare_publisher(self.keys.client_key("req", self.name, rid, p),
                                               congestion_control=zenoh.CongestionControl.BLOCK,
                                               reliability=zenoh.Reliability.RELIABLE) for p in range(3)]
        try:
            deadline = time.monotonic() + timeout_s
            missing = self.presence.wait_for(PARTY_ROLES, min(PRESENCE_SETTLE_S, timeout_s))
            if missing:
                raise MpcRequestError(f"parties {', '.join(sorted(missing))} are not present (no liveliness token): "
                                      f"the request was not sent")
            for p, pub in enumerate(pubs):
                while not pub.matching_status.matching:
                    if time.monotonic() > deadline:
                        raise MpcRequestError(f"party {p} is not subscribed to requests")
                    time.sleep(0.001)
            self.last = CallStats(request_id=rid)
            for p, pub in enumerate(pubs):
                payload = messages.encode_request(deployment=self.deployment, client=self.name,
                                                  request_id=request_id, program=program, params=params or {},
                                                  inputs=shared, party=p)
                self.last.upload_bytes.append(len(payload))
                pub.put(payload)
            results: dict[int, list] = {}
            gone_since: dict[str, float] = {}
            while len(results) < 3:
                now = time.monotonic()
                wait = deadline - now
                if wait <= 0:
                    raise MpcRequestError(f"no result from parties {sorted(set(range(3)) - set(results))} "
                                          f"within {timeout_s:.0f} s")
                alive = self.presence.alive()
                for role in PARTY_ROLES:
                    if role in alive:
                        gone_since.pop(role, None)
                    elif now - gone_since.setdefault(role, now) >= PARTY_LOSS_GRACE_S:
                        raise MpcRequestError(f"party {PARTY_ROLES.index(role)} ({role}) left the network "
                                              f"{now - gone_since[role]:.1f} s ago (its liveliness token is gone): "
                                              f"the request cannot complete")
                try:
                    kind, key, payload = replies.get(timeout=min(wait, POLL_S))
                except queue.Empty:
                    continue
                party = int(key.rsplit("/", 1)[1])
                if kind == "err":
                    report = messages.decode_error(payload)
                    raise MpcRequestError(f"party {party} reports: {report.reason}")
                results[party] = messages.decode_result(payload, request_id, party)
                self.last.result_bytes[party] = len(payload)
        finally:
            for entity in subs + pubs:
                entity.undeclare()
        out = {}
        for k, (name, _, out_frac) in enumerate(results[0]):
            ring = io.client_reconstruct([results[p][k][1] for p in range(3)])
            out[name] = ring if raw else decode(ring, out_frac)
        self.last.seconds = time.perf_counter() - started
        return out


def generate(client: MpcClient, token_ids: list[int], vocab_size: int, max_new_tokens: int,
             eos_id: int | None = None, timeout_s: float = 600.0) -> list[int]:
    """Secure greedy generation on the deployment's shared model: the prompt is shared at the source as a
    bit-packed boolean one-hot (T * V / 8 bytes + a seed to party 1, which relays that component to party 2;
    seeds only to parties 0 and 2),
    and only this client reconstructs the generated token ids (truncated after eos_id, if given)."""
    if not token_ids or any(not 0 <= t < vocab_size for t in token_ids):
        raise ValueError("token ids must be non-empty and inside the vocabulary")
    onehot = torch.nn.functional.one_hot(torch.tensor([token_ids]), vocab_size).to(torch.int64)
    params = {"max_new_tokens": max_new_tokens} | ({"eos_id": eos_id} if eos_id is not None else {})
    out = client.call("gpt2.generate", {"prompt": onehot}, params, frac=0, timeout_s=timeout_s, raw=True,
                      boolean=("prompt",))
    ids = [int(t) for t in out["tokens"][0]]
    if eos_id is not None and eos_id in ids:
        ids = ids[: ids.index(eos_id) + 1]
    return ids


def generate_command(client: MpcClient, token_ids: list[int], vocab_size: int, timeout_s: float = 600.0) -> list[int]:
    """The command tokens of the deployment's lean command model (program command.generate): the prompt is shared
    at the source as for `generate`; the parties run one pass of the model's fixed length and reveal nothing, and
    only this client reconstructs all of the model's slots (it cuts them at the end token itself)."""
    if not token_ids or any(not 0 <= t < vocab_size for t in token_ids):
        raise ValueError("token ids must be non-empty and inside the vocabulary")
    onehot = torch.nn.functional.one_hot(torch.tensor([token_ids]), vocab_size).to(torch.int64)
    out = client.call("command.generate", {"prompt": onehot}, {}, frac=0, timeout_s=timeout_s, raw=True,
                      boolean=("prompt",))
    return [int(t) for t in out["tokens"][0]]
