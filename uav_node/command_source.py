"""Where a UAV's command comes from: the parties (secure), a local model (plaintext) or the rule-based expert.

`CommandSource.command(caption, state)` returns a `SourceResult`: the command text (not yet parsed;
the node parses it and a parse error is a refusal), token counts and a per-stage timing
breakdown in milliseconds.

- `SecureSource`: the deployment's command.  The caption is tokenized with the model's tokenizer
  (the UAV holds only the tokenizer files of the model directory, never the weights: the parties
  serve the model from their weight shares), the prompt ``caption + <|command|>`` is secret-shared
  at the source as a one-hot and sent to the three party daemons (`uav_node.links.mpc_client.generate`,
  Zenoh with mutual TLS), and only this UAV reconstructs the generated token ids, which it
  detokenizes.  Prompt truncation and the number of new tokens follow
  `command_model.generate.generate_commands` exactly, so the result is the MPC-aware plaintext
  model's output for the same caption.  A lean command model (the shipped one) writes its fixed
  number of command-encoding tokens in one pass (`command.generate`), which the UAV renders with
  `uav_node.language.codec`; a GPT-2 runs all its decode steps.  Either way the parties learn the
  prompt length and nothing about the command; see docs/security.md.
- `PlaintextSource`: the same model run locally with the MPC-aware functions (development,
  baseline, and the reference the secure path must agree with).
- `ExpertSource`: `uav_node.language.expert` on the captioner's MissionState (development, and the ground
  truth in metrics: the node records the expert's command beside any source's).

Timings (`SourceResult.timings_ms`): ``tokenize``; ``share_wait`` (secure: the whole
`MpcClient.call`, i.e. sharing the one-hot at the source, sending each party its part, the
parties' computation and the three result messages; the output reconstruction, three additions
on at most 39 int64 ids, happens inside the call too); ``generate`` (plaintext: the local
forward passes); ``reconstruct_detokenize`` (truncation at end-of-text and detokenization);
``decide`` (expert).

`LinkMonitor`: the link quality to the parties that the captions state, as the share of the last LINK_WINDOW
source calls that returned a command.
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from uav_node.language.mission_state import MissionState

MAX_COMMAND_TOKENS = 39  # command_model.generate.MAX_COMMAND_TOKENS (not imported: no torch for the expert)
COMMAND_TOKEN = "<|command|>"  # command_model.tokenizer.COMMAND_TOKEN
EOS_TOKEN = "<|endoftext|>"  # command_model.tokenizer.EOS_TOKEN
LEAN_MODEL_TYPE = "privswarm-lean"  # parties.lean_model.MODEL_TYPE (config.json of a lean command model)
NO_END_MARK = " <no end token>"
"""Appended to a GPT-2's output that did not end within its steps: every command of the language ends within them
(command_model.generate.MAX_COMMAND_TOKENS), so such an output is a cut-off text, which must not parse as a shorter
command; with the mark the node's parser refuses it and the log names why."""
LINK_WINDOW = 10  # link quality = share of the last LINK_WINDOW source calls that returned


class SourceError(RuntimeError):
    """The source produced no command (parties unreachable, refused the request, timed out)."""


@dataclass
class SourceResult:
    text: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    prompt_tokens: int | None = None
    generated_tokens: int | None = None  # including the end-of-text token when one was produced
    truncated_prompt: bool = False
    upload_bytes: list[int] | None = None  # secure: request bytes sent to each party
    result_bytes: list[int] | None = None  # secure: result bytes received from each party
    request_id: str | None = None  # secure: the request's public id (joins the parties' batch_done log lines)


@runtime_checkable
class CommandSource(Protocol):
    name: str

    def command(self, caption: str, state: MissionState) -> SourceResult:
        ...

    def close(self) -> None:
        ...


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1e3, 3)


class _TokenizerMixin:
    """Prompt layout shared by the secure and plaintext sources (command_model.generate.generate_commands)."""

    tokenizer: Any
    n_positions: int

    lean_config: Any = None
    """A lean command model's config (parties.lean_model.LeanConfig: its prompt format), None for a GPT-2."""

    def _prompt(self, caption: str) -> tuple[list[int], bool]:
        if self.lean_config is not None:  # command_model.lean.prompt_ids
            import dataclasses

            from command_model import lean

            (ids,) = lean.prompt_ids(dataclasses.replace(self.lean_config, n_slots=0), self.tokenizer, [caption])
            limit = self.n_positions - self.lean_config.n_slots
            return ids[-limit:], len(ids) > limit
        ids = self.tokenizer(caption + COMMAND_TOKEN, add_special_tokens=False)["input_ids"]
        limit = self.n_positions
        if len(ids) >= limit:
            return ids[-limit + 1:], True
        return ids, False

    def _max_new(self, prompt_len: int) -> int:
        return min(MAX_COMMAND_TOKENS, self.n_positions - prompt_len)


def _model_shape(model_dir: Path, tokenizer, n_positions: int | None, vocab_size: int | None) -> tuple[int, int]:
    """(vocab size, positions): given, else from the directory's config.json (architecture only, no weights)."""
    cfg_path = Path(model_dir) / "config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    vocab = vocab_size or cfg.get("vocab_size") or len(tokenizer)
    positions = n_positions or cfg.get("n_positions")
    if positions is None:
        raise ValueError(f"{model_dir} has no config.json: give the model's n_positions")
    return int(vocab), int(positions)


def _lean_config(model_dir: Path):
    """A lean command model directory's config (config.json, no weights), or None for a GPT-2."""
    cfg_path = Path(model_dir) / "config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    if cfg.get("model_type") != LEAN_MODEL_TYPE:
        return None
    from command_model import lean

    return lean.LeanConfig.load(Path(model_dir))


def codec_text(tokens: list[int]) -> str:
    """The canonical sentence of a lean model's tokens; tokens that form no command give a text the node's parser
    refuses (so the command is never flown) and that names them for the log."""
    from uav_node.language import codec
    from uav_node.language.commands import CommandParseError

    try:
        return codec.decode_text(tokens)
    except CommandParseError as exc:
        return f"<no command: {exc}>"


class SecureSource(_TokenizerMixin):
    """Commands generated by the three parties on secret shares (see the module docstring)."""

    name = "secure"

    def __init__(self, client, model_dir: Path, *, n_positions: int | None = None, vocab_size: int | None = None,
                 timeout_s: float = 600.0) -> None:
        from command_model.tokenizer import load_tokenizer

        self.client = client  # a uav_node.links.mpc_client.MpcClient
        self.tokenizer = load_tokenizer(Path(model_dir))
        self.vocab_size, self.n_positions = _model_shape(Path(model_dir), self.tokenizer, n_positions, vocab_size)
        self.lean_config = _lean_config(Path(model_dir))
        self.eos_id = self.tokenizer.convert_tokens_to_ids(EOS_TOKEN)
        self.timeout_s = timeout_s

    def command(self, caption: str, state: MissionState | None = None) -> SourceResult:
        from protocol.mpc.errors import ProtocolError
        from uav_node.links.mpc_client import generate, generate_command

        t0 = time.perf_counter()
        ids, truncated = self._prompt(caption)
        timings = {"tokenize": _ms(t0)}
        t1 = time.perf_counter()
        try:
            if self.lean_config is not None:
                out = generate_command(self.client, ids, self.vocab_size, timeout_s=self.timeout_s)
            else:  # a GPT-2 runs all its steps: no end-token stop, which would tell the parties the length
                out = generate(self.client, ids, self.vocab_size, self._max_new(len(ids)), timeout_s=self.timeout_s)
        except (ProtocolError, ValueError, TimeoutError) as exc:
            raise SourceError(f"secure generation failed: {exc}") from exc
        timings["share_wait"] = _ms(t1)
        t2 = time.perf_counter()
        if self.lean_config is not None:
            text, generated = codec_text(out), len(out)
        else:  # the command's own length (with its end token), which only this UAV learns
            body = out[: out.index(self.eos_id)] if self.eos_id in out else out
            text, generated = self.tokenizer.decode(body, skip_special_tokens=False), len(body) + (body != out)
            if self.eos_id not in out:
                text += NO_END_MARK
        timings["reconstruct_detokenize"] = _ms(t2)
        last = self.client.last
        return SourceResult(text, timings, len(ids), generated, truncated, list(last.upload_bytes),
                            list(last.result_bytes), last.request_id)

    def missing_parties(self) -> set[str]:
        """The parties this UAV's presence tracker does not see now: the node's failsafe timer holds, then
        returns home, while a call waits on a party that is gone (uav_node.failsafe)."""
        return self.client.missing_parties()

    def close(self) -> None:
        self.client.close()


class PlaintextSource(_TokenizerMixin):
    """The command model run locally with the MPC-aware functions (what the parties compute)."""

    name = "plaintext"

    def __init__(self, model_dir: Path, functions: str = "mpc") -> None:
        from command_model.generate import load_model

        self.model, self.tokenizer = load_model(Path(model_dir), functions)
        self.lean_config = _lean_config(Path(model_dir))
        lean = self.lean_config is not None
        self.n_positions = int(self.model.cfg.n_positions if lean else self.model.config.n_positions)
        self.eos_id = self.tokenizer.convert_tokens_to_ids(EOS_TOKEN)

    def command(self, caption: str, state: MissionState | None = None) -> SourceResult:
        from command_model.generate import greedy, lean_tokens

        t0 = time.perf_counter()
        ids, truncated = self._prompt(caption)
        timings = {"tokenize": _ms(t0)}
        t1 = time.perf_counter()
        if self.lean_config is not None:
            (out,) = lean_tokens(self.model, [ids])
            timings["generate"] = _ms(t1)
            t2 = time.perf_counter()
            text = codec_text(out)
            timings["reconstruct_detokenize"] = _ms(t2)
            return SourceResult(text, timings, len(ids), len(out), truncated)
        (out,) = greedy(self.model, [ids], self.eos_id, max_new=MAX_COMMAND_TOKENS, batch_size=1)
        timings["generate"] = _ms(t1)
        t2 = time.perf_counter()
        text = self.tokenizer.decode(out, skip_special_tokens=False)
        timings["reconstruct_detokenize"] = _ms(t2)
        # greedy() drops the end-of-text token; count it when the command stopped before the step limit
        ended = len(out) < self._max_new(len(ids))
        generated = len(out) + (1 if ended else 0)
        if not ended:
            text += NO_END_MARK
        return SourceResult(text, timings, len(ids), generated, truncated)

    def close(self) -> None:
        pass


class ExpertSource:
    """The rule-based expert (uav_node.language.expert) on the captioner's MissionState; the caption is not read."""

    name = "expert"

    def command(self, caption: str, state: MissionState) -> SourceResult:
        from uav_node.language.commands import render
        from uav_node.language.expert import expert_command

        t0 = time.perf_counter()
        text = render(expert_command(state))
        return SourceResult(text, {"decide": _ms(t0)})

    def close(self) -> None:
        pass


class LinkMonitor:
    """Link quality to the parties as the captions state it: share of recent source calls that returned."""

    def __init__(self, window: int = LINK_WINDOW) -> None:
        self.outcomes: deque[bool] = deque(maxlen=window)

    def record(self, ok: bool) -> None:
        self.outcomes.append(ok)

    @property
    def pct(self) -> float:
        return 100.0 if not self.outcomes else round(100.0 * sum(self.outcomes) / len(self.outcomes), 1)
