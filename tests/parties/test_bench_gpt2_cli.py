"""`privswarm bench gpt2 --batch`: the benchmark runs several prompts as one batched secure forward per step."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from scenarios.demo.run import script

BATCH = 2
NEW_TOKENS = 2


@pytest.mark.parametrize("parties", ["inprocess", "processes"])
def test_bench_gpt2_runs_a_batch_of_prompts_and_reports_each_row(tmp_path, parties):
    """In process party 0 shares the weights online; as processes each party loads its own share file."""
    out = tmp_path / "gpt2.json"
    run = subprocess.run([script("privswarm"), "bench", "gpt2", "--config", "tiny", "--prompt", "4", "--new-tokens",
                          str(NEW_TOKENS), "--batch", str(BATCH), "--parties", parties, "--json", str(out)],
                         capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"prompt 4 tokens x {BATCH}" in run.stdout
    report = json.loads(out.read_text())
    assert report["batch"] == BATCH
    assert len(report["secure"]["tokens"]) == BATCH
    assert all(len(row) == NEW_TOKENS for row in report["secure"]["tokens"])
    assert len(report["plaintext_transformers"]["tokens"]) == BATCH
    assert report["secure"]["rounds_total"] > 0
    assert len(report["secure"]["peak_rss_mb_per_party"]) == 3


def test_bench_gpt2_refuses_a_batch_with_netem():
    run = subprocess.run([script("privswarm"), "bench", "gpt2", "--netem", "lan", "--batch", "2"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "--batch" in run.stderr


def test_bench_gpt2_profile_breaks_each_decode_round_down_at_every_party(tmp_path):
    out = tmp_path / "gpt2.json"
    run = subprocess.run([script("privswarm"), "bench", "gpt2", "--config", "tiny", "--prompt", "4", "--new-tokens",
                          "3", "--parties", "processes", "--profile", "--json", str(out)],
                         capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["wall_us_per_round_decode"] > 0 and report["cpu_us_per_round_decode_busiest"] > 0
    profiles = report["round_profile_decode"]
    assert len(profiles) == 3
    rounds = report["rounds_per_command"] - report["rounds_prefill"]  # every decode step was profiled
    for prof in profiles:
        assert prof["rounds"] == rounds
        assert prof["torch_calls_per_round"] > 1 and prof["wait_us"] > 0 and prof["compute_us"] > 0
    assert "decode round, us" in run.stdout
