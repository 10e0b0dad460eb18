"""Command-model evaluation (`privswarm eval`): exact match, parse rate, per-field accuracy,
sentence-embedding cosine and BERTScore-style F1, for the model and its baselines.

Per-field accuracy is over the reference commands that have the field; a prediction that
does not parse, or parses to another command type, counts as wrong for every field.
"""

from __future__ import annotations

from dataclasses import dataclass

from uav_node.language import commands as cl

COORD_TOLERANCE_M = 0.5  # the "coordinates within 0.5 m"
SPEED_TOLERANCE_MS = 0.05  # speeds are written to 0.1 m/s: this is "the same number"
COORD_FIELDS = ("x", "y", "z")
SPEED_FIELDS = ("speed_ms",)
FORMATION_FIELDS = ("shape",)


@dataclass
class FieldTally:
    right: int = 0
    total: int = 0

    def add(self, ok: bool) -> None:
        self.right += int(ok)
        self.total += 1

    @property
    def rate(self) -> float | None:
        return self.right / self.total if self.total else None


def _parse(text: str):
    try:
        return cl.parse(text)
    except cl.CommandParseError:
        return None


def command_metrics(preds: list[str], refs: list[str]) -> dict:
    """The language-level metrics (no embedding model needed)."""
    if len(preds) != len(refs):
        raise ValueError("predictions and references differ in number")
    tallies = {k: FieldTally() for k in ("type", "coordinates", "speed", "formation")}
    exact = parsed = 0
    per_type: dict[str, FieldTally] = {}
    for p_text, r_text in zip(preds, refs, strict=True):
        ref = cl.parse(r_text)  # references are canonical by construction: a failure here is a dataset bug
        pred = _parse(p_text)
        exact += int(p_text == r_text)
        parsed += int(pred is not None)
        same_type = pred is not None and pred.kind == ref.kind
        tallies["type"].add(same_type)
        per_type.setdefault(ref.kind, FieldTally()).add(p_text == r_text)
        fields = type(ref).model_fields
        if any(f in fields for f in COORD_FIELDS):
            tallies["coordinates"].add(same_type and all(
                abs(getattr(pred, f) - getattr(ref, f)) <= COORD_TOLERANCE_M for f in COORD_FIELDS if f in fields))
        if any(f in fields for f in SPEED_FIELDS):
            tallies["speed"].add(same_type and all(
                abs(getattr(pred, f) - getattr(ref, f)) <= SPEED_TOLERANCE_MS for f in SPEED_FIELDS if f in fields))
        if any(f in fields for f in FORMATION_FIELDS):
            tallies["formation"].add(same_type and all(getattr(pred, f) == getattr(ref, f)
                                                       for f in FORMATION_FIELDS if f in fields))
    n = max(len(refs), 1)
    return {
        "n": len(refs),
        "exact_match": exact / n,
        "parse_rate": parsed / n,
        "field_accuracy": {k: t.rate for k, t in tallies.items()},
        "field_counts": {k: t.total for k, t in tallies.items()},
        "exact_match_by_type": {k: t.rate for k, t in sorted(per_type.items())},
    }


def exact_match_by_rule(preds: list[str], refs: list[str], rules: list[str]) -> dict[str, dict]:
    """Exact match per expert rule (`uav_node.language.expert.decide(state).rule`), with each rule's row count.

    Why: the command kinds hide which comparison failed (Return to home comes from four rules, Land from
    three), and the model's errors are concentrated in the rules that compare a reading with a threshold.
    """
    if not len(preds) == len(refs) == len(rules):
        raise ValueError("predictions, references and rules differ in number")
    tally: dict[str, FieldTally] = {}
    for p, r, rule in zip(preds, refs, rules, strict=True):
        tally.setdefault(rule, FieldTally()).add(p == r)
    return {k: {"n": t.total, "exact_match": t.rate} for k, t in sorted(tally.items(), key=lambda kv: -kv[1].total)}


def rule_table(by_rule: dict[str, dict]) -> str:
    """A markdown table of exact match per expert rule."""
    lines = ["| expert rule | n | exact match |", "|---|---|---|"]
    lines += [f"| {rule} | {v['n']} | {100 * v['exact_match']:.1f} % |" for rule, v in by_rule.items()]
    return "\n".join(lines)


def similarity_metrics(preds: list[str], refs: list[str], embedder=None) -> dict:
    """Cosine of sentence embeddings and BERTScore-style F1 (all-MiniLM-L6-v2, offline)."""
    from command_model import text_metrics as tm

    cos = tm.cosine_similarity(preds, refs, embedder=embedder)
    f1 = tm.bertscore_f1(preds, refs, embedder=embedder)
    return {"cosine": tm.summarize(cos), "bertscore_f1": tm.summarize(f1)}


def evaluate_texts(preds: list[str], refs: list[str], embedder=None) -> dict:
    return command_metrics(preds, refs) | similarity_metrics(preds, refs, embedder)


def table(results: dict[str, dict]) -> str:
    """A short markdown table of the headline figures, one row per system."""
    head = ("| system | n | exact match | parse rate | type | coords ±0.5 m | speed | formation | cosine "
            "| BERTScore F1 |")
    lines = [head, "|" + "---|" * 10]

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f} %"

    for name, r in results.items():
        fa = r["field_accuracy"]
        lines.append(f"| {name} | {r['n']} | {pct(r['exact_match'])} | {pct(r['parse_rate'])} | {pct(fa['type'])} | "
                     f"{pct(fa['coordinates'])} | {pct(fa['speed'])} | {pct(fa['formation'])} | "
                     f"{r['cosine']['mean']:.4f} | {r['bertscore_f1']['mean']:.4f} |")
    return "\n".join(lines)
