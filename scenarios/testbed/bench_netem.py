"""`privswarm bench gpt2 --netem PROFILE`: secure-generation latency through the network-namespace harness.

The compose topology (scenarios.testbed.netns.ComposeNetns): the three party daemons, each in its own namespace,
serving the model's weight shares (`privswarm deploy init --model`), and one UAV-side client (uav-0) in a
fourth that requests greedy generations (uav_node.links.mpc_client.generate) over relayed, rate-limited links.
For each profile in turn (switched without restarting anything) it times `repeats` requests as the UAV
sees them (share, upload, the parties' session, results, reconstruction) and reads the parties' public
session figures (rounds, bytes, session ms) from their `batch_done` log lines.  The model is a saved
GPT-2 directory or a named shape with the benchmark's seeded random weights (parties.bench.gpt2), saved
to a temporary directory; the plaintext reference is that model with the MPC-aware functions
(parties.mpc_aware), i.e. what the parties compute.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from parties.bench.gpt2 import bench_prompt, bench_shape, build_model, is_model_dir
from protocol.bench.ops import machine_facts, write_report
from scenarios.testbed.netns import PROFILES, ComposeNetns

REQUEST_TIMEOUT_S = 3600.0
"""One request's limit on the client side (the parties' own op timeout, from party.json, fails it sooner)."""


def _plaintext_tokens(model_dir: Path, ids: list[int], new_tokens: int) -> list[int]:
    from transformers import GPT2LMHeadModel

    from parties import mpc_aware

    model = GPT2LMHeadModel.from_pretrained(model_dir, local_files_only=True, attn_implementation="eager").eval()
    mpc_aware.install(model)
    x, out = torch.tensor([ids]), []
    with torch.no_grad():
        for _ in range(new_tokens):
            out.append(int(model(x).logits[0, -1].argmax()))
            x = torch.cat([x, torch.tensor([[out[-1]]])], dim=1)
    return out


def run_netem_benchmark(config: str = "small", prompt_len: int = 32, new_tokens: int = 16,
                        profiles: tuple[str, ...] = ("lan",), repeats: int = 1,
                        json_path: Path | None = None) -> dict:
    unknown = [p for p in profiles if p not in PROFILES]
    if unknown:
        raise ValueError(f"unknown network profile(s) {unknown} (choose from {', '.join(PROFILES)})")
    if repeats < 1:
        raise ValueError("repeats must be at least 1")
    torch.set_num_threads(1)
    started = time.perf_counter()
    load_start = [round(v, 2) for v in os.getloadavg()]
    shape = bench_shape(config)
    ids = [int(t) for t in bench_prompt(config, prompt_len)[0]]
    rows = []
    with tempfile.TemporaryDirectory(prefix="privswarm-netem-") as tmp:
        model_dir = Path(config) if is_model_dir(config) else Path(tmp) / "model"
        if not is_model_dir(config):
            build_model(config).save_pretrained(model_dir)
        expected = _plaintext_tokens(model_dir, ids, new_tokens)
        with ComposeNetns(Path(tmp) / "run", uavs=1, profile=profiles[0], model_dir=model_dir) as h:
            client = h.clients["uav-0"]
            for name in profiles:
                h.set_profile(name)
                for k in range(repeats):
                    mark = h.mark("operator-station-0")
                    reply = client.generate(ids, shape["vocab_size"], new_tokens, REQUEST_TIMEOUT_S)
                    if not reply["ok"]:
                        raise RuntimeError(f"{name}: request {k} failed: {reply['error']}\n{h.log_tails()}")
                    stats = h.batch_stats("operator-station-0", mark)
                    row = {"profile": name, "repeat": k, "seconds": reply["seconds"],
                           "session_ms_party0": sum(s["ms"] for s in stats),
                           "rounds": sum(s["rounds"] for s in stats),
                           "bytes_party0": sum(s["bytes"] for s in stats),
                           "prefill_ms_party0": sum(s["phases"].get("gpt2.generate/prefill", {}).get("ms", 0.0)
                                                    for s in stats),
                           "decode_ms_party0": sum(s["phases"].get("gpt2.generate/decode", {}).get("ms", 0.0)
                                                   for s in stats),
                           "upload_bytes": reply["upload_bytes"], "result_bytes": reply["result_bytes"],
                           "tokens": reply["tokens"], "tokens_match_plaintext": reply["tokens"] == expected}
                    rows.append(row)
                    _print_row(row, new_tokens)
    summary = {name: {"seconds_median": statistics.median(r["seconds"] for r in rows if r["profile"] == name),
                      "profile": vars(PROFILES[name])} for name in profiles}
    machine = machine_facts()
    machine["load_average_at_start"] = load_start
    machine["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]  # other work on the machine
    machine["parties"] = ("3 party daemons + 1 UAV client, each in its own network namespace (testbed.netns); "
                          "zenoh mTLS through the delay relay, tbf rate on every veth")
    report = {"machine": machine, "config": {"name": config, **shape}, "prompt_tokens": prompt_len,
              "new_tokens": new_tokens, "weights": "secret-shared", "plaintext_tokens": expected,
              "requests": rows, "by_profile": summary, "wall_s": time.perf_counter() - started}
    _print_summary(report)
    return write_report(report, json_path)


def _print_row(row: dict, new_tokens: int) -> None:
    print(f"  {row['profile']:6s} #{row['repeat']}: {row['seconds']:.2f} s ({row['seconds'] / new_tokens:.2f} s per "
          f"token; at party 0 prefill {row['prefill_ms_party0'] / 1e3:.2f} s, decode "
          f"{row['decode_ms_party0'] / 1e3:.2f} s), {row['rounds']} rounds, party 0 sent "
          f"{row['bytes_party0'] / 1e6:.1f} MB, "
          f"same tokens as plaintext: {row['tokens_match_plaintext']}", flush=True)


def _print_summary(report: dict) -> None:
    m, c = report["machine"], report["config"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, python {m['python']}, load average "
          f"{m['load_average_at_end']} at the end; {m['parties']}")
    print(f"model '{c['name']}': {c['n_layer']} layers, {c['n_embd']} wide, vocabulary {c['vocab_size']}; prompt "
          f"{report['prompt_tokens']} tokens, {report['new_tokens']} new tokens")
    print(f"{'profile':8s} {'rate':>10s} {'delay':>8s} {'jitter':>7s} {'loss':>5s} {'latency s':>10s} "
          f"{'ms/round':>9s}")
    for name, s in report["by_profile"].items():
        p = s["profile"]
        rows = [r for r in report["requests"] if r["profile"] == name]
        per_round = statistics.median(r["seconds"] / r["rounds"] * 1e3 for r in rows)
        print(f"{name:8s} {p['rate_mbit']:>6g} Mb/s {p['delay_ms']:>5g} ms {p['jitter_ms']:>4g} ms "
              f"{p['loss'] * 100:>4g}% {s['seconds_median']:>10.2f} {per_round:>9.1f}")
