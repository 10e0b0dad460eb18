"""Zenoh access control for a party node, by certificate common name.

Each party enforces, on its own links (ingress and egress), that:
- party j may publish only on its own outgoing channels (mpc/*/j/<me>, ctl/j/<me>)
  and receive from this party only what is addressed to it;
- a UAV may publish only its own requests (req/<uav>/*/<me>) and receive only its
  own results and error reports (res/<uav>/**, err/<uav>/**), whatever it subscribes to;
- a node's liveliness token may only carry its own role name;
- a node may declare subscriptions (to this party) only on keys it may receive:
  a UAV on res/<uav>/** and err/<uav>/**, party j on its own inbound channels
  (mpc/*/<me>/j, ctl/*/j) and on req/*/*/j; liveliness subscriptions and queries
  on alive/** for everyone.
Default is deny.  Data (put) is filtered both ways.  This party's own
declarations go out to every subject under the deployment's prefix (they carry
only key names, which hold no secrets), so routing works.

Why declarations are filtered too: a publisher's matching status counts every
remote subscriber whose key expression intersects it, even one the egress put
filter will then refuse data to.  The MPC transport waits for its peer's
subscriber through that status before its first frame, so a UAV subscribing to
privswarm/<deployment>/mpc/** (or party k to another pair's link) made every
party think its peers were ready, the first frame of each link was lost and
every secure computation failed.  Zenoh's ACL matches a declared key
expression by inclusion in a rule's key expressions, so a wildcard declaration
wider than what a subject may receive is refused as a whole.
Vocabulary: zenoh 1.x ACL (`access_control`: rules, subjects with
cert_common_names, policies).
"""

from __future__ import annotations

from typing import Any

from protocol.net.keys import KeySpace
from protocol.pki.deployment import PARTY_ROLES

_LIVELINESS_DECLARATIONS = ["declare_liveliness_subscriber", "liveliness_query"]


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "messages": messages, "flows": flows, "key_exprs": key_exprs}


def party_acl(deployment: str, me: int, uavs: list[str]) -> dict[str, Any]:
    """The `access_control` block of party `me` in a deployment with these UAV roles."""
    k = KeySpace(deployment)
    rules, subjects, policies = [], [], []
    rules.append(_rule("declarations-out", ["declare_subscriber", *_LIVELINESS_DECLARATIONS], ["egress"],
                       [k.everything()]))
    rules.append(_rule("liveliness-declarations-in", _LIVELINESS_DECLARATIONS, ["ingress"], [k.alive("**")]))
    shared = ["declarations-out", "liveliness-declarations-in"]
    all_roles = list(PARTY_ROLES) + list(uavs)
    for role in all_roles:
        sid = f"subject-{role}"
        if role in PARTY_ROLES and PARTY_ROLES.index(role) == me:
            continue
        subjects.append({"id": sid, "cert_common_names": [role]})
        rules.append(_rule(f"{sid}-alive-in", ["liveliness_token"], ["ingress"], [k.alive(role)]))
        rules.append(_rule(f"{sid}-alive-out", ["liveliness_token"], ["egress"], [k.alive("**")]))
        if role in PARTY_ROLES:
            j = PARTY_ROLES.index(role)
            rules.append(_rule(f"{sid}-in", ["put"], ["ingress"], [k.mpc("*", j, me), k.control(j, me)]))
            rules.append(_rule(f"{sid}-out", ["put"], ["egress"], [k.mpc("*", me, j), k.control(me, j)]))
            rules.append(_rule(f"{sid}-subscribe", ["declare_subscriber"], ["ingress"],
                               [k.mpc("*", me, j), k.control("*", j), k.requests_to(j)]))
        else:
            rules.append(_rule(f"{sid}-in", ["put"], ["ingress"], [k.client_key("req", role, "*", me)]))
            rules.append(_rule(f"{sid}-out", ["put"], ["egress"], [k.client_key("res", role, "*", me),
                                                                     k.client_key("err", role, "*", me)]))
            rules.append(_rule(f"{sid}-subscribe", ["declare_subscriber"], ["ingress"],
                               [k.answers_to("res", role), k.answers_to("err", role)]))
        own = [*shared, f"{sid}-alive-in", f"{sid}-alive-out", f"{sid}-in", f"{sid}-out", f"{sid}-subscribe"]
        policies.append({"id": f"policy-{role}", "rules": own, "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
