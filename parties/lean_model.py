"""The MPC-lean command model in float: a GPT-2-family decoder that writes a command's tokens in one pass.

Why this shape. Under 3-party sharing a round costs about a millisecond and every nonlinear op costs rounds, so the
model keeps only ops with a cheap secure protocol and runs one forward pass per request:

- **No LayerNorm.** Each norm is a learned scalar during training, folded into the next linear map at export
  (0 rounds; LayerNorm costs 24-26 rounds with its rsqrt).
- **ReLU attention over a public length** (Wortsman et al., arXiv 2309.08586): weights = ReLU(q k^T / sqrt(d_h)) / L,
  L the number of keys the query sees, which is public (the prompt length is). No max, exp or reciprocal (57 rounds
  for softmax); ReLU is 10 and the division by L is folded into the scores' truncation as an integer multiplier
  ``round(2^ATTN_SCALE_BITS / L)``, the same quantised factor in training (`length_scale`).
- **ReLU MLP** (10 rounds, like GELU's, and no polynomial).
- **One pass, T slots.** The prompt is followed by ``n_slots`` public slot positions (the command encoding's longest
  command, uav_node.language.codec); slot k's output is the command's k-th token. Every request runs the same pass, so
  nothing about the command changes what the parties compute or send, and there are no sequential decode steps.
- **An LM head over the codec's 173 tokens only**, so the secure argmax is one all-pairs comparison layer.
- **Copy heads** (a pointer-generator, See et al., arXiv 1704.04368, with ReLU in place of softmax): most of a
  command's numbers are the caption's own, written in the prompt as the same tokens (command_model.prompt_numbers).
  Each copy head scores every prompt position from each slot, ReLU(q k^T), and adds to the slot's logits the
  scores times a public map of the position's token (``copy_maps``: prompt id -> output id, e.g. a number token to
  itself, or a high digit pair to the next one for a climb's height + 10 m). The map is public, so the values cost
  nothing; the scores cost one product and a ReLU, and the sum one more product (about 13 rounds in all). A slot
  then only has to point at the right number, which a one-pass model learns far more easily than to write it.

The float forward here is what the parties compute, up to fixed-point rounding: `parties.lean` evaluates exactly these
functions on shares. It lives beside the secure model (as `parties.mpc_aware` does for GPT-2) because parties import
only protocol; `command_model.lean` trains it and ties it to the command encoding.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from parties.mpc_aware import gelu_accurate, softmax_secure

MODEL_TYPE = "privswarm-lean"
PROMPT_BPE = "bpe"
PROMPT_NUMBERS = "bpe+numbers"
PROMPT_NUMBER_ROLES = "bpe+number-roles"
PROMPTS = (PROMPT_BPE, PROMPT_NUMBERS, PROMPT_NUMBER_ROLES)
ATTENTIONS = ("relu", "softmax")
MLPS = ("relu", "gelu")
"""config.json's model_type for this family (a Hugging Face GPT-2 directory says "gpt2")."""
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
ATTN_SCALE_BITS = 12
"""1/L is applied as the integer round(2^12 / L) then a shift: relative error below L / 2^13 (1.4 % at L = 117, the
longest prompt plus slots is far less: < 0.1 % for L <= 8 and 0.5 % at L = 40), and the secure product stays in range:
|q k^T| < 2^10 at 2F = 36 fractional bits times 2^12 is below 2^58 < 2^62 (protocol.mpc.ring.TRUNC_SAFE_BITS)."""


DEFAULT_COPY_DIM = 32


@dataclass(frozen=True)
class LeanConfig:
    vocab_size: int  # the prompt tokenizer's vocabulary
    n_positions: int
    n_layer: int = 4
    n_embd: int = 256
    n_head: int = 4
    n_inner: int = 1024
    n_slots: int = 10  # the command encoding's longest command (uav_node.language.codec.MAX_COMMAND_TOKENS)
    n_out: int = 173  # its vocabulary (codec.VOCAB_SIZE); command_model.lean checks both against the codec
    attention: str = "relu"
    """"relu": ReLU(q k^T / sqrt(d)) / L (12 rounds); "softmax": the engine's softmax (parties.mpc_aware: max, its
    exp, a reciprocal; about 57 rounds), for a model that keeps the GPT-2's attention."""
    mlp: str = "relu"
    """"relu" (10 rounds) or "gelu": the engine's `accurate` GELU (10 rounds, more bytes)."""
    prompt: str = PROMPT_BPE
    """How a caption becomes prompt ids (command_model.lean.prompt_ids): PROMPT_BPE, the BPE tokenizer alone, or
    PROMPT_NUMBERS, its numbers as command-encoding tokens (command_model.prompt_numbers), or PROMPT_NUMBER_ROLES,
    the same with a number's low part as ids of their own (a digit pair means tens as a high part, tenths as a low
    one: "01 30" is 13.0, "30 01" 300.1; one id for both roles left the trunk to tell them apart from their
    neighbours, and its threshold rules, such as battery < 15 %, were the ones it got wrong). The parties do not read
    it: to them the prompt is a one-hot over vocab_size."""
    copy_maps: tuple[tuple[tuple[int, int], ...], ...] = ()
    """One public map per copy head, as (prompt id, output id) pairs; () for a model without copy heads."""
    copy_dim: int = 32  # DEFAULT_COPY_DIM
    """Each copy head's query and key width."""
    model_type: str = MODEL_TYPE

    def __post_init__(self) -> None:
        if self.attention not in ATTENTIONS or self.mlp not in MLPS or self.prompt not in PROMPTS:
            raise ValueError(f"attention {self.attention!r}, mlp {self.mlp!r} or prompt {self.prompt!r} is not one of "
                             f"{ATTENTIONS}, {MLPS}, {PROMPTS}")
        maps = tuple(tuple((int(a), int(b)) for a, b in m) for m in self.copy_maps)
        object.__setattr__(self, "copy_maps", maps)
        for m in maps:
            if any(not (0 <= a < self.vocab_size and 0 <= b < self.n_out) for a, b in m) or \
                    len({a for a, _ in m}) != len(m):
                raise ValueError("a copy map must send distinct prompt ids to output ids within the vocabularies")
        if not maps:  # without copy heads their width means nothing: one config, one form
            object.__setattr__(self, "copy_dim", DEFAULT_COPY_DIM)
        if maps and self.copy_dim < 1:
            raise ValueError(f"copy_dim {self.copy_dim} must be positive")

    @property
    def n_copy(self) -> int:
        return len(self.copy_maps)

    @property
    def head_dim(self) -> int:
        return self.n_embd // self.n_head

    def save(self, directory: Path) -> None:
        raw = asdict(self)
        maps = raw.pop("copy_maps")
        text = json.dumps(raw, indent=2)
        # the maps one line each: a pair per line would make the file thousands of lines long
        rows = ",\n    ".join(json.dumps([list(p) for p in m], separators=(",", ":")) for m in maps)
        text = text[:-2] + ',\n  "copy_maps": [' + (f"\n    {rows}\n  " if maps else "") + "]\n}"
        (directory / CONFIG_FILE).write_text(text + "\n")

    @classmethod
    def load(cls, directory: Path) -> LeanConfig:
        raw = json.loads((Path(directory) / CONFIG_FILE).read_text())
        if raw.get("model_type") != MODEL_TYPE:
            raise ValueError(f"{directory}: model_type {raw.get('model_type')!r} is not {MODEL_TYPE!r}")
        return cls(**raw)


def is_lean_dir(directory: Path) -> bool:
    path = Path(directory) / CONFIG_FILE
    try:
        return json.loads(path.read_text()).get("model_type") == MODEL_TYPE
    except (OSError, ValueError, AttributeError):
        return False


def length_scale(lengths: torch.Tensor) -> torch.Tensor:
    """The quantised 1/L the parties apply: round(2^K / L) / 2^K (K = ATTN_SCALE_BITS)."""
    return torch.round(2.0**ATTN_SCALE_BITS / lengths.to(torch.float64)) / 2.0**ATTN_SCALE_BITS


def copy_table(cfg: LeanConfig) -> torch.Tensor:
    """The copy maps as 0/1 matrices (n_copy, vocab_size, n_out): a prompt one-hot times one is the head's values."""
    table = torch.zeros(cfg.n_copy, cfg.vocab_size, cfg.n_out)
    for h, pairs in enumerate(cfg.copy_maps):
        for a, b in pairs:
            table[h, a, b] = 1.0
    return table


def prompt_mask(lengths: list[int], total: int) -> torch.Tensor:
    """(B, total) True at the real (not padding) prompt positions of left-padded prompts: what a copy head reads."""
    pad = torch.tensor([total - n for n in lengths])[:, None]
    return torch.arange(total)[None, :] >= pad


def layout(lengths: list[int], total: int, n_slots: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For left-padded prompts of `lengths` in a width of `total`, followed by n_slots slots: the public positions
    (B, S), the attend mask (B, S, S) and each query's 1/L factor (B, S), S = total + n_slots. Public data only."""
    width = total + n_slots
    t = torch.arange(width)
    pad = torch.tensor([total - n for n in lengths])[:, None]
    positions = (t[None, :] - pad).clamp(min=0)
    real = t[None, :] >= pad
    causal = torch.tril(torch.ones(width, width, dtype=torch.bool))
    mask = causal[None] & real[:, None, :] & real[:, :, None]
    # A padded query attends to itself only, so a softmax over its row is defined (its output is never used).
    mask = mask | (torch.eye(width, dtype=torch.bool)[None] & ~real[:, :, None])
    visible = mask.sum(-1)
    return positions, mask, length_scale(visible)


class LeanBlock(nn.Module):
    def __init__(self, cfg: LeanConfig) -> None:
        super().__init__()
        d = cfg.n_embd
        self.cfg = cfg
        self.scale_1 = nn.Parameter(torch.ones(()))
        self.scale_2 = nn.Parameter(torch.ones(()))
        self.c_attn = nn.Linear(d, 3 * d)
        self.c_proj = nn.Linear(d, d)
        self.c_fc = nn.Linear(d, cfg.n_inner)
        self.c_out = nn.Linear(cfg.n_inner, d)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, inv_len: torch.Tensor,
                queries: int | None = None) -> torch.Tensor:
        return self.mlp(self.attend(x, mask, inv_len, queries))

    def attend(self, x: torch.Tensor, mask: torch.Tensor, inv_len: torch.Tensor,
               queries: int | None = None) -> torch.Tensor:
        """x + attention(scale_1 x); with `queries`, only for the last that many positions (the last block needs
        only the slots' outputs: the others' keys and values are still used)."""
        b, s, d = x.shape
        h, hd = self.cfg.n_head, self.cfg.head_dim
        q, k, v = self.c_attn(self.scale_1 * x).split(d, dim=-1)
        if queries is not None:
            x, q, mask, inv_len = x[:, -queries:], q[:, -queries:], mask[:, -queries:], inv_len[:, -queries:]
        q = q.reshape(b, -1, h, hd).transpose(1, 2)
        k, v = (z.view(b, s, h, hd).transpose(1, 2) for z in (k, v))
        if self.cfg.attention == "softmax":
            weights = softmax_secure((q @ k.transpose(-1, -2)) * (hd**-0.5), mask[:, None])
        else:
            scores = (q @ k.transpose(-1, -2)) * (hd**-0.5) * inv_len[:, None, :, None].to(x.dtype)
            weights = torch.relu(scores) * mask[:, None].to(x.dtype)
        ctx = (weights @ v).transpose(1, 2).reshape(b, -1, d)
        return x + self.c_proj(ctx)

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        """x + MLP(scale_2 x)."""
        hidden = self.c_fc(self.scale_2 * x)
        if self.cfg.mlp == "gelu":
            return x + self.c_out(gelu_accurate(hidden))
        return x + self.c_out(torch.relu(hidden))


class LeanCommandModel(nn.Module):
    def __init__(self, cfg: LeanConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.wte = nn.Embedding(cfg.vocab_size, cfg.n_embd)
        self.wpe = nn.Embedding(cfg.n_positions, cfg.n_embd)
        self.slots = nn.Parameter(torch.randn(cfg.n_slots, cfg.n_embd) * 0.02)
        self.blocks = nn.ModuleList(LeanBlock(cfg) for _ in range(cfg.n_layer))
        self.scale_f = nn.Parameter(torch.ones(()))
        self.head = nn.Linear(cfg.n_embd, cfg.n_out)
        if cfg.n_copy:
            width = cfg.n_copy * cfg.copy_dim
            self.copy_q = nn.Linear(cfg.n_embd, width)
            self.copy_k = nn.Linear(cfg.n_embd, width)
            # q starts at zero so that a new head adds nothing until trained (k's spread gives q its gradient)
            nn.init.zeros_(self.copy_q.weight)
            nn.init.normal_(self.copy_k.weight, std=0.02)
            nn.init.zeros_(self.copy_q.bias)
            nn.init.zeros_(self.copy_k.bias)
            self.register_buffer("copy_values", copy_table(cfg), persistent=False)

    def embed(self, ids: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """ids (B, P) left-padded prompt tokens; positions (B, P + n_slots)."""
        b = ids.shape[0]
        tok = torch.cat([self.wte(ids), self.slots[None].expand(b, -1, -1)], dim=1)
        return tok + self.wpe(positions)

    def forward(self, ids: torch.Tensor, lengths: list[int], upto: int | None = None) -> torch.Tensor:
        """Logits (B, n_slots, n_out) of left-padded prompts; `upto` blocks only (None: all), for calibration."""
        positions, mask, inv_len = layout(lengths, ids.shape[1], self.cfg.n_slots)
        x = self.embed(ids, positions)
        if upto is not None:
            for block in self.blocks[:upto]:
                x = block(x, mask, inv_len)
            return x
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            if i == last:
                keys_in = block.scale_1 * x[:, :ids.shape[1]]  # what the last block's attention reads
            x = block(x, mask, inv_len, self.cfg.n_slots if i == last else None)
        out = self.scale_f * x
        logits = self.head(out)
        if self.cfg.n_copy:
            logits = logits + self.copy_logits(out, keys_in, ids, prompt_mask(lengths, ids.shape[1]))
        return logits

    def copy_logits(self, slots: torch.Tensor, keys_in: torch.Tensor, ids: torch.Tensor,
                    real: torch.Tensor) -> torch.Tensor:
        """(B, n_slots, n_out): per head, ReLU(q k^T) over the real prompt positions times their mapped tokens."""
        b, n_s, _ = slots.shape
        h, dc = self.cfg.n_copy, self.cfg.copy_dim
        q = self.copy_q(slots).view(b, n_s, h, dc).transpose(1, 2)  # (B, H, S, dc)
        k = self.copy_k(keys_in).view(b, -1, h, dc).transpose(1, 2)  # (B, H, P, dc)
        weights = torch.relu(q @ k.transpose(-1, -2)) * real[:, None, None, :].to(q.dtype)
        values = self.copy_values[:, ids].transpose(0, 1)  # (B, H, P, n_out)
        return (weights @ values).sum(1)

    @torch.no_grad()
    def predict(self, ids: torch.Tensor, lengths: list[int]) -> torch.Tensor:
        return self.forward(ids, lengths).argmax(-1)

    # -- the exported form: scalars folded in, Conv1D (in, out) layout as the secure runtime reads it -------------
    def export_state(self) -> dict[str, torch.Tensor]:
        """Weights as the parties hold them: each scale folded into the next linear map, 1/sqrt(d_h) into the query
        columns, matrices as (in, out)."""
        d, hd = self.cfg.n_embd, self.cfg.head_dim
        out: dict[str, torch.Tensor] = {
            "wte": self.wte.weight.detach(), "wpe": self.wpe.weight.detach(), "slots": self.slots.detach(),
        }
        for i, blk in enumerate(self.blocks):
            p = f"h.{i}."
            w_attn = blk.c_attn.weight.detach().t() * blk.scale_1.detach()  # (d, 3d)
            b_attn = blk.c_attn.bias.detach().clone()
            w_attn = w_attn.clone()
            w_attn[:, :d] *= hd**-0.5
            b_attn[:d] *= hd**-0.5
            out[p + "attn.weight"], out[p + "attn.bias"] = w_attn, b_attn
            out[p + "proj.weight"], out[p + "proj.bias"] = blk.c_proj.weight.detach().t(), blk.c_proj.bias.detach()
            out[p + "fc.weight"] = blk.c_fc.weight.detach().t() * blk.scale_2.detach()
            out[p + "fc.bias"] = blk.c_fc.bias.detach()
            out[p + "out.weight"], out[p + "out.bias"] = blk.c_out.weight.detach().t(), blk.c_out.bias.detach()
        out["head.weight"] = self.head.weight.detach().t() * self.scale_f.detach()  # (d, n_out)
        out["head.bias"] = self.head.bias.detach()
        if self.cfg.n_copy:
            out["copy.q.weight"] = self.copy_q.weight.detach().t() * self.scale_f.detach()
            out["copy.q.bias"] = self.copy_q.bias.detach()
            out["copy.k.weight"] = self.copy_k.weight.detach().t() * self.blocks[-1].scale_1.detach()
            out["copy.k.bias"] = self.copy_k.bias.detach()
        return {k: v.contiguous().to(torch.float32) for k, v in out.items()}

    def load_exported(self, state: dict[str, torch.Tensor]) -> None:
        """The inverse of export_state (scales become 1)."""
        d, hd = self.cfg.n_embd, self.cfg.head_dim
        with torch.no_grad():
            self.wte.weight.copy_(state["wte"])
            self.wpe.weight.copy_(state["wpe"])
            self.slots.copy_(state["slots"])
            for i, blk in enumerate(self.blocks):
                p = f"h.{i}."
                w, b = state[p + "attn.weight"].clone(), state[p + "attn.bias"].clone()
                w[:, :d] /= hd**-0.5
                b[:d] /= hd**-0.5
                blk.c_attn.weight.copy_(w.t())
                blk.c_attn.bias.copy_(b)
                blk.c_proj.weight.copy_(state[p + "proj.weight"].t())
                blk.c_proj.bias.copy_(state[p + "proj.bias"])
                blk.c_fc.weight.copy_(state[p + "fc.weight"].t())
                blk.c_fc.bias.copy_(state[p + "fc.bias"])
                blk.c_out.weight.copy_(state[p + "out.weight"].t())
                blk.c_out.bias.copy_(state[p + "out.bias"])
                blk.scale_1.fill_(1.0)
                blk.scale_2.fill_(1.0)
            self.head.weight.copy_(state["head.weight"].t())
            self.head.bias.copy_(state["head.bias"])
            self.scale_f.fill_(1.0)
            if self.cfg.n_copy:
                for name in ("q", "k"):
                    lin = getattr(self, f"copy_{name}")
                    lin.weight.copy_(state[f"copy.{name}.weight"].t())
                    lin.bias.copy_(state[f"copy.{name}.bias"])


def expected_weights(cfg: LeanConfig) -> list[tuple[str, tuple[int, ...]]]:
    """The exported weights' names and shapes, in a fixed order (the share files and the model hash use it)."""
    d, inner = cfg.n_embd, cfg.n_inner
    specs = [("wte", (cfg.vocab_size, d)), ("wpe", (cfg.n_positions, d)), ("slots", (cfg.n_slots, d))]
    for i in range(cfg.n_layer):
        p = f"h.{i}."
        specs += [(p + "attn.weight", (d, 3 * d)), (p + "attn.bias", (3 * d,)),
                  (p + "proj.weight", (d, d)), (p + "proj.bias", (d,)),
                  (p + "fc.weight", (d, inner)), (p + "fc.bias", (inner,)),
                  (p + "out.weight", (inner, d)), (p + "out.bias", (d,))]
    specs += [("head.weight", (d, cfg.n_out)), ("head.bias", (cfg.n_out,))]
    if cfg.n_copy:
        w = cfg.n_copy * cfg.copy_dim
        specs += [("copy.q.weight", (d, w)), ("copy.q.bias", (w,)), ("copy.k.weight", (d, w)), ("copy.k.bias", (w,))]
    return specs


def save(model: LeanCommandModel, directory: Path) -> None:
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    model.cfg.save(directory)
    save_file(model.export_state(), str(directory / WEIGHTS_FILE), metadata={"format": MODEL_TYPE})


def load(directory: Path) -> LeanCommandModel:
    from safetensors.torch import load_file

    cfg = LeanConfig.load(directory)
    state = load_file(str(Path(directory) / WEIGHTS_FILE))
    names = {n for n, _ in expected_weights(cfg)}
    if set(state) != names:
        raise ValueError(f"{directory}: weights {sorted(set(state) ^ names)[:5]} do not match the config")
    model = LeanCommandModel(cfg)
    model.load_exported(state)
    return model.eval()
