"""The docker-compose topology in Linux network namespaces (scenarios.testbed.netns), under the lan and wan profiles.

The three party services of docker-compose.yml run their compose commands with deploy/compose/party.json,
each in its own namespace; two UAV-side clients (uav-0, uav-1) load deploy/compose/node.json and request
secure generations from their own namespaces; the compose setup service's `privswarm deploy init` makes the
keys (certificates for the service names, which resolve through per-namespace hosts files) and the weight
shares.  Every dialled zenoh link passes through the delay relay and each service's veth has a tbf rate.

The model is a random 1-layer GPT-2 with an untied, scaled LM head (the shipped model takes tens of seconds
per command on loopback, minutes under wan): its greedy output varies with the prompt, and the prompts are
chosen with a plaintext top-1 margin of at least MIN_MARGIN at every step, so that the secure tokens equal
the MPC-aware plaintext tokens by the engine's accuracy, not by luck.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
import torch

from scenarios.testbed.netns import PROFILES, ComposeNetns
from tests.harness.netns import require_netns, running_topology

VOCAB = 128
NEW_TOKENS = 4
PROMPTS = {"uav-0": [1, 2, 3, 4, 5, 6], "uav-1": [9, 40, 77, 3, 100, 12, 5, 61]}
MODEL_SEED = 6
LM_HEAD_SCALE = 25.0
"""Transformers' init (std 0.02) gives logits within ~0.1 of each other; x25 spreads them to margins of 0.1-2."""
MIN_MARGIN = 0.1
"""Plaintext top-1 minus top-2 logit at every step; the secure logits' error is ~1e-3 (README error bounds)."""
OP_TIMEOUT_S = 10.0
"""The parties' op timeout here (compose's party.json says 60 s; shorter keeps the cut-off test short)."""
ERROR_SLACK_S = 3.0
"""Time for a party's error to reach the client after its op fails (lan, a loaded 2-core machine)."""
REQUEST_TIMEOUT_S = 120.0


def _tiny_model(out: Path) -> Path:
    from transformers import GPT2Config, GPT2LMHeadModel

    torch.manual_seed(MODEL_SEED)
    cfg = GPT2Config(n_layer=1, n_embd=32, n_head=2, vocab_size=VOCAB, n_positions=64,
                     activation_function="gelu_new", tie_word_embeddings=False, bos_token_id=0, eos_token_id=0)
    model = GPT2LMHeadModel(cfg)
    with torch.no_grad():
        model.lm_head.weight.mul_(LM_HEAD_SCALE)
    model.save_pretrained(out)
    return out


def _plaintext(model_dir: Path, ids: list[int], new_tokens: int) -> tuple[list[int], list[float]]:
    """Greedy tokens of the MPC-aware plaintext model (parties.mpc_aware) and each step's margin."""
    from transformers import GPT2LMHeadModel

    from parties import mpc_aware

    model = GPT2LMHeadModel.from_pretrained(model_dir, attn_implementation="eager").eval()
    mpc_aware.install(model)
    x, out, margins = torch.tensor([ids]), [], []
    with torch.no_grad():
        for _ in range(new_tokens):
            logits = model(x).logits[0, -1].double()
            top = logits.topk(2).values
            margins.append(float(top[0] - top[1]))
            out.append(int(logits.argmax()))
            x = torch.cat([x, torch.tensor([[out[-1]]])], dim=1)
    return out, margins


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    require_netns()
    root = tmp_path_factory.mktemp("netns")
    model = _tiny_model(root / "model")
    expected = {}
    for uav, ids in PROMPTS.items():
        tokens, margins = _plaintext(model, ids, NEW_TOKENS)
        assert min(margins) >= MIN_MARGIN, f"prompt of {uav} has a near tie: {margins}"
        expected[uav] = tokens
    with running_topology(root / "run", uavs=2, profile="lan", model_dir=model, op_timeout_s=OP_TIMEOUT_S) as h:
        yield h, expected


def _generate_all(h: ComposeNetns, new_tokens: int = NEW_TOKENS) -> dict[str, dict]:
    for uav, client in h.clients.items():
        client.submit(PROMPTS[uav], VOCAB, new_tokens)
    return {uav: client.result(REQUEST_TIMEOUT_S) for uav, client in h.clients.items()}


def test_topology_is_the_compose_files(cluster):
    h, _ = cluster
    assert [s.name for s in h.parties] == ["operator-station-0", "operator-station-1", "compute-server"]
    for s in h.parties:  # the compose command, config path moved, and the daemon took the compose config
        assert "--config" in s.command
        assert re.search(r"event=started .*deployment=compose tls=True listen=0\.0\.0\.0:7447", h.log(s.name))
    # a party that dials another reaches it through its own relay, under the service name
    assert f"{h.links[0]['listen'][0]} operator-station-0" in h.hosts_file("operator-station-1")
    assert len(h.links) == 3 + 3 * len(h.clients)


@pytest.mark.parametrize("profile", ["lan", "wan"])
def test_secure_generation_across_namespaces_equals_plaintext(cluster, profile):
    h, expected = cluster
    h.set_profile(profile)
    mark = h.mark("operator-station-0")
    replies = _generate_all(h)
    for uav, reply in replies.items():
        assert reply["ok"], f"{uav}: {reply}\n{h.log_tails()}"
        assert reply["tokens"] == expected[uav], (uav, reply["tokens"], expected[uav])
    stats = h.batch_stats("operator-station-0", mark)
    rounds = sum(s["rounds"] for s in stats)
    assert rounds > 0, h.log("operator-station-0", mark)
    slowest = max(r["seconds"] for r in replies.values())
    # Every round waits for a message that crossed a relayed link: at least the one-way delay each.
    assert slowest >= rounds * PROFILES[profile].delay_ms / 1e3, (slowest, rounds)
    print(f"\n{profile}: {len(stats)} session(s), {rounds} rounds, "
          + ", ".join(f"{u} {r['seconds']:.2f} s" for u, r in replies.items()))


def test_a_party_cut_off_mid_run_times_out_naming_it_and_the_next_request_succeeds(cluster):
    h, expected = cluster
    h.set_profile("lan")
    client = h.clients["uav-0"]
    marks = {s.name: h.mark(s.name) for s in h.parties}
    client.submit(PROMPTS["uav-0"], VOCAB, 2 * NEW_TOKENS)
    for s in h.parties:  # the request reached every party; its session is starting
        h.wait_log(s.name, r"event=request client=uav-0", 30, since=marks[s.name])
    time.sleep(0.5)
    cut_at = time.monotonic()
    h.cut("compute-server")
    try:
        reply = client.result(REQUEST_TIMEOUT_S)
        waited = time.monotonic() - cut_at
    finally:
        h.reconnect("compute-server")
    assert not reply["ok"], reply
    assert re.search(r"timed out after [0-9.]+ s waiting for party 2|party 2 left the network", reply["error"]), reply
    # The peers notice within the zenoh lease (5 s, LinkTuning.lease_ms) or else the op timeout.
    assert waited <= OP_TIMEOUT_S + ERROR_SLACK_S, (waited, reply)
    assert client.wait_for_parties(60)["ok"]
    reply = client.generate(PROMPTS["uav-0"], VOCAB, NEW_TOKENS, REQUEST_TIMEOUT_S)
    assert reply["ok"], f"{reply}\n{h.log_tails()}"
    assert reply["tokens"] == expected["uav-0"]


def test_bench_gpt2_netem_times_generation_per_profile(tmp_path):
    """`privswarm bench gpt2 --netem` through the same harness (its own namespaces), on the tiny shape."""
    import json
    import os
    import subprocess
    import sys

    require_netns()
    out = tmp_path / "netem.json"
    run = subprocess.run([str(Path(sys.executable).parent / "privswarm"), "bench", "gpt2", "--config", "tiny",
                          "--netem", "lan", "--prompt", "4", "--new-tokens", "2", "--json", str(out)],
                         capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    report = json.loads(out.read_text())
    (row,) = report["requests"]
    assert row["profile"] == "lan" and row["rounds"] > 0 and row["seconds"] > 0
    assert len(row["tokens"]) == 2 and row["tokens_match_plaintext"] == (row["tokens"] == report["plaintext_tokens"])
    # the tiny shape's random weights: plaintext margin 0.13 at the first step (0.03 at the second)
    assert row["tokens"][0] == report["plaintext_tokens"][0]
    assert report["by_profile"]["lan"]["profile"]["delay_ms"] == PROFILES["lan"].delay_ms
    assert "lan" in run.stdout and "machine:" in run.stdout
