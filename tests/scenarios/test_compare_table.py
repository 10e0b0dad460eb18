"""Table III's rendering from a comparison: every row states what it protects and leaks, the sweep is a curve."""

from __future__ import annotations

import json

from scenarios.compare.plot import plot_comparison
from scenarios.compare.table import PROTECTION, footnote, rows, table3
from scenarios.demo.report import comparison_section

EPS = (1.0, 4.0)


def _figures(em: float, n: int = 10) -> dict:
    return {"n": n, "exact_match": em, "parse_rate": 1.0, "cosine": 0.5 + em / 2, "bertscore_f1": 0.9,
            "latency_ms": 10.0 / max(em, 0.1), "latency_ratio": 1.0 / max(em, 0.1), "bytes_per_command": 900.0}


def _comparison() -> dict:
    sweep = {"words+numbers": [_figures(e / 8) | {"eps_word": e, "eps_number": e, "eps_caption_mean": 38 * e}
                               for e in EPS],
             "words only": [_figures(e / 6) | {"eps_word": e, "eps_number": None, "eps_caption_mean": None}
                            for e in EPS]}
    train_dp = {"epsilon": 7.9, "delta": 1e-5, "steps": 120}
    train_fl = {"clients": {"a": 1, "b": 2}, "rounds": 3, "bytes_per_client": {"a": {"down": 30, "up": 30},
                                                                             "b": {"down": 30, "up": 30}},
                "model_bytes": 10}
    mpc = _figures(1.0, n=4) | {"agreement_with_plaintext": 4, "agreement_of": 4,
                                "plaintext_mirror_exact_match_all": 0.97,
                                "secure": {"batch": 4, "batches": 1, "decode_steps": [39]}, "bytes_per_command": 2.5e8}
    return {"captions": 10, "config": {"latency_captions": 5}, "measured_at": "now",
            "machine": {"cpu": "cpu", "cores": 2}, "load_average": {"start": [1, 2, 3], "end": [4, 5, 6]},
            "dp_inference_sweep": sweep,
            "rows": {"plaintext": _figures(0.97), "dp-sgd": _figures(0.9) | {"training": train_dp},
                     "fedavg": _figures(0.8) | {"training": train_fl, "bytes_per_command": 0.0}, "mpc": mpc}}


def test_every_row_says_what_it_protects_and_leaks():
    c = _comparison()
    table = table3(c).splitlines()
    assert len(table) == 2 + len(rows(c)) == 2 + 1 + 2 * len(EPS) + 3
    for line in table[2:]:
        cells = [x.strip() for x in line.strip("|").split("|")]
        assert len(cells) == 11 and all(cells[1:5])
    assert any("numbers in clear" in line for line in table)
    assert "250.0 MB" in table[-1] and "4/4 = plaintext" in table[-1]
    assert set(PROTECTION) >= {key for _, key, _ in rows(c)}


def test_footnote_gives_load_and_the_mpc_sample():
    note = footnote(_comparison())
    assert "1.00 2.00 3.00" in note and "upper bounds" in note
    assert "first 4 captions" in note and "60 B per client over 3 rounds" in note


def test_plot_and_the_demo_report_section(tmp_path):
    c = _comparison()
    plot_comparison(c, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 10_000
    assert comparison_section(tmp_path / "missing.json") == []
    (tmp_path / "comparison.json").write_text(json.dumps(c))
    section = "\n".join(comparison_section(tmp_path / "comparison.json"))
    assert "not this mission's" in section and table3(c) in section
