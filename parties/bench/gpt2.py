"""`privswarm bench gpt2`: secure GPT-2 prefill and generation, by phase, beside plaintext transformers.

Random weights of the named shape (seeded, so every party process rebuilds the
same model), or a saved model directory given as the config (the shipped command
model: `--config command_model/default`, compared with its MPC-aware plaintext
run).  With separate processes the model owner shares it beforehand and each party loads its own share file,
as the daemons do (in process, party 0 shares it online); a batch of random prompt one-hots
shared by party 1 (standing in for the UAVs).  Reports prefill seconds, seconds
per generated token, rounds and bytes per party by phase (embedding, attention,
MLP, LayerNorm, LM head, argmax), peak RSS, and plaintext transformers'
prefill and per-token time on the same weights in the same run.
"""

from __future__ import annotations

import contextlib
import os
import resource
import statistics
import tempfile
import threading
import time
from pathlib import Path

import torch

from protocol.bench.ops import write_report
from protocol.mpc import io
from protocol.mpc.party import Party

CONFIGS = {
    "tiny": {"n_layer": 1, "n_embd": 32, "n_head": 2, "vocab_size": 128, "n_positions": 64},
    "small": {"n_layer": 4, "n_embd": 256, "n_head": 4, "vocab_size": 2048, "n_positions": 128},
    "base": {"n_layer": 12, "n_embd": 768, "n_head": 12, "vocab_size": 50257, "n_positions": 1024},
}
PHASES = ("embedding", "attention", "mlp", "layernorm", "lm_head", "argmax")
SEED = 1234


_BUILD_LOCK = threading.Lock()


def is_model_dir(config: str) -> bool:
    return config not in CONFIGS and (Path(config) / "config.json").is_file()


def bench_shape(config: str) -> dict[str, int]:
    if not is_model_dir(config):
        return CONFIGS[config]
    from transformers import GPT2Config

    cfg = GPT2Config.from_pretrained(config, local_files_only=True)
    return {k: getattr(cfg, k) for k in CONFIGS["tiny"]}


def build_model(config: str):
    """The benchmark's model: a saved model directory, or transformers' own initialisation from a fixed seed
    (global RNG, hence the lock when three in-process parties build it at once)."""
    from transformers import GPT2Config, GPT2LMHeadModel

    with _BUILD_LOCK:  # also for from_pretrained: its meta-device initialisation is not thread-safe
        if is_model_dir(config):
            return GPT2LMHeadModel.from_pretrained(config, local_files_only=True, attn_implementation="eager").eval()
        torch.manual_seed(SEED)
        cfg = GPT2Config(**CONFIGS[config], activation_function="gelu_new")
        return GPT2LMHeadModel(cfg).eval()


def _weights(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().to(torch.float64) for k, v in model.state_dict().items()
            if not k.endswith((".attn.bias", ".attn.masked_bias"))}


def bench_prompt(config: str, prompt_len: int, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(SEED + 1)
    return torch.randint(0, bench_shape(config)["vocab_size"], (batch, prompt_len), generator=g)


def _phase_of(path: str) -> str:
    for part in path.split("/"):
        if part in PHASES:
            return part
    return "other"


def _op_of(path: str) -> str:
    """The phase and the first protocol below it, e.g. "attention/softmax" (finer than _phase_of)."""
    parts = path.split("/")
    for k, part in enumerate(parts):
        if part in PHASES:
            below = [q for q in parts[k + 1:] if q != part]
            return f"{part}/{below[0]}" if below else part
    return "other"


def _party_program(party: Party, config: str, prompt_len: int, new_tokens: int, public: bool,
                   batch: int = 1, prepared: dict | None = None, profile: bool = False) -> dict:
    """One party's run.  `prepared` (separate processes): {"model_dir", "share_dir"} written by the model owner
    beforehand, so each party loads only its own share file (or, public, the model), as the daemons do, and its
    peak RSS is a deployed party's; without it every party rebuilds the model and party 0 shares it online."""
    from parties.gpt2 import GPT2Shape, SecureGPT2

    torch.set_num_threads(1)
    if prepared is not None:
        from parties.weights import load_party_weights, public_weights

        shared = public_weights(prepared["model_dir"]) if public else \
            load_party_weights(party, prepared["share_dir"])[1]
    else:
        model = build_model(config)
        weights = _weights(model)
        del model
        if public:
            shared = weights
        else:
            with party.label("weights"):
                shared = {k: io.share_from_party(party, 0, v, v.shape) for k, v in weights.items()}
        del weights
    ids = bench_prompt(config, prompt_len, batch)
    vocab = bench_shape(config)["vocab_size"]
    onehot = torch.nn.functional.one_hot(ids, vocab).to(torch.int64)
    with party.label("input"):
        prompt = io.share_from_party(party, 1, onehot, onehot.shape, frac=0)
    from transformers import GPT2Config

    secure = SecureGPT2(party, GPT2Shape.from_hf(GPT2Config(**bench_shape(config))), shared)
    if profile:
        from protocol.mpc.round_profile import RoundProfile

        party.profile = RoundProfile()
    before = {k: (v.rounds, v.bytes_sent) for k, v in party.meter.by_label.items()}
    tokens = secure.generate(prompt, [prompt_len] * batch, new_tokens)
    by_phase: dict[str, dict[str, int]] = {}
    by_op: dict[str, dict[str, int]] = {}
    for path, counter in party.meter.by_label.items():
        r0, b0 = before.get(path, (0, 0))
        if counter.rounds - r0 == 0 and counter.bytes_sent - b0 == 0:
            continue
        top = "prefill" if path.startswith("prefill") else "decode" if path.startswith("decode") else "other"
        for table, key in ((by_phase, f"{top}/{_phase_of(path)}"), (by_op, f"{top}/{_op_of(path)}")):
            entry = table.setdefault(key, {"rounds": 0, "bytes": 0})
            entry["rounds"] += counter.rounds - r0
            entry["bytes"] += counter.bytes_sent - b0
    revealed = io.reveal(tokens)
    return {
        "party": party.index,
        "timings": secure.timings,
        "step_rounds": secure.step_rounds,
        "step_cpu": secure.step_cpu,
        "step_process_cpu": secure.step_process_cpu,
        "by_phase": by_phase,
        "by_op": by_op,
        "tokens": revealed.tolist(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "round_profile": party.profile.per_round_us() if party.profile is not None else None,
    }


def _plaintext(config: str, prompt_len: int, new_tokens: int, batch: int = 1) -> dict:
    """transformers on the same weights and prompts; a saved model runs with the MPC-aware functions
    (parties.mpc_aware), the functions the parties compute, so its tokens must equal theirs."""
    model = build_model(config)
    if is_model_dir(config):
        from parties import mpc_aware

        mpc_aware.install(model)
    ids = bench_prompt(config, prompt_len, batch)
    with torch.no_grad():
        start = time.perf_counter()
        out = model(ids, use_cache=True)
        prefill = time.perf_counter() - start
        past, nxt, tokens, steps = out.past_key_values, out.logits[:, -1].argmax(-1, keepdim=True), [], []
        for _ in range(new_tokens):
            tokens.append(nxt[:, 0].tolist())
            start = time.perf_counter()
            out = model(nxt, past_key_values=past, use_cache=True)
            steps.append(time.perf_counter() - start)
            past, nxt = out.past_key_values, out.logits[:, -1].argmax(-1, keepdim=True)
    rows = [[step[k] for step in tokens] for k in range(batch)]
    return {"prefill_s": prefill, "per_token_s": statistics.median(steps), "tokens": rows,
            "functions": "mpc-aware" if is_model_dir(config) else "exact"}


def _process_entry(spec: dict, stack: contextlib.ExitStack) -> dict:
    from protocol.bench.processes import DEPLOYMENT, open_party_session
    from protocol.net.zenoh_transport import run_party

    party = spec["party"]
    session, presence = open_party_session(spec, stack, party, spec["addresses"], tls=True)
    return run_party(session, DEPLOYMENT, bytes.fromhex(spec["sid"]), party, _party_program, spec["config"],
                     spec["prompt"], spec["new_tokens"], spec["public"], spec["batch"], spec.get("prepared"),
                     spec.get("profile", False), presence=presence, timeout_s=900.0)


def run_gpt2_benchmark(config: str = "small", prompt_len: int = 32, new_tokens: int = 16, parties: str = "processes",
                       public_weights: bool = False, json_path: Path | None = None, batch: int = 1,
                       profile: bool = False) -> dict:
    """`config` is a shape name (random weights) or a saved GPT-2 directory (e.g. command_model/default)."""
    if config not in CONFIGS and not is_model_dir(config):
        raise ValueError(f"unknown config '{config}' (choose from {sorted(CONFIGS)} or give a model directory)")
    if batch < 1:
        raise ValueError("batch must be at least 1")
    torch.set_num_threads(1)
    from transformers import GPT2Config, GPT2LMHeadModel  # noqa: F401  (lazy import: resolve before threads start)

    started = time.perf_counter()
    if parties == "inprocess":
        from protocol.mpc.runner import run_local

        results = run_local(_party_program, config, prompt_len, new_tokens, public_weights, batch, None, profile,
                            timeout_s=900.0)
    elif parties == "processes":
        from protocol.bench.processes import dev_pki, free_addresses, run_party_processes
        from protocol.mpc.party import new_session_id

        with tempfile.TemporaryDirectory(prefix="privswarm-bench-gpt2-") as tmp:
            pki = dev_pki(Path(tmp) / "pki")
            prepared = _prepare_weights(config, Path(tmp), public_weights)
            addresses, sid = free_addresses(3), new_session_id().hex()
            specs = [{"party": i, "addresses": addresses, "sid": sid, "pki": pki, "config": config,
                      "prompt": prompt_len, "new_tokens": new_tokens, "public": public_weights, "batch": batch,
                      "prepared": prepared, "profile": profile} for i in range(3)]
            results = run_party_processes("parties.bench.gpt2:_process_entry", specs, Path(tmp), timeout_s=3600.0)
    else:
        raise ValueError("parties must be 'inprocess' or 'processes'")
    plain = _plaintext(config, prompt_len, new_tokens, batch)
    report = _summarise(config, prompt_len, new_tokens, parties, public_weights, results, plain)
    if profile:
        report["round_profile_decode"] = [r["round_profile"] for r in results]
    report["wall_s"] = time.perf_counter() - started
    _print(report)
    return write_report(report, json_path)


def _prepare_weights(config: str, tmp: Path, public: bool) -> dict[str, str]:
    """The model owner's offline step: the model directory (saved here for a random shape) and, unless public,
    its shares (`privswarm model share`)."""
    from parties.weights import share_model

    model_dir = Path(config) if is_model_dir(config) else tmp / "model"
    if not is_model_dir(config):
        build_model(config).save_pretrained(model_dir, safe_serialization=True)
    share_dir = tmp / "shares"
    if not public:
        share_model(model_dir, share_dir)
    return {"model_dir": str(model_dir), "share_dir": str(share_dir)}


def _per_round_us(seconds: list[float], rounds: list[int]) -> float | None:
    """The median over steps of a step's seconds over its rounds, in microseconds (None without a full step)."""
    values = [t / n * 1e6 for t, n in zip(seconds, rounds, strict=True)]
    return statistics.median(values) if values else None


def _summarise(config, prompt_len, new_tokens, parties, public, results, plain) -> dict:
    from protocol.bench.ops import machine_facts

    prefill = max(dict(r["timings"]).get("prefill", 0.0) for r in results)
    decode = [max(r["timings"][k][1] for r in results) for k in range(1, len(results[0]["timings"]))]
    # A full decode step: logits, argmax, and the blocks for the next position (the last step has no blocks).
    full_steps = [n for phase, n in results[0]["step_rounds"][1:-1] if phase == "decode"]
    # CPU seconds of the busiest party: what the protocol costs in compute, apart from waiting and other load.
    cpu = [max(r["step_cpu"][k][1] for r in results) for k in range(len(results[0]["step_cpu"]))]
    # CPU seconds of the busiest party's whole process (all threads; with in-process parties, all three).
    pcpu = [max(r["step_process_cpu"][k][1] for r in results) for k in range(len(results[0]["step_process_cpu"]))]
    phases = sorted({k for r in results for k in r["by_phase"]})
    table = {k: {"rounds": results[0]["by_phase"].get(k, {}).get("rounds", 0),
                 "bytes_per_party": [r["by_phase"].get(k, {}).get("bytes", 0) for r in results]} for k in phases}
    ops = sorted({k for r in results for k in r["by_op"]})
    steps = max(1, new_tokens - 1)
    per_token_ops = {k[len("decode/"):]: {"rounds": results[0]["by_op"][k]["rounds"] / steps,
                                          "bytes_all_parties": sum(r["by_op"].get(k, {}).get("bytes", 0)
                                                                   for r in results) / steps}
                     for k in ops if k.startswith("decode/")}
    total = sum(sum(v["bytes_per_party"]) for v in table.values())
    prefill_bytes = sum(sum(v["bytes_per_party"]) for k, v in table.items() if k.startswith("prefill"))
    command_bytes = sum(sum(v["bytes_per_party"]) for k, v in table.items() if k.startswith(("prefill", "decode")))
    batch = len(results[0]["tokens"])
    machine = machine_facts()
    machine["parties"] = "3 processes, zenoh mTLS on 127.0.0.1" if parties == "processes" else "3 threads in process"
    if parties == "processes":
        machine["transport"] = "zenoh 1.x peers, mutual TLS, loopback"
    machine["load_average_at_end"] = list(os.getloadavg())
    return {
        "machine": machine,
        # issue 29's keys, comparable with a lean model's (parties.bench.command): every one of the new_tokens
        # decode steps runs (no end-token stop), so this is the constant-length cost of a command of that length.
        "rounds_prefill": results[0]["step_rounds"][0][1],
        "rounds_per_decode_step": statistics.median(full_steps) if full_steps else None,
        "decode_steps": len(results[0]["step_rounds"]) - 1,
        "rounds_per_command": sum(n for _, n in results[0]["step_rounds"]),
        "bytes_per_command": command_bytes / batch,
        "wall_s_per_command": prefill + sum(decode),
        # issue 30's keys: a full decode step's wall time over its rounds (the slowest party's step, median over
        # steps), and the busiest party's process CPU (every thread: engine, zenoh, callbacks) per round
        "wall_us_per_round_decode": _per_round_us(decode[:-1], full_steps),
        "cpu_us_per_round_decode_busiest": _per_round_us(pcpu[1:-1], full_steps),
        "config": {"name": config, **bench_shape(config)},
        "prompt_tokens": prompt_len,
        "batch": len(results[0]["tokens"]),
        "new_tokens": new_tokens,
        "weights": "public" if public else "secret-shared",
        "secure": {
            "prefill_s": prefill,
            "per_token_s_median": statistics.median(decode) if decode else None,
            "per_token_s_all": decode,
            "prefill_rounds": results[0]["step_rounds"][0][1],
            "prefill_cpu_s": cpu[0],
            "per_token_cpu_s_median": statistics.median(cpu[1:-1]) if len(cpu) > 2 else None,
            "prefill_process_cpu_s": pcpu[0],
            "per_token_process_cpu_s_median": statistics.median(pcpu[1:-1]) if len(pcpu) > 2 else None,
            "rounds_per_token": statistics.median(full_steps) if full_steps else None,
            "per_token_by_op": per_token_ops,
            "total_bytes_all_parties": total,
            "prefill_bytes_all_parties": prefill_bytes,
            "rounds_total": sum(v["rounds"] for v in table.values()),
            "by_phase": table,
            "peak_rss_mb_per_party": [r["peak_rss_mb"] for r in results],
            "tokens": results[0]["tokens"],
        },
        "plaintext_transformers": plain,
        "tokens_match_plaintext": all(row == plain["tokens"][k][: len(row)]
                                      for k, row in enumerate(results[0]["tokens"])),
    }


def _print(report: dict) -> None:
    m, s, p = report["machine"], report["secure"], report["plaintext_transformers"]
    c = report["config"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, python {m['python']}; {m['parties']}")
    print(f"model '{c['name']}': {c['n_layer']} layers, {c['n_embd']} wide, {c['n_head']} heads, vocabulary "
          f"{c['vocab_size']}, {c['n_positions']} positions; {report['weights']} weights; prompt "
          f"{report['prompt_tokens']} tokens x {report['batch']}, {report['new_tokens']} new tokens")
    per_token = s["per_token_s_median"]
    print(f"secure: prefill {s['prefill_s']:.3f} s ({s['prefill_rounds']} rounds, busiest party's CPU "
          f"{s['prefill_cpu_s']:.3f} s), per generated token {per_token:.3f} s (median, {s['rounds_per_token']} "
          f"rounds, CPU {s['per_token_cpu_s_median'] or 0:.3f} s; process CPU prefill "
          f"{s['prefill_process_cpu_s']:.3f} s, per token {s['per_token_process_cpu_s_median'] or 0:.3f} s), "
          f"{s['rounds_total']} rounds, {s['total_bytes_all_parties'] / 1e6:.1f} MB over all parties "
          f"({s['prefill_bytes_all_parties'] / 1e6:.1f} MB in prefill), peak RSS per party "
          f"{', '.join(f'{v:.0f}' for v in s['peak_rss_mb_per_party'])} MB")
    print(f"plaintext transformers ({p['functions']} functions, 1 thread): prefill {p['prefill_s'] * 1e3:.1f} ms, "
          f"per token {p['per_token_s'] * 1e3:.2f} ms; same tokens: {report['tokens_match_plaintext']}")
    print(f"{'phase':24s} {'rounds':>7s} {'MB party 0':>11s} {'MB party 1':>11s} {'MB party 2':>11s}")
    for k, v in s["by_phase"].items():
        b = v["bytes_per_party"]
        print(f"{k:24s} {v['rounds']:7d} {b[0] / 1e6:11.2f} {b[1] / 1e6:11.2f} {b[2] / 1e6:11.2f}")
    if report["wall_us_per_round_decode"] is not None:
        print(f"per decode round: {report['wall_us_per_round_decode']:.0f} us wall (median over full steps), "
              f"{report['cpu_us_per_round_decode_busiest']:.0f} us process CPU at the busiest party")
    for k, prof in enumerate(report.get("round_profile_decode") or []):
        if k == 0:
            print(f"{'decode round, us':18s} {'compute':>8s} {'encode':>7s} {'send':>7s} {'wait':>7s} {'decode':>7s} "
                  f"{'wall':>7s} {'cpu':>7s} {'torch calls':>11s}  (profiled: slower than above)")
        print(f"party {k:<12d} {prof['compute_us']:8.0f} {prof['encode_us']:7.0f} {prof['send_us']:7.0f} "
              f"{prof['wait_us']:7.0f} {prof['decode_us']:7.0f} {prof['wall_us']:7.0f} {prof['process_cpu_us']:7.0f} "
              f"{prof['torch_calls_per_round']:11.1f}")
    print(f"{'per full decode step':28s} {'rounds':>7s} {'kB all parties':>15s}")
    for k, v in s["per_token_by_op"].items():
        print(f"{k:28s} {v['rounds']:7.1f} {v['bytes_all_parties'] / 1e3:15.1f}")


