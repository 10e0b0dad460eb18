"""`privswarm bench ops`: per-op rounds, bytes and time of the engine, in process.

Three party threads over the in-memory transport (one torch thread each), the
shapes a GPT-2 uses.  Prints a table with the machine facts and writes JSON.
Targets are reported as met/missed, never asserted (this is not a test).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from protocol.bench.machine import cpu_model
from protocol.mpc import approx, arith, compare, io, nonlinear
from protocol.mpc.party import Party
from protocol.mpc.ring import FRAC_BITS, RING_DTYPE, decode, encode
from protocol.mpc.runner import run_local
from protocol.mpc.shares import BShare


@dataclass
class OpResult:
    op: str
    shape: str
    elements: int
    rounds: int
    bytes_per_element_mean: float
    bytes_per_element_max: float
    ms_median: float
    cpu_ms_max_party: float
    error: float | None
    error_kind: str
    target: str = ""
    target_met: bool | None = None


@dataclass
class OpCase:
    name: str
    inputs: list[torch.Tensor]
    fn: Callable[..., object]
    reference: Callable[..., torch.Tensor] | None
    error_kind: str = "max abs"
    elements: int | None = None  # default: numel of the first input
    int_inputs: bool = False
    target: str = ""
    check: Callable[[OpResult], bool] | None = None


def machine_facts() -> dict[str, object]:
    cpu = cpu_model()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads_per_party": 1,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "frac_bits": FRAC_BITS,
        "transport": "in-memory (3 threads, real framing)",
    "timing": "ms: wall time of the op, max over parties; cpu ms: thread CPU time of the busiest party",
    }


def _gelu_exact(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def _cases(quick: bool) -> list[OpCase]:
    g = torch.Generator().manual_seed(7)
    seq, d_model, d_ff, heads = (8, 64, 256, 4) if quick else (32, 768, 3072, 12)
    vocab_big = 4096 if quick else 50257

    def randn(*shape, scale=1.0):
        return torch.randn(*shape, generator=g, dtype=torch.float64) * scale

    def uniform(lo, hi, *shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64) * (hi - lo) + lo

    causal = torch.tril(torch.ones(seq, seq, dtype=torch.bool))
    one_round = ("1 round, 8 B/elem", lambda r: r.rounds == 1 and abs(r.bytes_per_element_max - 8) < 0.01)
    return [
        OpCase("mul (no trunc)", [randn(seq, d_ff), randn(seq, d_ff)],
               lambda x, y: arith.mul(x, y, out_frac=x.frac + y.frac), lambda x, y: x * y, target=one_round[0],
               check=one_round[1]),
        OpCase("mul + trunc", [randn(seq, d_ff), randn(seq, d_ff)], lambda x, y: x * y, lambda x, y: x * y,
               target="2 rounds", check=lambda r: r.rounds == 2),
        OpCase("truncate", [randn(seq, d_ff)], lambda x: arith.truncate(x.upscale(2 * x.frac), x.frac),
               lambda x: x, target="<= 2 rounds", check=lambda r: r.rounds <= 2),
        OpCase(f"matmul ({seq}x{d_model})@({d_model}x{3 * d_model}) no trunc",
               [randn(seq, d_model), randn(d_model, 3 * d_model, scale=0.05)],
               lambda x, y: arith.matmul(x, y, out_frac=x.frac + y.frac), lambda x, y: x @ y,
               elements=seq * 3 * d_model, target=one_round[0], check=one_round[1]),
        OpCase(f"matmul ({seq}x{d_model})@({d_model}x{3 * d_model})",
               [randn(seq, d_model), randn(d_model, 3 * d_model, scale=0.05)], lambda x, y: x @ y,
               lambda x, y: x @ y, elements=seq * 3 * d_model),
        OpCase(f"matmul ({seq}x{d_model})@({d_model}x{d_ff})",
               [randn(seq, d_model), randn(d_model, d_ff, scale=0.05)], lambda x, y: x @ y,
               lambda x, y: x @ y, elements=seq * d_ff),
        OpCase("comparison (msb)", [randn(seq, d_ff, scale=10)], lambda x: compare.ltz(x),
               lambda x: (x < 0).to(torch.float64), error_kind="mismatches", int_inputs=False,
               target="<= 8 rounds, <= 48 B/elem",
               check=lambda r: r.rounds <= 8 and r.bytes_per_element_max <= 48),
        OpCase("relu", [randn(seq, d_ff, scale=3)], compare.relu, torch.relu),
        OpCase("gelu accurate", [randn(seq, d_ff, scale=3)], nonlinear.gelu, _gelu_exact,
               target="<= 200 B/elem, err <= 0.015",
               check=lambda r: r.bytes_per_element_max <= 200 and (r.error or 0) <= approx.GELU_ACCURATE_MAX_ERROR),
        OpCase("gelu paper", [randn(seq, d_ff, scale=3)], lambda x: nonlinear.gelu(x, "paper"), _gelu_exact),
        OpCase(f"exp ({heads}x{seq}x{seq})", [uniform(-14, 0, heads, seq, seq)], nonlinear.exp, torch.exp),
        OpCase(f"softmax ({heads}x{seq}x{seq}) causal", [uniform(-20, 20, heads, seq, seq)],
               lambda x: nonlinear.softmax(x, mask=causal),
               lambda x: torch.softmax(x.masked_fill(~causal, -math.inf), -1), target="err <= 1e-3",
               check=lambda r: (r.error or 0) <= 1e-3),
        OpCase(f"layernorm ({seq}x{d_model})", [randn(seq, d_model, scale=2) + 0.5], nonlinear.layernorm,
               lambda x: torch.nn.functional.layer_norm(x, (x.shape[-1],), eps=approx.LAYERNORM_EPS)),
        OpCase(f"reciprocal ({heads * seq})", [uniform(1, seq, heads * seq)], nonlinear.reciprocal,
               lambda x: 1 / x, error_kind="max rel"),
        OpCase(f"rsqrt ({seq})", [torch.logspace(-3, 3, seq, dtype=torch.float64)], nonlinear.rsqrt,
               lambda x: x.rsqrt(), error_kind="max rel"),
        OpCase("argmax (1x2048)", [randn(1, 2048)], compare.argmax,
               lambda x: torch.nn.functional.one_hot(x.argmax(-1), x.shape[-1]).to(torch.float64),
               error_kind="mismatches"),
        OpCase(f"argmax (1x{vocab_big})", [randn(1, vocab_big)], compare.argmax,
               lambda x: torch.nn.functional.one_hot(x.argmax(-1), x.shape[-1]).to(torch.float64),
               error_kind="mismatches"),
    ]


def _barrier(party: Party) -> None:
    token = torch.zeros(1, dtype=RING_DTYPE)
    with party.label("barrier"):
        for _ in range(2):
            party.exchange({party.next: token}, {party.prev: ((1,), RING_DTYPE)})


def _bench_program(party: Party, cases: list[OpCase], repeats: int):
    torch.set_num_threads(1)
    warm = io.share_from_party(party, 0, cases[0].inputs[0], cases[0].inputs[0].shape)
    io.reveal(warm * warm)  # first-use costs (allocator, kernels) stay out of the table
    out = []
    for case in cases:
        shares = [io.share_from_party(party, k % 3, t, t.shape) for k, t in enumerate(case.inputs)]
        times, cpu, counts = [], [], None
        result = None
        for _ in range(repeats):
            _barrier(party)
            before = party.meter.snapshot()
            start, start_cpu = time.perf_counter(), time.thread_time()
            result = case.fn(*shares)
            elapsed, used_cpu = time.perf_counter() - start, time.thread_time() - start_cpu
            after = party.meter.snapshot()
            times.append(elapsed)
            cpu.append(used_cpu)
            counts = (after.rounds - before.rounds, after.bytes_sent - before.bytes_sent)
        if isinstance(result, BShare):
            revealed = io.reveal_boolean(result).to(torch.float64)
        else:
            revealed = decode(io.reveal(result), result.frac)
        out.append((times, counts, revealed, cpu))
    return out


def _plain_matmul_ms(m: int, k: int, n: int, threads: int) -> float:
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    a = torch.randint(-(2**62), 2**62, (m, k), dtype=torch.int64)
    b = torch.randint(-(2**62), 2**62, (k, n), dtype=torch.int64)
    a @ b
    samples = []
    for _ in range(5):
        t = time.perf_counter()
        a @ b
        samples.append(time.perf_counter() - t)
    torch.set_num_threads(saved)
    return statistics.median(samples) * 1e3


def run_ops_benchmark(json_path: Path | None = None, quick: bool = False) -> dict:
    cases = _cases(quick)
    repeats = 1 if quick else 3
    per_party = run_local(_bench_program, cases, repeats, timeout_s=600.0)
    return _report(cases, per_party, repeats, quick, machine_facts(), json_path)


def _report(cases: list[OpCase], per_party: list, repeats: int, quick: bool, machine: dict,
            json_path: Path | None) -> dict:
    """Rows, the matmul comparison and the table from the three parties' `_bench_program` results
    (also used by protocol.bench.processes, whose parties are OS processes)."""
    rows: list[OpResult] = []
    for idx, case in enumerate(cases):
        times = [max(per_party[p][idx][0][r] for p in range(3)) for r in range(repeats)]
        cpu = [max(per_party[p][idx][3][r] for p in range(3)) for r in range(repeats)]
        rounds = per_party[0][idx][1][0]
        sent = [per_party[p][idx][1][1] for p in range(3)]
        got = per_party[0][idx][2]
        elements = case.elements or case.inputs[0].numel()
        error = None
        if case.reference is not None:
            ref = case.reference(*[decode(encode(t)) for t in case.inputs])
            if case.error_kind == "mismatches":
                error = float((got.round() != ref).sum())
            elif case.error_kind == "max rel":
                error = float(((got - ref).abs() / ref.abs()).max())
            else:
                error = float((got - ref).abs().max())
        row = OpResult(
            op=case.name,
            shape="x".join(str(d) for d in case.inputs[0].shape) if len(case.inputs) == 1
            else " , ".join("x".join(str(d) for d in t.shape) for t in case.inputs),
            elements=elements,
            rounds=rounds,
            bytes_per_element_mean=sum(sent) / 3 / elements,
            bytes_per_element_max=max(sent) / elements,
            ms_median=statistics.median(times) * 1e3,
            cpu_ms_max_party=statistics.median(cpu) * 1e3,
            error=error,
            error_kind=case.error_kind,
            target=case.target,
        )
        if case.check is not None:
            row.target_met = bool(case.check(row))
        rows.append(row)

    seq, d_model, d_ff = (8, 64, 256) if quick else (32, 768, 3072)
    plain_1 = _plain_matmul_ms(seq, d_model, d_ff, 1)
    plain_all = _plain_matmul_ms(seq, d_model, d_ff, os.cpu_count() or 1)
    secure = next(r for r in rows if r.op == f"matmul ({seq}x{d_model})@({d_model}x{d_ff})")
    comparison = {
        "plain_int64_matmul_ms_1_thread": plain_1,
        "plain_int64_matmul_ms_all_threads": plain_all,
        "secure_matmul_ms": secure.ms_median,
        "secure_matmul_cpu_ms_per_party": secure.cpu_ms_max_party,
        "ratio_to_plain_1_thread": secure.ms_median / plain_1,
        "cpu_ratio_per_party_to_plain_1_thread": secure.cpu_ms_max_party / plain_1,
        "ratio_to_plain_all_threads": secure.ms_median / plain_all,
        "target": "<= 3x one plain int64 matmul",
    }
    report = {"machine": machine, "quick": quick, "repeats": repeats,
              "ops": [asdict(r) for r in rows], "matmul_vs_plain": comparison}
    _print_table(report)
    return write_report(report, json_path)


def write_report(report: dict, json_path: Path | None) -> dict:
    """Write a benchmark's report as JSON (creating the folder) and say where; returns the report."""
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2))
        print(f"\nwrote {json_path}")
    return report


def _print_table(report: dict) -> None:
    m = report["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, python {m['python']}, "
          f"{m['transport']}, fixed point {m['frac_bits']} bits")
    header = (f"{'op':44s} {'rounds':>6s} {'B/el mean':>9s} {'B/el max':>9s} {'ms':>9s} {'cpu ms':>8s} "
              f"{'error':>10s}  target")
    print(header)
    print("-" * len(header))
    for r in report["ops"]:
        err = "" if r["error"] is None else f"{r['error']:.3g}"
        met = "" if r["target_met"] is None else (" [met]" if r["target_met"] else " [MISSED]")
        print(f"{r['op']:44s} {r['rounds']:6d} {r['bytes_per_element_mean']:9.1f} {r['bytes_per_element_max']:9.1f} "
              f"{r['ms_median']:9.1f} {r['cpu_ms_max_party']:8.1f} {err:>10s}  {r['target']}{met}")
    c = report["matmul_vs_plain"]
    print(f"\nsecure matmul {c['secure_matmul_ms']:.1f} ms vs plain int64 matmul "
          f"{c['plain_int64_matmul_ms_1_thread']:.1f} ms "
          f"(1 thread; {c['plain_int64_matmul_ms_all_threads']:.1f} ms all threads): "
          f"{c['ratio_to_plain_1_thread']:.2f}x / {c['ratio_to_plain_all_threads']:.2f}x (target <= 3x); "
          f"CPU per party {c['secure_matmul_cpu_ms_per_party']:.1f} ms = "
          f"{c['cpu_ratio_per_party_to_plain_1_thread']:.2f}x (3 parties share {m['cores']} cores "
          f"{m.get('parties', 'in process')})")
