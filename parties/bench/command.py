"""`privswarm bench gpt2 --model DIR` for a lean command model: one secure command pass, by phase, beside plaintext.

The model owner shares the model beforehand (`privswarm model share`) and each party process loads only its own share
file, as the daemons do; party 1 shares a batch of prompt one-hots (standing in for the UAVs, which share at the
source: that upload is not counted in the command's rounds and bytes). The parties run the same pass the daemons run
for `command.generate` (parties.lean) and reveal the tokens to all only after the measurement, to check them against
the float model. Prompts are random tokens of the given length: the rounds do not depend on them, and the bytes only
on their length.

JSON keys (issue 29): rounds_prefill (the pass: prompt and slots in, every slot's token out), rounds_per_decode_step
and decode_steps (0: the pass writes every token), rounds_per_command (the same for every command), bytes_per_command
(party to party, all parties, the batch's bytes over its size), wall_s_per_command (a command's latency: its batch's
pass), plaintext_s_per_batch (the float model on the same batch, same run) and machine.
"""

from __future__ import annotations

import contextlib
import os
import resource
import tempfile
import time
from pathlib import Path

import torch

from protocol.bench.ops import write_report
from protocol.mpc import io
from protocol.mpc.party import Party

SEED = 1234
DEFAULT_PROMPT_TOKENS = 75
"""The median prompt length (caption + <|command|>) of the dataset's captions with the shipped tokenizer (measured
on 3,000 training captions: median 75, p90 101, max 117)."""


def bench_prompts(vocab: int, prompt_len: int, batch: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(SEED + 1)
    return torch.randint(0, vocab, (batch, prompt_len), generator=g)


def _party_program(party: Party, share_dir: str, prompt_len: int, batch: int) -> dict:
    from parties.lean import SecureLean
    from parties.weights import load_party_shares, party_weights

    torch.set_num_threads(1)
    manifest, shares = load_party_shares(share_dir, party.index)
    cfg = manifest.config.lean_config()
    weights = party_weights(party, shares)
    ids = bench_prompts(cfg.vocab_size, prompt_len, batch)
    onehot = torch.nn.functional.one_hot(ids, cfg.vocab_size).to(torch.int64)
    with party.label("input"):
        prompt = io.share_from_party(party, 1, onehot, onehot.shape, frac=0)
    secure = SecureLean(party, cfg, weights)
    before = {k: (v.rounds, v.bytes_sent) for k, v in party.meter.by_label.items()}
    rounds0, bytes0 = party.meter.total.rounds, party.meter.total.bytes_sent
    cpu0, started = time.thread_time(), time.perf_counter()
    tokens = secure.generate(prompt, [prompt_len] * batch)
    wall, cpu = time.perf_counter() - started, time.thread_time() - cpu0
    rounds, sent = party.meter.total.rounds - rounds0, party.meter.total.bytes_sent - bytes0
    by_op: dict[str, dict[str, int]] = {}
    for path, counter in party.meter.by_label.items():
        r0, b0 = before.get(path, (0, 0))
        if not path.startswith("forward") or (counter.rounds == r0 and counter.bytes_sent == b0):
            continue
        parts = [p for p in path.split("/") if p != "forward"]
        key = "/".join(parts[:2]) if parts else "forward"
        entry = by_op.setdefault(key, {"rounds": 0, "bytes": 0})
        entry["rounds"] += counter.rounds - r0
        entry["bytes"] += counter.bytes_sent - b0
    return {"party": party.index, "wall_s": wall, "cpu_s": cpu, "rounds": rounds, "bytes_sent": sent,
            "by_op": by_op, "tokens": io.reveal(tokens).tolist(),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _process_entry(spec: dict, stack: contextlib.ExitStack) -> dict:
    from protocol.bench.processes import DEPLOYMENT, open_party_session
    from protocol.net.zenoh_transport import run_party

    party = spec["party"]
    session, presence = open_party_session(spec, stack, party, spec["addresses"], tls=True)
    return run_party(session, DEPLOYMENT, bytes.fromhex(spec["sid"]), party, _party_program, spec["share_dir"],
                     spec["prompt"], spec["batch"], presence=presence, timeout_s=900.0)


def _plaintext(model_dir: Path, prompt_len: int, batch: int) -> dict:
    from parties.lean_model import load

    model = load(model_dir)
    ids = bench_prompts(model.cfg.vocab_size, prompt_len, batch)
    with torch.no_grad():
        model(ids, [prompt_len] * batch)  # warm-up
        started = time.perf_counter()
        tokens = model.predict(ids, [prompt_len] * batch)
        wall = time.perf_counter() - started
    return {"s_per_batch": wall, "tokens": tokens.tolist()}


def run_command_benchmark(model_dir: Path, prompt_len: int = DEFAULT_PROMPT_TOKENS, batch: int = 4,
                          parties: str = "processes", json_path: Path | None = None) -> dict:
    from parties.weights import share_model
    from protocol.bench.ops import machine_facts

    torch.set_num_threads(1)
    load_before = list(os.getloadavg())
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="privswarm-bench-command-") as tmp:
        share_dir = Path(tmp) / "shares"
        manifest = share_model(model_dir, share_dir)
        cfg = manifest.config.lean_config()
        if prompt_len + cfg.n_slots > cfg.n_positions:
            raise ValueError(f"a prompt of {prompt_len} and {cfg.n_slots} slots exceed {cfg.n_positions} positions")
        if parties == "inprocess":
            from protocol.mpc.runner import run_local

            results = run_local(_party_program, str(share_dir), prompt_len, batch, timeout_s=900.0)
        elif parties == "processes":
            from protocol.bench.processes import dev_pki, free_addresses, run_party_processes
            from protocol.mpc.party import new_session_id

            pki = dev_pki(Path(tmp) / "pki")
            addresses, sid = free_addresses(3), new_session_id().hex()
            specs = [{"party": i, "addresses": addresses, "sid": sid, "pki": pki, "share_dir": str(share_dir),
                      "prompt": prompt_len, "batch": batch} for i in range(3)]
            results = run_party_processes("parties.bench.command:_process_entry", specs, Path(tmp), timeout_s=3600.0)
        else:
            raise ValueError("parties must be 'inprocess' or 'processes'")
    plain = _plaintext(model_dir, prompt_len, batch)
    rounds = results[0]["rounds"]
    total_bytes = sum(r["bytes_sent"] for r in results)
    wall = max(r["wall_s"] for r in results)
    machine = machine_facts()
    machine["parties"] = "3 processes, zenoh mTLS on 127.0.0.1" if parties == "processes" else "3 threads in process"
    machine["load_average_at_start"] = load_before
    machine["load_average_at_end"] = list(os.getloadavg())
    ops = sorted({k for r in results for k in r["by_op"]})
    report = {
        "model": str(model_dir), "family": "lean", "n_layer": cfg.n_layer, "n_embd": cfg.n_embd,
        "slots": cfg.n_slots, "head_outputs": cfg.n_out, "prompt_tokens": prompt_len, "batch": batch,
        "rounds_prefill": rounds, "rounds_per_decode_step": 0, "decode_steps": 0, "rounds_per_command": rounds,
        "bytes_per_command": total_bytes / batch, "bytes_per_batch_all_parties": total_bytes,
        "wall_s_per_command": wall, "busiest_party_cpu_s": max(r["cpu_s"] for r in results),
        "plaintext_s_per_batch": plain["s_per_batch"], "secure_over_plaintext": wall / plain["s_per_batch"],
        "tokens_match_plaintext": results[0]["tokens"] == plain["tokens"],
        "by_op": {k: {"rounds": results[0]["by_op"].get(k, {}).get("rounds", 0),
                      "bytes_all_parties": sum(r["by_op"].get(k, {}).get("bytes", 0) for r in results)} for k in ops},
        "peak_rss_mb_per_party": [r["peak_rss_mb"] for r in results],
        "wall_s": time.perf_counter() - started, "machine": machine,
    }
    _print(report)
    return write_report(report, json_path)


def _print(r: dict) -> None:
    m = r["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, python {m['python']}; {m['parties']}; "
          f"load average {m['load_average_at_start'][0]:.2f} at start, {m['load_average_at_end'][0]:.2f} at end")
    print(f"lean command model {r['model']}: {r['n_layer']} blocks x {r['n_embd']}, {r['slots']} slots over "
          f"{r['head_outputs']} tokens; prompt {r['prompt_tokens']} tokens x batch {r['batch']}")
    print(f"rounds per command {r['rounds_per_command']} (one pass, no decode steps), "
          f"{r['bytes_per_command'] / 1e6:.1f} MB per command party to party (all parties), "
          f"{r['wall_s_per_command']:.3f} s a command (its batch's pass; busiest party CPU "
          f"{r['busiest_party_cpu_s']:.3f} s); plaintext float model {r['plaintext_s_per_batch'] * 1e3:.1f} ms a batch "
          f"(secure / plaintext {r['secure_over_plaintext']:.0f}x); same tokens as plaintext: "
          f"{r['tokens_match_plaintext']}")
    print(f"{'op':32s} {'rounds':>7s} {'MB all parties':>15s}")
    for k, v in r["by_op"].items():
        print(f"{k:32s} {v['rounds']:7d} {v['bytes_all_parties'] / 1e6:15.2f}")
