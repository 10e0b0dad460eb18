"""The comparison's figure: exact match against latency per command (left), and against the DP-at-inference
epsilon (right), the sweep as curves and the other approaches as points or levels."""

from __future__ import annotations

from pathlib import Path

NAMES = {"plaintext": "plaintext", "dp-sgd": "DP-SGD fine-tune", "fedavg": "FedAvg (onboard)",
         "mpc": "MPC (3 parties)"}
SWEEPS = (("words+numbers", "o-"), ("words only", "s--"))


def plot_comparison(comparison: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    for mode, style in SWEEPS:
        curve = comparison["dp_inference_sweep"].get(mode, [])
        if not curve:
            continue
        ax.plot([p["latency_ms"] for p in curve], [p["exact_match"] for p in curve], style,
                label=f"DP at inference, {mode}")
        for p in curve:
            ax.annotate(f"eps {p['eps_word']:g}", (p["latency_ms"], p["exact_match"]), fontsize=7,
                        textcoords="offset points", xytext=(4, -3))
        ax2.plot([p["eps_word"] for p in curve], [p["exact_match"] for p in curve], style,
                 label=f"DP at inference, {mode}")
    for k, (key, label) in enumerate(NAMES.items()):
        r = comparison["rows"].get(key)
        if r:
            ax.plot([r["latency_ms"]], [r["exact_match"]], "*", markersize=12, label=f"{label} (n={r['n']})",
                    color=f"C{k + 2}")
            ax2.axhline(r["exact_match"], ls=":", lw=1, color=f"C{k + 2}", label=f"{label} (n={r['n']})")
    ax.set_xscale("log")
    ax.set_xlabel("latency per command (ms, log scale; upper bounds on a shared machine)")
    ax.set_title(f"Accuracy against latency: {comparison['captions']} test captions, one run")
    ax2.set_xscale("log", base=2)
    ax2.set_xlabel("DP at inference: epsilon per word (and per number unit)")
    ax2.set_title("Accuracy against epsilon")
    for a in (ax, ax2):
        a.set_ylabel("exact match")
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
