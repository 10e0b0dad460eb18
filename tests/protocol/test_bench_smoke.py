"""Smoke test of the benchmark commands in their quickest modes (figures are not checked against targets).

`privswarm bench transport --quick` and `privswarm bench ops --quick` (in process and with
--parties processes) run through the CLI; each must write JSON with the expected keys and
positive figures, and leave no child process behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from privswarm.cli import app

pytestmark = pytest.mark.timeout(90)


def _children() -> list[int]:
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _run(args: list[str], json_path: Path) -> dict:
    result = CliRunner().invoke(app, [*args, "--quick", "--json", str(json_path)])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    assert not _children(), "a benchmark left child processes running"
    return json.loads(json_path.read_text())


def test_bench_transport_quick(tmp_path):
    report = _run(["bench", "transport"], tmp_path / "transport.json")
    assert report["quick"] is True
    for key in ("cpu", "cores", "python", "torch", "zenoh"):
        assert report["machine"][key]
    assert {(r["link"], r["op"]) for r in report["secure_mul"]} == {
        (link, op) for link in ("tls", "tcp") for op in ("mul (no trunc)", "mul + trunc")
    }
    for r in report["secure_mul"]:
        assert r["n"] > 0 and 0 < r["min_us"] <= r["median_us"] <= r["p99_us"]
        assert r["rounds"] == (1 if r["op"] == "mul (no trunc)" else 2)
        assert r["abs_error"] < 1e-3
        assert len(r["cpu_us_per_op_by_party"]) == 3 and all(c > 0 for c in r["cpu_us_per_op_by_party"])
        assert r["cpu_us_per_round_all_parties"] == pytest.approx(sum(r["cpu_us_per_op_by_party"]) / r["rounds"])
    assert [r["size_bytes"] for r in report["throughput"]] == [1024, 64 * 1024, 1024 * 1024, 16 * 1024 * 1024]
    for r in report["throughput"]:
        for key in ("zenoh_tls_mib_s", "zenoh_tcp_mib_s", "plain_tcp_mib_s", "tls_over_plain", "tcp_over_plain"):
            assert r[key] > 0, key
    assert set(report["ratio_zenoh_over_plain_at_1mib"]) == {"tls", "tcp"}
    assert len(report["targets"]) == 4 and all(isinstance(t["met"], bool) for t in report["targets"])
    # the same run's raw ping-pong between the same processes, and the mul's ratio over it (issue 30's keys)
    pp = report["raw_pingpong"]["tls"]
    assert pp["n"] == report["settings"]["mul_n"] and 0 < pp["min_us"] <= pp["median_us"] <= pp["p99_us"]
    assert report["raw_zenoh_pingpong_us"] == pp["median_us"]
    tls_mul = next(r for r in report["secure_mul"] if (r["link"], r["op"]) == ("tls", "mul (no trunc)"))
    assert report["mul_over_pingpong"] == pytest.approx(tls_mul["median_us"] / pp["median_us"])


@pytest.mark.parametrize("parties", ["inprocess", "processes"])
def test_bench_ops_quick(tmp_path, parties):
    from protocol.bench.ops import _cases

    report = _run(["bench", "ops", "--parties", parties], tmp_path / "ops.json")
    assert report["quick"] is True
    assert [r["op"] for r in report["ops"]] == [c.name for c in _cases(True)]
    for r in report["ops"]:
        assert r["rounds"] > 0 and r["bytes_per_element_max"] > 0 and r["ms_median"] > 0, r["op"]
        assert r["error"] is not None and r["error"] >= 0
    assert report["matmul_vs_plain"]["secure_matmul_ms"] > 0
    if parties == "processes":
        assert "zenoh" in report["machine"]["transport"]
