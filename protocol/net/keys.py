"""The one schema of a deployment's Zenoh key expressions: every key the parties and clients use is made here.

    privswarm/<deployment>/req/<client>/<request id>/<party>    a client's request (its input shares) to one party
    privswarm/<deployment>/res/<client>/<request id>/<party>    that party's share of the result, for the client only
    privswarm/<deployment>/err/<client>/<request id>/<party>    that party's refusal or failure report to the client
    privswarm/<deployment>/ctl/<from>/<to>                      the parties' scheduling messages (the leader's orders)
    privswarm/<deployment>/mpc/<session id>/<from>/<to>         one MPC session's frames on the link from -> to
    privswarm/<deployment>/alive/<role>                         a node's liveliness token (its certificate's role)

Parties are numbered 0, 1, 2 in PARTY_ROLES' order (protocol.pki.deployment).  Who may put or subscribe on which of
these keys is protocol.net.zenoh_acl's, written against the same functions.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.pki.deployment import PARTY_ROLES

ROOT = "privswarm"
CLIENT_KINDS = ("req", "res", "err")
"""The kinds of key a client's request and its answers travel on."""
_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")
_HEX32 = re.compile(r"^[0-9a-f]{32}$")


def check_chunk(value: str, what: str) -> str:
    """`value` if it is one plain key chunk (no '/', no wildcard), else ValueError naming `what`."""
    if not _CHUNK.match(value):
        raise ValueError(f"{what} must be a non-empty key chunk of [A-Za-z0-9_-], got {value!r}")
    return value


def party_role(party: int) -> str:
    """The role (certificate common name, liveliness name) of party `party`."""
    return PARTY_ROLES[party]


@dataclass(frozen=True)
class KeySpace:
    """The keys of one deployment."""

    deployment: str

    def __post_init__(self) -> None:
        check_chunk(self.deployment, "deployment")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.deployment}"

    # -- a client's requests and their answers --------------------------------------------------------------------
    def client_key(self, kind: str, client: str, request_id: str, party: int | str) -> str:
        """`kind` (req, res or err) of one request to or from one party; "*" stands for any of the last three."""
        if kind not in CLIENT_KINDS:
            raise ValueError(f"kind must be one of {CLIENT_KINDS}, got {kind!r}")
        return f"{self.base}/{kind}/{client}/{request_id}/{party}"

    def requests_to(self, party: int) -> str:
        """Every client's requests to `party` (what the party subscribes to)."""
        return f"{self.base}/req/*/*/{party}"

    def answers_to(self, kind: str, client: str) -> str:
        """Every answer of `kind` (res or err) to `client`, from any party."""
        return f"{self.base}/{kind}/{client}/**"

    def parse_request(self, key: str) -> tuple[str, str, str] | None:
        """(client, request id, party) of a request key of this deployment; None for any other key."""
        parts = key.split("/")
        if len(parts) != 6 or parts[:3] != [ROOT, self.deployment, "req"]:
            return None
        return parts[3], parts[4], parts[5]

    # -- between the parties ----------------------------------------------------------------------------------------
    def control(self, frm: int | str, to: int | str) -> str:
        """The scheduling link frm -> to ("*" for any sender)."""
        return f"{self.base}/ctl/{frm}/{to}"

    def mpc(self, session_id_hex: str, frm: int | str, to: int | str) -> str:
        """The link frm -> to of one MPC session ("*" for the session: every session's link)."""
        if session_id_hex != "*" and not _HEX32.match(session_id_hex):
            raise ValueError("session id must be 32 lowercase hex digits (16 bytes)")
        return f"{self.base}/mpc/{session_id_hex}/{frm}/{to}"

    def alive(self, role: str) -> str:
        """The liveliness token of `role` ("*" to watch every role, "**" for the rules that cover them all)."""
        if role not in ("*", "**"):
            check_chunk(role, "role")
        return f"{self.base}/alive/{role}"

    def everything(self) -> str:
        return f"{self.base}/**"
