"""The end-of-run lines of `privswarm demo`: a run whose nodes all ended is not a completed mission unless every
UAV flew every step, and the line says which did not."""

from __future__ import annotations

from scenarios.demo.report import end_of_run_lines


def _metrics(reached: list[int], ended: str = "completed") -> dict:
    per_uav = {str(u): {"ended": True, "end_reason": "landed", "reached": r, "steps": 5, "phase": "on_ground"}
               for u, r in enumerate(reached)}
    return {"run": {"ended": ended, "message": "every UAV node ended its mission", "wall_s": 100.0},
            "mission": {"completed": all(r == 5 for r in reached), "steps": 5, "per_uav": per_uav},
            "decision_ms": {"n": 3, "median": 2000.0, "p95": 3000.0}, "source": "secure",
            "plaintext_check": {"same_command": 3, "cycles": 3, "agreement": 1.0}}


def test_every_node_ended_but_steps_were_not_flown_names_them():
    line = end_of_run_lines(_metrics([3, 0, 5]))[0]
    assert line == ("mission not completed: every UAV node ended its mission; steps flown before the end: "
                    "uav-0 3/5, uav-1 0/5")


def test_a_completed_mission_and_a_limit_stop():
    assert end_of_run_lines(_metrics([5, 5]))[0].startswith("mission completed: every UAV flew all 5 steps")
    assert end_of_run_lines(_metrics([2, 2], ended="limit"))[0].startswith("mission not completed (limit): ")
