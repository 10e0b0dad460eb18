"""Table III from a comparison: what each approach protects, from whom, what it leaks, and its measured figures.

The protection columns are the approaches' designs (docs/baselines.md argues each; docs/security.md for MPC); every
number comes from the comparison (`scenarios.compare.harness.run_compare`), nothing from the seed paper.
"""

from __future__ import annotations

import math

from command_model.baselines.dp_text import GROUP_SIZE

PROTECTION: dict[str, dict[str, str]] = {
    "plaintext": {
        "caption": "no: the server reads it",
        "weights": "from the UAVs only (the server holds them)",
        "training": "no",
        "leaks": "every caption and command to the server",
    },
    "dp-inference": {
        "caption": f"words within their {GROUP_SIZE}-word group (eps per word), numbers within one unit (eps "
                   "per number), from the server",
        "weights": "from the UAVs only (the server holds them)",
        "training": "no",
        "leaks": "each word's group, the layout and length, the (noisy) command to the server",
    },
    "dp-inference-words": {
        "caption": f"words within their {GROUP_SIZE}-word group (eps per word), from the server",
        "weights": "from the UAVs only (the server holds them)",
        "training": "no",
        "leaks": "every number (positions, battery, altitudes) in the clear, each word's group, the command",
    },
    "dp-sgd": {
        "caption": "no: the server reads it",
        "weights": "from the UAVs only (the server holds them)",
        "training": "the fine-tune's rows, (eps, delta)-DP, from anyone with the weights or outputs",
        "leaks": "every caption and command to the server; the base model's own training rows (not DP)",
    },
    "fedavg": {
        "caption": "yes: inference is onboard, nothing is sent",
        "weights": "no: every UAV holds them (a captured UAV gives up the model)",
        "training": "raw rows stay on each UAV (updates reach the aggregator: no DP, no secure aggregation)",
        "leaks": "the weights to every UAV; each client's update to the aggregator",
    },
    "mpc": {
        "caption": "yes, from any one party (not from two colluding)",
        "weights": "yes, from any one party and from the UAVs",
        "training": "not addressed (the model is trained in the clear)",
        "leaks": "prompt length, timing and traffic volume (public by design); everything to two colluding parties",
    },
}

HEAD = ("| approach | caption at inference protected? | weights protected? | training data protected? | leaks | "
        "exact match | cosine | latency / command (ms) | x plaintext | bytes / command | n |")


def _num(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def _bytes(v: float) -> str:
    if v >= 1e6:
        return f"{v / 1e6:.1f} MB"
    if v >= 1e3:
        return f"{v / 1e3:.1f} kB"
    return f"{v:.0f} B"


def rows(comparison: dict) -> list[tuple[str, str, dict]]:
    """(label, protection key, figures) per table row, in the table's order."""
    r = comparison["rows"]
    out: list[tuple[str, str, dict]] = [("plaintext (server runs the model)", "plaintext", r["plaintext"])]
    for mode, key in (("words+numbers", "dp-inference"), ("words only", "dp-inference-words")):
        for p in comparison["dp_inference_sweep"].get(mode, []):
            eps_cap = p["eps_caption_mean"]
            cap = "none: numbers in clear" if eps_cap is None else f"mean {eps_cap:.0f}"
            out.append((f"DP at inference, {mode}, eps {p['eps_word']:g} (per caption: {cap})", key, p))
    if "dp-sgd" in r:
        t = r["dp-sgd"]["training"]
        out.append((f"DP-SGD fine-tune (eps {t['epsilon']:.2f}, delta {t['delta']:g}, {t['steps']} steps)", "dp-sgd",
                    r["dp-sgd"]))
    if "fedavg" in r:
        t = r["fedavg"]["training"]
        out.append((f"FedAvg fine-tune ({len(t['clients'])} UAV clients, {t['rounds']} rounds), onboard", "fedavg",
                    r["fedavg"]))
    if "mpc" in r:
        m = r["mpc"]
        steps = sorted(set(m["secure"]["decode_steps"]))
        out.append((f"MPC (3 parties, in-process, {m['secure']['batches']} batches of {m['secure']['batch']}, "
                    f"{'/'.join(map(str, steps))} decode steps; {m['agreement_with_plaintext']}/{m['agreement_of']} "
                    "= plaintext)", "mpc", m))
    return out


def table3(comparison: dict) -> str:
    """The markdown Table III."""
    lines = [HEAD, "|" + "---|" * 11]
    for label, key, f in rows(comparison):
        p = PROTECTION[key]
        lines.append(f"| {label} | {p['caption']} | {p['weights']} | {p['training']} | {p['leaks']} | "
                     f"{_num(f['exact_match'])} | {_num(f['cosine'])} | {_num(f['latency_ms'], 1)} | "
                     f"{_num(f['latency_ratio'], 2)} | {_bytes(f['bytes_per_command'])} | {f['n']} |")
    return "\n".join(lines)


def footnote(comparison: dict) -> str:
    """Where and how the figures were measured (load, sample sizes), under the table."""
    la = comparison["load_average"]
    cfg = comparison["config"]
    parts = [f"Measured {comparison['measured_at']} on {comparison['machine']['cpu']} "
             f"({comparison['machine']['cores']} cores, torch threads 1), {comparison['captions']} test captions "
             f"(latency: median of the first {cfg['latency_captions']}, one caption at a time).",
             f"Load average (1, 5, 15 min) {la['start'][0]:.2f} {la['start'][1]:.2f} {la['start'][2]:.2f} at the "
             f"start and {la['end'][0]:.2f} {la['end'][1]:.2f} {la['end'][2]:.2f} at the end: other jobs shared "
             "the cores, so latencies are upper bounds; the ratios to the plaintext row of this run are the "
             "comparable figures."]
    r = comparison["rows"]
    if "mpc" in r:
        m = r["mpc"]
        parts.append(f"The MPC row's accuracy is over its first {m['n']} captions (the plaintext mirror with the "
                     f"same functions gives {m['plaintext_mirror_exact_match_all']:.3f} on all "
                     f"{comparison['captions']}); its latency is the median batch's wall time (every UAV of a batch "
                     "waits for all of it), bytes are party-to-party plus the UAV's upload and download.")
    if "fedavg" in r:
        t = r["fedavg"]["training"]
        per = t["bytes_per_client"]
        mean = sum(v["down"] + v["up"] for v in per.values()) / len(per)
        parts.append(f"FedAvg's traffic is in training: {_bytes(mean)} per client over {t['rounds']} rounds "
                     f"(model {_bytes(t['model_bytes'])} down and up each round); per command, nothing.")
    parts.append("Plaintext, DP and DP-SGD bytes are the caption up and the command down (UTF-8, no framing).")
    return "\n\n".join(parts)
