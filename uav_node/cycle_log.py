"""The node's one log line per decision cycle, for its stderr (`docker compose logs uav-N`).

What a cycle decided, without what the UAV alone may know of it: the command's kind (takeoff, move, ...), the
guard's decision and reason, the failsafe taken, the latencies and the request id (to find the parties' batch).
Never the caption or the command's text, its numbers, the position or the plan: those stay in the node's own
records (LOG_DIR/uav-<N>.jsonl), which only its host reads.
"""

from __future__ import annotations

from typing import Any

SHOWN_TIMINGS = ("generate", "share_wait", "cycle")
"""The latencies shown (ms): the secure call (a GPT-2's or lean model's generate, or the wait for the shares'
results) and the whole cycle."""


def cycle_line(rec: dict[str, Any]) -> str:
    """`key=value` fields of one cycle record (uav_node.node's), safe for a shared log."""
    fields: dict[str, Any] = {"cycle": rec.get("cycle"), "phase": rec.get("phase"), "decision": rec.get("decision")}
    if rec.get("command_kind") is not None:
        fields["kind"] = rec["command_kind"]
    elif "command" in rec:
        fields["kind"] = "unparsed"
    if rec.get("refusal_reason"):
        fields["guard"] = rec["refusal_reason"]
    elif rec.get("decision") == "approved":
        fields["guard"] = "approved"
    if rec.get("failsafe"):
        fields["failsafe"] = rec["failsafe"]
    if rec.get("mavlink_failed"):
        fields["mavlink_failed"] = True
    if rec.get("error_type"):
        fields["error"] = rec["error_type"]
    if rec.get("request_id"):
        fields["request"] = str(rec["request_id"])[:16]
    timings = rec.get("timings_ms") or {}
    for name in SHOWN_TIMINGS:
        if name in timings:
            fields[f"{name}_ms"] = round(float(timings[name]))
    if "agrees_with_expert" in rec:
        fields["expert_agrees"] = bool(rec["agrees_with_expert"])
    return " ".join(f"{k}={v}" for k, v in fields.items() if v is not None)
