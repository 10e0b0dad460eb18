"""The model card (README.md beside the weights), written from the run's own figures.

Everything in the card comes from training.json (written by the training run) and the
evaluation JSON (written by `privswarm eval`), so the card cannot claim a figure that was
not measured.
"""

from __future__ import annotations

import json
from pathlib import Path

from command_model import evaluate


def _earlier_stages(model_dir: Path) -> list[str]:
    """Lines for the stages a warm-started run (--init-from) continued, from their training_stageN.json."""
    lines = []
    for path in sorted(model_dir.glob("training_stage*.json"), key=_stage_number):
        st = json.loads(path.read_text())
        if "averaged_from" in st:  # scripts/average_weights.py: no training of its own
            lines.append(f"- Before that, stage {st['stage']}: `{st['command']}`: the element-wise mean of the "
                         f"weights of {', '.join(st['averaged_from'])}, no training; {st['stopped']}.")
            continue
        last = st["history"][-1]
        lines.append(f"- Before that, stage {st['stage']}: `{st['command']}` (dropout {st['dropout']}, lr {st['lr']}): "
                     f"{st['steps']} steps, {last['elapsed_s'] / 60:.1f} min, validation loss {last['val_loss']:.4f}; "
                     f"{st['stopped']}.")
    return lines


def _stage_number(path: Path) -> tuple[int, str]:
    """training_stage10.json sorts after training_stage9.json."""
    digits = "".join(ch for ch in path.stem.removeprefix("training_stage") if ch.isdigit())
    return (int(digits) if digits else 0, path.name)


def _averaged_line(model_dir: Path) -> list[str]:
    """A line saying the weights are a mean of models (averaged.json from scripts/average_weights.py)."""
    path = model_dir / "averaged.json"
    if not path.exists():
        return []
    names = [m["model"] for m in json.loads(path.read_text())["models"]]
    return [f"- Weights: the element-wise mean of {len(names)} models' weights ({', '.join(names)}; "
            "`scripts/average_weights.py`). The run figures below are those of the last one."]


def _size_mb(directory: Path) -> float:
    return sum(p.stat().st_size for p in directory.iterdir() if p.is_file()) / 1e6


def _results(eval_jsons: list[Path]) -> dict[str, dict]:
    results: dict[str, dict] = {}
    for path in eval_jsons:
        report = json.loads(Path(path).read_text())
        for k, v in report["results"].items():  # the same system on another subset keeps its own row
            results[k if k not in results else f"{k} (n={v['n']})"] = v
    return results


def write_card(model_dir: Path, eval_jsons: list[Path], train_command: str, eval_commands: list[str],
               previous_jsons: list[Path] | None = None) -> Path:
    """The card; `previous_jsons`: the model this one replaced, evaluated on the same splits, as a second table.

    A `dataset.json` beside the weights ({"note": ...}) says what the run's training data was, when it was
    more than one `privswarm dataset generate` output.
    """
    model_dir = Path(model_dir)
    training = json.loads((model_dir / "training.json").read_text())
    config = json.loads((model_dir / "config.json").read_text())
    cfg = training["config"]
    results = _results(eval_jsons)
    data_note = model_dir / "dataset.json"
    data_lines = [f"- Data: {json.loads(data_note.read_text())['note']}"] if data_note.exists() else []
    n_params = _param_count(model_dir)
    m = training["machine"]
    lines = [
        "# PrivLLMSwarm default command model",
        "",
        "A GPT-2 (transformers `GPT2LMHeadModel`) trained from scratch on the synthetic caption -> command dataset "
        "(`privswarm dataset generate`; see Training for the runs' data). It reads one UAV's caption and writes "
        "one command of the swarm "
        "command language (`docs/commands.md`). The parties serve it under 3-party replicated secret sharing.",
        "",
        "## Shape",
        "",
        f"- {config['n_layer']} layers, {config['n_embd']} wide, {config['n_head']} heads, {config['n_positions']} "
        f"positions, vocabulary {config['vocab_size']} (byte-level BPE, one token per digit), tied LM head; "
        f"{n_params / 1e6:.2f} M parameters; {_size_mb(model_dir):.1f} MB on disk with the tokenizer.",
        f"- Trained MPC-aware: {cfg['mpc_aware']}. With MPC-aware training, the training forward used the engine's "
        "GELU (`accurate`) and its softmax exp (`command_model/mpc_aware.py`). Load it with "
        "`command_model.generate.load_model(dir, 'mpc')` to get what the parties compute.",
        "- Prompt format: `<caption><|command|>`; the model writes the command and `<|endoftext|>`.",
        "",
        "## Training",
        "",
        f"- Command: `{train_command}`",
        *_averaged_line(model_dir),
        *data_lines,
        f"- AdamW (lr {cfg['lr']}, weight decay {cfg['weight_decay']}, betas 0.9/0.98), "
        f"{cfg['warmup_ratio']:.0%} warm-up then linear decay, batch {cfg['batch_size']}, dropout {cfg['dropout']}, "
        f"gradient clip {cfg['grad_clip']}; early stopping on validation loss (patience {cfg['patience']} "
        f"evaluations every {cfg['eval_every']} steps).",
        f"- {training['train_examples']} training examples; {training['steps']} steps, "
        f"{training['epochs_completed']} full epochs; stopped: {training['stop_reason']}; "
        f"best validation loss {training['best_val_loss']:.4f}.",
        *_earlier_stages(model_dir),
        f"- Wall time: {training['wall_minutes']} min on {m['cores']} cores ({m['cpu']}), {m['threads']} torch "
        f"threads, Python {m['python']}, torch {m['torch']}.",
        "",
        "## Evaluation",
        "",
    ]
    for cmd in eval_commands:
        lines.append(f"- `{cmd}`")
    lines += ["", evaluate.table(results), ""]
    full = results.get("model (mpc) / test")
    if full is not None:
        def verdict(value: float, target: float) -> str:
            return "met" if value >= target else "missed"

        em, pr, cos = full["exact_match"], full["parse_rate"], full["cosine"]["mean"]
        lines.append(f"- Targets on the test split (n = {full['n']}): exact match >= 95 %: {100 * em:.2f} % "
                     f"({verdict(em, 0.95)}); parse rate >= 99.5 %: {100 * pr:.2f} % ({verdict(pr, 0.995)}); "
                     f"cosine >= 0.98: {cos:.4f} ({verdict(cos, 0.98)}).")
        if "exact_match_by_rule" in full:
            lines += ["", "Exact match on the test split by the expert rule that decides each caption "
                      "(`scenarios/expert.py`):", "", evaluate.rule_table(full["exact_match_by_rule"])]
    if previous_jsons:
        lines += ["", "The model this one replaced, evaluated the same way on the same splits:", "",
                  evaluate.table({f"previous {k}": v for k, v in _results(previous_jsons).items()}), ""]
    agreement = {k: v["agreement_with_secure"] for k, v in results.items() if "agreement_with_secure" in v}
    for k, v in agreement.items():
        lines.append(f"- {k}: the secure output is identical to the MPC-aware plaintext output for {100 * v:.1f} % "
                     "of the captions.")
    if not agreement:
        lines.append("- This model was not evaluated under secret sharing (`privswarm eval --functions secure`): "
                     "no secure-vs-plaintext figure is claimed for it.")
    lines += [
        "",
        "Here `test` is the dataset's test split, which uses the training caption styles. `heldout` is a caption "
        "family that no training sample uses: an upper-case telegraphic log. The untuned baseline has the same "
        "shape and tokenizer with random weights. The expert text is the label itself, which gives the upper bound "
        "of every metric. Cosine and BERTScore-style F1 use all-MiniLM-L6-v2 (`scenarios/text_metrics.py`).",
        "",
        "## Limitations",
        "",
        "- The model was trained on synthetic captions only. Phrasing far from the four training families "
        "degrades it, as the held-out row shows.",
        "- A command is flown only after `uav_node.commands.parse` and the onboard safety guard have accepted it.",
    ]
    card = model_dir / "README.md"
    card.write_text("\n".join(lines) + "\n")
    return card


def _param_count(model_dir: Path) -> int:
    """Parameters stored in the safetensors file (the tied LM head is stored once)."""
    from safetensors import safe_open

    total = 0
    with safe_open(str(model_dir / "model.safetensors"), framework="pt") as f:
        for name in f.keys():
            if not name.endswith((".attn.bias", ".attn.masked_bias")):
                total += _numel(f.get_slice(name).get_shape())
    return total


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= s
    return n
