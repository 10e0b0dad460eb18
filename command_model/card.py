"""The model card (README.md beside the weights) and the model's history, written from the runs' own figures.

Everything in them comes from training.json (written by the training run), the evaluation JSON (written by
`privswarm eval`) and the earlier stages' records, so neither can claim a figure that was not measured.

The card is package data, shipped with the weights, and stays short: what the model is, its intended use, its
figures, one paragraph on training and its limitations. The history directory (`docs/model-history/` for the
shipped model, never installed) keeps the rest: `dataset.json` ({"note": ...}, what the training data was when it
was more than one `privswarm dataset generate` output), one `training_stageN.json` per earlier stage, the
evaluation records, and its README.md, whose generated part lists them with the model the shipped one replaced.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from command_model import evaluate

HISTORY_DIR = Path(__file__).resolve().parents[1] / "docs" / "model-history"
"""The shipped model's history in a repository checkout (not part of the installed package)."""

HISTORY_MARKER = "<!-- Below this line: written by `privswarm train card`; edit the text above it. -->"
"""The history README's hand-written preface (kept on every rewrite) ends at this line."""

_REPO_ROOT = Path(__file__).resolve().parents[1]

_DEFAULT_PREFACE = """# Model history

How the model beside this directory's records was made: the training data, every stage, and the evaluation
records. The model card beside the weights has the shipped figures.
"""


def _earlier_stages(history_dir: Path) -> list[str]:
    """One line per stage the shipped run continued (--init-from), from their training_stageN.json."""
    lines = []
    for path in sorted(history_dir.glob("training_stage*.json"), key=_stage_number):
        st = json.loads(path.read_text())
        if "averaged_from" in st:  # scripts/model/average_weights.py: no training of its own
            lines.append(f"- Stage {st['stage']}: `{st['command']}`: the element-wise mean of the "
                         f"weights of {', '.join(st['averaged_from'])}, no training; {st['stopped']}.")
            continue
        last = st["history"][-1]
        lines.append(f"- Stage {st['stage']}: `{st['command']}` (dropout {st['dropout']}, lr {st['lr']}): "
                     f"{st['steps']} steps, {last['elapsed_s'] / 60:.1f} min, validation loss {last['val_loss']:.4f}; "
                     f"{st['stopped']}.")
    return lines


def _stage_names(history_dir: Path | None) -> list[str]:
    if history_dir is None:
        return []
    paths = sorted(history_dir.glob("training_stage*.json"), key=_stage_number)
    return [str(json.loads(p.read_text())["stage"]) for p in paths]


def _stage_number(path: Path) -> tuple[int, str]:
    """training_stage10.json sorts after training_stage9.json."""
    digits = "".join(ch for ch in path.stem.removeprefix("training_stage") if ch.isdigit())
    return (int(digits) if digits else 0, path.name)


def _natural(path: Path) -> list:
    """stage3-eval-mpc.json sorts before stage36-eval-mpc.json and stage38-...: numbers compare as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _averaged_sentence(model_dir: Path) -> str:
    """A sentence saying the weights are a mean of models (averaged.json from scripts/model/average_weights.py)."""
    path = model_dir / "averaged.json"
    if not path.exists():
        return ""
    names = [m["model"] for m in json.loads(path.read_text())["models"]]
    return (f" The weights are the element-wise mean of {len(names)} models' weights ({', '.join(names)}; "
            "`scripts/model/average_weights.py`); the run figures are those of the last one.")


def _size_mb(directory: Path) -> float:
    return sum(p.stat().st_size for p in directory.iterdir() if p.is_file()) / 1e6


def _results(eval_jsons: list[Path]) -> dict[str, dict]:
    results: dict[str, dict] = {}
    for path in eval_jsons:
        report = json.loads(Path(path).read_text())
        for k, v in report["results"].items():  # the same system on another subset keeps its own row
            results[k if k not in results else f"{k} (n={v['n']})"] = v
    return results


def _shown(path: Path) -> str:
    """A path as the card prints it: relative to the repository when inside it."""
    try:
        return Path(path).resolve().relative_to(_REPO_ROOT).as_posix()
    except ValueError:
        return str(path)


def _run_summary(training: dict, train_command: str) -> str:
    """The shipped run in one sentence group: command, optimiser, data size, stopping, wall time."""
    cfg, m = training["config"], training["machine"]
    if "best_val_exact" in training:  # command_model.lean_train
        return (f"`{train_command}`: AdamW (lr {cfg['lr']}, weight decay {cfg['weight_decay']}), {cfg['warmup_steps']} "
                f"warm-up steps then a cosine decay to {cfg['min_lr_ratio']} of it over a {cfg['max_minutes']} min "
                f"budget, batch {cfg['batch_size']}, gradient clip {cfg['grad_clip']}, cross-entropy over the "
                f"{'slots'}, the best validation exact match kept (every {cfg['eval_every']} steps on "
                f"{cfg['val_limit']} rows); {training['train_examples']} training examples, {training['steps']} "
                f"steps, full epochs: {training['epochs_completed']}, best validation exact match "
                f"{100 * training['best_val_exact']:.1f} % (loss {training['best_val_loss']:.4f}); "
                f"{training['wall_minutes']} min on {m['cores']} cores ({m['cpu']}), {cfg['threads']} torch threads, "
                f"Python {m['python']}, torch {m['torch']}.")
    return (f"`{train_command}`: AdamW (lr {cfg['lr']}, weight decay {cfg['weight_decay']}, betas 0.9/0.98), "
            f"{cfg['warmup_ratio']:.0%} warm-up then linear decay, batch {cfg['batch_size']}, dropout "
            f"{cfg['dropout']}, gradient clip {cfg['grad_clip']}, early stopping on validation loss (patience "
            f"{cfg['patience']} evaluations every {cfg['eval_every']} steps); {training['train_examples']} training "
            f"examples, {training['steps']} steps, full epochs: {training['epochs_completed']}, stopped: "
            f"{training['stop_reason']}, best validation loss {training['best_val_loss']:.4f}; "
            f"{training['wall_minutes']} min on {m['cores']} cores ({m['cpu']}), {m['threads']} torch threads, "
            f"Python {m['python']}, torch {m['torch']}.")


def write_card(model_dir: Path, eval_jsons: list[Path], train_command: str, eval_commands: list[str],
               previous_jsons: list[Path] | None = None, history_dir: Path | None = None) -> Path:
    """Write model_dir/README.md, and history_dir/README.md when a history directory is given.

    `previous_jsons`: the model this one replaced, evaluated on the same splits; its table goes to the history,
    so it needs `history_dir`. Nothing but README.md is written into model_dir.
    """
    model_dir = Path(model_dir)
    if previous_jsons and history_dir is None:
        raise ValueError("the replaced model's figures go to the history: give history_dir")
    training = json.loads((model_dir / "training.json").read_text())
    config = json.loads((model_dir / "config.json").read_text())
    cfg = training["config"]
    results = _results(eval_jsons)
    n_params = _param_count(model_dir)
    files = sorted(p.name for p in model_dir.iterdir() if p.is_file() and p.name != "README.md")
    lines = ["# PrivLLMSwarm default command model", ""]
    if config.get("model_type") == "privswarm-lean":
        lines += _lean_model_lines(config, n_params, _size_mb(model_dir), files)
    else:
        lines += [
            "A GPT-2 (transformers `GPT2LMHeadModel`) trained from scratch on the synthetic caption -> command "
            "dataset (`privswarm dataset generate`). It reads one UAV's caption and writes one command of the swarm "
            "command language (`docs/commands.md`). The parties serve it under 3-party replicated secret sharing.",
            "",
            "## Model",
            "",
            f"- {config['n_layer']} layers, {config['n_embd']} wide, {config['n_head']} heads, "
            f"{config['n_positions']} positions, vocabulary {config['vocab_size']} (byte-level BPE, one token per "
            f"digit), tied LM head; {n_params / 1e6:.2f} M parameters; {_size_mb(model_dir):.1f} MB on disk with the "
            "tokenizer.",
            f"- Trained MPC-aware: {cfg['mpc_aware']}. With MPC-aware training, the training forward used the "
            "engine's GELU (`accurate`) and its softmax exp (`parties/mpc_aware.py`). Load it with "
            "`command_model.generate.load_model(dir, 'mpc')` to get what the parties compute.",
            "- Prompt format: `<caption><|command|>`; the model writes the command and `<|endoftext|>`.",
            f"- Files: {', '.join(f'`{f}`' for f in files)}. `training.json` is the training run's record "
            "(configuration, loss history, machine).",
        ]
    lines += [
        "",
        "## Intended use",
        "",
        "- The command source of the PrivLLMSwarm swarm: `privswarm model share` (or `privswarm deploy init`) splits "
        "it into one weight-share file per party, and the parties generate each UAV's command under secret sharing "
        "from the caption its node writes. `privswarm eval` and the node's plaintext command source run it in "
        "plaintext.",
        "- Inputs: captions like the synthetic dataset's, in its four training style families. It is a "
        "research and demonstration model; a command it writes is flown only after "
        "`uav_node.language.commands.parse` and the onboard safety guard have accepted it.",
        "",
        "## Evaluation",
        "",
        evaluate.table(results),
        "",
    ]
    full = results.get("model (mpc) / test")
    if full is not None:
        def verdict(value: float, target: float) -> str:
            return "met" if value >= target else "missed"

        em, pr, cos = full["exact_match"], full["parse_rate"], full["cosine"]["mean"]
        lines.append(f"- Targets on the test split (n = {full['n']}): exact match >= 95 %: {100 * em:.2f} % "
                     f"({verdict(em, 0.95)}); parse rate >= 99.5 %: {100 * pr:.2f} % ({verdict(pr, 0.995)}); "
                     f"cosine >= 0.98: {cos:.4f} ({verdict(cos, 0.98)}).")
    agreement = {k: v["agreement_with_secure"] for k, v in results.items() if "agreement_with_secure" in v}
    for k, v in agreement.items():
        lines.append(f"- {k}: the secure output is identical to the MPC-aware plaintext output for {100 * v:.1f} % "
                     f"of the {results[k]['n']} captions.")
    if not agreement:
        lines.append("- This model was not evaluated under secret sharing (`privswarm eval --functions secure`): "
                     "no secure-vs-plaintext figure is claimed for it.")
    lines += [
        "",
        "Here `test` is the dataset's test split, which uses the training caption styles. `heldout` is a caption "
        "family that no training sample uses: an upper-case telegraphic log. The untuned baseline has the same "
        "shape and tokenizer with random weights. The expert text is the label itself, which gives the upper bound "
        "of every metric. Cosine and BERTScore-style F1 use all-MiniLM-L6-v2 (`command_model/text_metrics.py`).",
    ]
    if full is not None and "exact_match_by_rule" in full:
        lines += ["", "Exact match on the test split by the expert rule that decides each caption "
                  "(`uav_node/language/expert.py`):", "", evaluate.rule_table(full["exact_match_by_rule"])]
    if eval_commands:
        lines += ["", "### Reproducing the evaluation", ""]
        lines += [f"- `{cmd}`" for cmd in eval_commands]
    stages = _stage_names(history_dir)
    earlier = (f" It continued {len(stages)} recorded earlier stages (stage {stages[0]} to stage {stages[-1]}: "
               "warm-started fine-tuning runs and weight averages)." if stages else "")
    pointer = (f" Every stage's command, training mix and measured figures: `{_shown(history_dir)}/README.md` "
               "in the repository." if history_dir is not None else "")
    lines += [
        "",
        "## Training",
        "",
        f"Supervised fine-tuning (`privswarm train {'lean' if 'best_val_exact' in training else 'sft'}`) on "
        f"synthetic captions only. The last run: "
        f"{_run_summary(training, train_command)}{_averaged_sentence(model_dir)}{earlier}{pointer}",
        "",
        "## Limitations",
        "",
    ]
    heldout = results.get("model (mpc) / heldout")
    if heldout is not None:
        test = f", against {100 * full['exact_match']:.2f} % on the test split" if full is not None else ""
        lines.append(f"- Phrasing far from the training styles: on the held-out caption family the exact match is "
                     f"only {100 * heldout['exact_match']:.2f} % (n = {heldout['n']}; the right command type "
                     f"{100 * heldout['field_accuracy']['type']:.2f} %){test}. Do not rely on it for captions "
                     "the synthetic dataset does not produce.")
    lines.append("- The model was trained on synthetic captions only, in four caption style families.")
    secure = [v for k, v in results.items() if k.startswith("model (secure)")]
    if secure:
        lines.append(f"- The secure evaluation covers {sum(v['n'] for v in secure)} test captions: secret-shared "
                     "generation is slow on CPU.")
    lines.append("- A command is flown only after `uav_node.language.commands.parse` and the onboard safety guard "
                 "have accepted it.")
    card = model_dir / "README.md"
    card.write_text("\n".join(lines) + "\n")
    if history_dir is not None:
        write_history(Path(history_dir), model_dir, train_command, previous_jsons or [])
    return card


def _lean_model_lines(config: dict, n_params: int, size_mb: float, files: list[str]) -> list[str]:
    return [
        "An MPC-lean command model (`parties/lean_model.py`): a GPT-2-family decoder converted from the GPT-2 command "
        "model it replaced and fine-tuned on the synthetic caption -> command dataset (`privswarm dataset "
        "generate`). It reads one UAV's caption and writes one command of the swarm command language "
        "(`docs/commands.md`) in the command encoding (`uav_node/language/codec.py`), all of it in one pass. The "
        "parties serve it under 3-party replicated secret sharing (`command.generate`, `parties/lean.py`).",
        "",
        "## Model",
        "",
        f"- {config['n_layer']} blocks, {config['n_embd']} wide, {config['n_head']} heads, MLP {config['n_inner']}, "
        f"{config['n_positions']} positions; no LayerNorm (a scale folded into the next linear map), attention "
        "weights ReLU(q k^T / sqrt(d)) divided by the public number of visible keys, ReLU MLP; "
        f"{n_params / 1e6:.2f} M parameters; {size_mb:.1f} MB on disk with the tokenizer.",
        *_copy_lines(config),
        f"- Output: {config['n_slots']} slots after the prompt, each the argmax over the command encoding's "
        f"{config['n_out']} tokens; the UAV cuts them at the end token and renders the sentence "
        "(`uav_node.language.codec.decode_text`). Every request runs the same pass: the parties learn nothing "
        "about the command, its kind or its length.",
        f"- Prompt ({config['prompt']}): `<caption><|command|>` in the byte-level BPE (vocabulary 2048), with "
        "the caption's numbers written as the command encoding's two value tokens (`command_model/prompt_numbers.py`)"
        f"; prompt vocabulary {config['vocab_size']}.",
        "- Its float forward is what the parties compute, up to fixed-point rounding (ReLU and the quantised 1/L are "
        "computed exactly): `command_model.generate.load_model(dir)` loads it.",
        f"- Files: {', '.join(f'`{f}`' for f in files)}. `training.json` is the training run's record "
        "(configuration, validation history, machine).",
    ]


def _copy_lines(config: dict) -> list[str]:
    maps = config.get("copy_maps") or []
    if not maps:
        return []
    return [f"- {len(maps)} copy heads ({config['copy_dim']} wide): each slot also scores every prompt position, "
            "ReLU(q k^T), and adds the scores to the logits of the position's token through a public map (a number "
            "or zone token to itself, or a high digit pair to the next one), so a slot points at the caption's "
            "number rather than writing it."]


def write_history(history_dir: Path, model_dir: Path, train_command: str, previous_jsons: list[Path]) -> Path:
    """history_dir/README.md: its hand-written preface, then the data note, the stages and the eval records."""
    history_dir.mkdir(parents=True, exist_ok=True)
    path = history_dir / "README.md"
    old = path.read_text() if path.exists() else ""
    preface = old.split(HISTORY_MARKER)[0].rstrip() if HISTORY_MARKER in old else _DEFAULT_PREFACE.rstrip()
    training = json.loads((model_dir / "training.json").read_text())
    last = training["history"][-1]
    lines = [preface, "", HISTORY_MARKER, ""]
    data_note = history_dir / "dataset.json"
    if data_note.exists():
        lines += ["## Data", "", json.loads(data_note.read_text())["note"], ""]
    lines += ["## Stages", "", *_earlier_stages(history_dir),
              f"- The shipped weights (`{_shown(model_dir)}/training.json`): {_run_summary(training, train_command)} "
              f"Last validation loss {last['val_loss']:.4f} at step {last['step']}.", ""]
    records = sorted(history_dir.glob("*eval*.json"), key=_natural)
    if records:
        lines += ["## Evaluation records", ""]
        for rec in records:
            report = json.loads(rec.read_text())
            rows = "; ".join(f"{k}: {100 * v['exact_match']:.2f} % exact match (n = {v['n']})"
                             for k, v in report["results"].items())
            lines.append(f"- `{rec.name}` (`{report['model']}`, functions {report['functions']}): {rows}.")
        lines.append("")
    if previous_jsons:
        lines += ["The model the shipped one replaced, evaluated the same way on the same splits:", "",
                  evaluate.table({f"previous {k}": v for k, v in _results(previous_jsons).items()}), ""]
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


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
