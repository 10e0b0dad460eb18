"""GPT-2 model import and weight shares.

The model owner runs `share_model` once, offline: it reads a Hugging Face
GPT2LMHeadModel directory (config.json + model.safetensors, no hub, no pickle),
encodes every weight as fixed point, splits it into three uniformly random
components and writes

  party-<i>.safetensors   party i's two components only ("<name>::c<i>" and
                          "<name>::c<i+1 mod 3>", int64), created with mode 0600;
  manifest.json           public metadata: format version, model hash, config,
                          fixed-point settings, weight names and shapes, and the
                          SHA-256 and size of every party file.

Components 0 and 1 are drawn from AES-CTR streams under two fresh 128-bit OS
seeds (`protocol.mpc.prg.fresh_key`), component 2 is the difference, so any one
party file (two components) is uniformly random whatever the weights are.  The
seeds live only in memory while `share_model` runs.  Each party then calls
`load_party_shares` on its own file, which checks the manifest and the file's
hash before returning the components; `party_weights` wraps them as AShare
objects for `parties.gpt2.SecureGPT2`.

The model hash is SHA-256 over the canonical config and the encoded weights, so
it names the model at a given fixed-point precision (not a particular sharing:
`sharing_id` names that).  A party cannot recompute it from its own file; the
parties compare `Manifest.parameters()` at session set-up (`Party(parameters=...)`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import secrets
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from pydantic import BaseModel, ConfigDict, ValidationError

from parties.lean_model import ATTENTIONS as LEAN_ATTENTIONS
from parties.lean_model import MLPS as LEAN_MLPS
from protocol.mpc.prg import PRG, fresh_key
from protocol.mpc.ring import FRAC_BITS, RING_BITS, RING_DTYPE, TRUNC_SAFE_BITS, encode
from protocol.mpc.shares import AShare

if TYPE_CHECKING:
    from parties.gpt2 import GPT2Shape
    from parties.lean_model import LeanConfig
    from protocol.mpc.party import Party

FORMAT = "privswarm-gpt2-shares"
FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
CONFIG_FILE = "config.json"
SAFETENSORS_FILE = "model.safetensors"
SAFETENSORS_INDEX_FILE = "model.safetensors.index.json"
PARTY_FILE_MODE = 0o600
NUM_PARTIES = 3
TIED_HEAD = "lm_head.weight"
LEAN_FAMILY = "lean"
LEAN_NO_EPSILON = 1.0
"""The lean model has no LayerNorm; its config's (unused) epsilon field holds this placeholder."""

_HASH_DOMAIN = b"privswarm/gpt2-model-hash/v1\n"
_PICKLE_CHECKPOINTS = ("pytorch_model.bin", "pytorch_model.bin.index.json", "model.pt", "tf_model.h5",
                       "flax_model.msgpack")
_BUFFER_RE = re.compile(r"^transformer\.h\.\d+\.attn\.(bias|masked_bias)$")
_FLOAT_DTYPES = {"F64", "F32", "F16", "BF16"}
_GELU_NAMES = {"gelu", "gelu_new", "gelu_pytorch_tanh", "gelu_fast", "gelu_python", "gelu_accurate"}
"""HF activation names that are GELU up to ~1e-3; the secure model computes GELU (`protocol.mpc.approx`)."""
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class WeightError(ValueError):
    """A model directory or share directory that cannot be used (with the reason)."""


# -- config and manifest ----------------------------------------------------------
class ModelConfig(BaseModel):
    """What the secure model needs to know about a GPT-2 (attribute-compatible with GPT2Shape.from_hf)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_layer: int
    n_embd: int
    n_head: int
    vocab_size: int
    n_positions: int
    n_inner: int
    layer_norm_epsilon: float
    activation_function: str
    tied: bool
    family: str | None = None
    """None: a GPT-2 (parties.gpt2); LEAN_FAMILY: the MPC-lean command model (parties.lean). Left out of the
    canonical form when None, so a GPT-2's model hash is what it was before the lean family existed."""
    n_slots: int | None = None
    """Lean only: the output slots after the prompt (the command encoding's longest command)."""
    n_out: int | None = None
    """Lean only: the head's outputs (the command encoding's vocabulary)."""
    attention: str | None = None
    """Lean only: its attention function (parties.lean_model.LeanConfig.attention)."""
    mlp: str | None = None
    """Lean only: its MLP's activation (parties.lean_model.LeanConfig.mlp)."""
    copy_maps: list[list[tuple[int, int]]] | None = None
    """Lean only, with copy heads: each head's public map (parties.lean_model.LeanConfig.copy_maps)."""
    copy_dim: int | None = None
    """Lean only, with copy heads: their query and key width."""

    @property
    def is_lean(self) -> bool:
        return self.family == LEAN_FAMILY

    def gpt2_shape(self) -> GPT2Shape:
        from parties.gpt2 import GPT2Shape

        if self.is_lean:
            raise WeightError("this is a lean command model, not a GPT-2")
        return GPT2Shape.from_hf(self)

    def lean_config(self) -> LeanConfig:
        from parties.lean_model import LeanConfig

        if not self.is_lean:
            raise WeightError("this is a GPT-2, not a lean command model")
        return LeanConfig(vocab_size=self.vocab_size, n_positions=self.n_positions, n_layer=self.n_layer,
                          n_embd=self.n_embd, n_head=self.n_head, n_inner=self.n_inner, n_slots=self.n_slots,
                          n_out=self.n_out, attention=self.attention or "relu", mlp=self.mlp or "relu",
                          copy_maps=tuple(tuple(m) for m in self.copy_maps or ()),
                          **({"copy_dim": self.copy_dim} if self.copy_dim is not None else {}))

    def canonical(self) -> dict:
        return self.model_dump(exclude_none=True)

    def canonical_json(self) -> bytes:
        return json.dumps(self.canonical(), sort_keys=True, separators=(",", ":")).encode()

    @classmethod
    def from_lean(cls, cfg: LeanConfig) -> ModelConfig:
        return cls(n_layer=cfg.n_layer, n_embd=cfg.n_embd, n_head=cfg.n_head, vocab_size=cfg.vocab_size,
                   n_positions=cfg.n_positions, n_inner=cfg.n_inner, layer_norm_epsilon=LEAN_NO_EPSILON,
                   activation_function=cfg.mlp, tied=False, family=LEAN_FAMILY, n_slots=cfg.n_slots, n_out=cfg.n_out,
                   attention=cfg.attention, mlp=cfg.mlp,
                   copy_maps=[list(m) for m in cfg.copy_maps] if cfg.n_copy else None,
                   copy_dim=cfg.copy_dim if cfg.n_copy else None)


class FixedPoint(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    ring_bits: int
    frac_bits: int


class WeightEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    shape: list[int]


class PartyFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    party: int
    file: str
    components: list[int]
    sha256: str
    bytes: int


class Manifest(BaseModel):
    """manifest.json of a share directory (public: no weight values, no seeds)."""

    model_config = ConfigDict(extra="forbid", frozen=True, protected_namespaces=())

    format: str
    format_version: int
    model_hash: str
    sharing_id: str
    config: ModelConfig
    fixed_point: FixedPoint
    weights: list[WeightEntry]
    parties: list[PartyFile]

    @property
    def parameter_count(self) -> int:
        total = 0
        for w in self.weights:
            n = 1
            for d in w.shape:
                n *= d
            total += n
        return total

    def digest(self) -> str:
        """SHA-256 of the canonical manifest JSON (covers the party files' hashes)."""
        return hashlib.sha256(json.dumps(self.model_dump(exclude_none=True), sort_keys=True,
                                         separators=(",", ":")).encode()).hexdigest()

    def parameters(self) -> str:
        """A string for `Party(parameters=...)`: the three parties must hold the same sharing of the same model."""
        return f"model={self.model_hash} sharing={self.sharing_id} manifest={self.digest()}"


def party_file_name(party: int) -> str:
    return f"party-{party}.safetensors"


def component_name(weight: str, component: int) -> str:
    return f"{weight}::c{component}"


def party_components(party: int) -> tuple[int, int]:
    return party, (party + 1) % NUM_PARTIES


def expected_weights(config: ModelConfig) -> list[tuple[str, tuple[int, ...]]]:
    """The weights of a GPT2LMHeadModel with this config, in state-dict order, with their shapes (for a lean
    command model, parties.lean_model.expected_weights)."""
    if config.is_lean:
        from parties.lean_model import expected_weights as lean_weights

        return lean_weights(config.lean_config())
    d, inner = config.n_embd, config.n_inner
    specs: list[tuple[str, tuple[int, ...]]] = [
        ("transformer.wte.weight", (config.vocab_size, d)),
        ("transformer.wpe.weight", (config.n_positions, d)),
    ]
    for i in range(config.n_layer):
        p = f"transformer.h.{i}."
        specs += [
            (p + "ln_1.weight", (d,)), (p + "ln_1.bias", (d,)),
            (p + "attn.c_attn.weight", (d, 3 * d)), (p + "attn.c_attn.bias", (3 * d,)),
            (p + "attn.c_proj.weight", (d, d)), (p + "attn.c_proj.bias", (d,)),
            (p + "ln_2.weight", (d,)), (p + "ln_2.bias", (d,)),
            (p + "mlp.c_fc.weight", (d, inner)), (p + "mlp.c_fc.bias", (inner,)),
            (p + "mlp.c_proj.weight", (inner, d)), (p + "mlp.c_proj.bias", (d,)),
        ]
    specs += [("transformer.ln_f.weight", (d,)), ("transformer.ln_f.bias", (d,))]
    if not config.tied:
        specs.append((TIED_HEAD, (config.vocab_size, d)))
    return specs


def _check_config_values(config: ModelConfig, where: str) -> None:
    for key in ("n_layer", "n_embd", "n_head", "vocab_size", "n_positions", "n_inner"):
        if getattr(config, key) < 1:
            raise WeightError(f"{where}: {key} must be a positive integer, got {getattr(config, key)}")
    if config.n_embd % config.n_head:
        raise WeightError(f"{where}: n_embd={config.n_embd} is not a multiple of n_head={config.n_head}")
    if config.family not in (None, LEAN_FAMILY):
        raise WeightError(f"{where}: model family {config.family!r} is not known")
    if config.is_lean:
        if not (isinstance(config.n_slots, int) and config.n_slots >= 1 and isinstance(config.n_out, int)
                and config.n_out >= 2):
            raise WeightError(f"{where}: a lean model needs n_slots >= 1 and n_out >= 2")
        if config.n_slots >= config.n_positions:
            raise WeightError(f"{where}: {config.n_slots} slots leave no position for a prompt")
        if config.attention not in LEAN_ATTENTIONS or config.mlp not in LEAN_MLPS:
            raise WeightError(f"{where}: a lean model's attention is one of {LEAN_ATTENTIONS} and its MLP one of "
                              f"{LEAN_MLPS}, got {config.attention!r} and {config.mlp!r}")
        try:
            config.lean_config()  # the copy maps' ids and their width
        except ValueError as exc:
            raise WeightError(f"{where}: {exc}") from None
        return
    if any(v is not None for v in (config.n_slots, config.n_out, config.attention, config.mlp, config.copy_maps,
                                   config.copy_dim)):
        raise WeightError(f"{where}: n_slots, n_out, attention, mlp and the copy heads belong to a lean model")
    if not config.layer_norm_epsilon > 0:
        raise WeightError(f"{where}: layer_norm_epsilon must be positive, got {config.layer_norm_epsilon}")


# -- reading a Hugging Face directory -----------------------------------------------
def _read_hf_config(model_dir: Path) -> tuple[dict, bool]:
    """Parse config.json into ModelConfig fields (without `tied`) and the configured tie flag."""
    path = model_dir / CONFIG_FILE
    if not path.is_file():
        raise WeightError(f"{model_dir} is not a Hugging Face model directory: {CONFIG_FILE} is missing")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightError(f"{path}: cannot read the config: {exc}") from None
    if not isinstance(raw, dict):
        raise WeightError(f"{path}: the config is not a JSON object")
    model_type = raw.get("model_type")
    if model_type != "gpt2":
        raise WeightError(f"{path}: model_type is {model_type!r}, not 'gpt2' (only GPT-2 models are supported)")
    archs = raw.get("architectures")
    if archs is not None and "GPT2LMHeadModel" not in archs:
        raise WeightError(f"{path}: architectures {archs} do not include GPT2LMHeadModel")
    # GPT2Config's defaults, for keys an old config.json may omit.
    defaults = {"n_layer": 12, "n_embd": 768, "n_head": 12, "vocab_size": 50257, "n_positions": 1024}
    fields: dict = {}
    for key, default in defaults.items():
        value = raw.get(key, default)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise WeightError(f"{path}: {key} must be a positive integer, got {value!r}")
        fields[key] = value
    inner = raw.get("n_inner")
    if inner is None:
        inner = 4 * fields["n_embd"]
    if not isinstance(inner, int) or isinstance(inner, bool) or inner < 1:
        raise WeightError(f"{path}: n_inner must be null or a positive integer, got {inner!r}")
    fields["n_inner"] = inner
    eps = raw.get("layer_norm_epsilon", 1e-5)
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or not eps > 0:
        raise WeightError(f"{path}: layer_norm_epsilon must be a positive number, got {eps!r}")
    fields["layer_norm_epsilon"] = float(eps)
    act = raw.get("activation_function", "gelu_new")
    if act not in _GELU_NAMES:
        raise WeightError(f"{path}: activation_function {act!r} is not supported (the secure model computes GELU; "
                          f"accepted: {', '.join(sorted(_GELU_NAMES))})")
    fields["activation_function"] = act
    unsupported = {
        "scale_attn_weights": (True, "attention scores must be scaled by 1/sqrt(head_dim)"),
        "scale_attn_by_inverse_layer_idx": (False, "per-layer attention scaling is not implemented"),
        "add_cross_attention": (False, "cross-attention is not implemented"),
    }
    for key, (want, why) in unsupported.items():
        if raw.get(key, want) != want:
            raise WeightError(f"{path}: {key}={raw[key]!r} is not supported ({why})")
    if fields["n_embd"] % fields["n_head"]:
        raise WeightError(f"{path}: n_embd={fields['n_embd']} is not a multiple of n_head={fields['n_head']}")
    tie = raw.get("tie_word_embeddings", True)
    if not isinstance(tie, bool):
        raise WeightError(f"{path}: tie_word_embeddings must be true or false, got {tie!r}")
    return fields, tie


def _checkpoint_files(model_dir: Path) -> list[Path]:
    single = model_dir / SAFETENSORS_FILE
    if single.is_file():
        return [single]
    index = model_dir / SAFETENSORS_INDEX_FILE
    if index.is_file():
        try:
            weight_map = json.loads(index.read_text(encoding="utf-8"))["weight_map"]
            names = sorted(set(weight_map.values()))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise WeightError(f"{index}: cannot read the shard index: {exc}") from None
        files = []
        for name in names:
            if not isinstance(name, str) or Path(name).name != name or not name.endswith(".safetensors"):
                raise WeightError(f"{index}: shard name {name!r} is not a .safetensors file in {model_dir}")
            if not (model_dir / name).is_file():
                raise WeightError(f"{index}: shard {name} is missing from {model_dir}")
            files.append(model_dir / name)
        return files
    pickled = [n for n in _PICKLE_CHECKPOINTS if (model_dir / n).exists()]
    if pickled:
        raise WeightError(f"{model_dir} has only {', '.join(pickled)}: only safetensors checkpoints are read (no "
                          f"pickle); re-save the model with save_pretrained(dir, safe_serialization=True)")
    raise WeightError(f"{model_dir} has no {SAFETENSORS_FILE} (nor {SAFETENSORS_INDEX_FILE})")


class _Encodable:
    """A checked model directory: its weight specs in order, each read as float64 by `get`."""

    specs: list[tuple[str, tuple[int, ...]]]

    def get(self, name: str) -> torch.Tensor:
        raise NotImplementedError

    def encoded(self, frac: int) -> Iterator[tuple[str, torch.Tensor]]:
        for name, _ in self.specs:
            w = self.get(name)
            try:
                yield name, encode(w, frac)
            except ValueError as exc:
                raise WeightError(f"weight {name} cannot be encoded (max |w| = {float(w.abs().max()):.4g}): "
                                  f"{exc}") from None


class _Checkpoint(_Encodable):
    """A validated GPT-2 checkpoint whose tensors are read lazily (memory-mapped) one at a time."""

    def __init__(self, model_dir: str | os.PathLike) -> None:
        from safetensors import SafetensorError, safe_open

        self.model_dir = Path(model_dir)
        if not self.model_dir.is_dir():
            raise WeightError(f"model directory {self.model_dir} does not exist or is not a directory")
        fields, tie = _read_hf_config(self.model_dir)
        files = _checkpoint_files(self.model_dir)
        self._handles = []
        raw: dict[str, tuple[object, str]] = {}  # key in files -> (handle, original key)
        for path in files:
            try:
                handle = safe_open(str(path), framework="pt")
            except (SafetensorError, OSError) as exc:
                raise WeightError(f"{path}: not a readable safetensors file: {exc}") from None
            self._handles.append(handle)
            for key in handle.keys():
                if key in raw:
                    raise WeightError(f"{path}: tensor {key} also appears in another shard")
                raw[key] = (handle, key)
        # Old checkpoints (e.g. the original gpt2 upload) store the GPT2Model keys without "transformer.".
        if not any(k.startswith("transformer.") for k in raw) and "wte.weight" in raw:
            raw = {(k if k == TIED_HEAD else "transformer." + k): v for k, v in raw.items()}
        self._tensors = {k: v for k, v in raw.items() if not _BUFFER_RE.match(k)}

        has_head = TIED_HEAD in self._tensors
        probe = ModelConfig(**fields, tied=True)
        expected = dict(expected_weights(probe))
        expected[TIED_HEAD] = (probe.vocab_size, probe.n_embd)
        unexpected = sorted(set(self._tensors) - set(expected))
        if unexpected:
            more = f" and {len(unexpected) - 5} more" if len(unexpected) > 5 else ""
            raise WeightError(f"{self.model_dir}: tensors {', '.join(unexpected[:5])}{more} are not weights of a "
                              f"GPT2LMHeadModel")
        for name, shape in expected.items():
            if name not in self._tensors:
                if name == TIED_HEAD:
                    continue
                raise WeightError(f"{self.model_dir}: the checkpoint lacks weight {name}")
            got = self.shape(name)
            if got != shape:
                raise WeightError(f"{self.model_dir}: {name} has shape {got} but config.json (n_layer={probe.n_layer}, "
                                  f"n_embd={probe.n_embd}, n_inner={probe.n_inner}, vocab_size={probe.vocab_size}, "
                                  f"n_positions={probe.n_positions}) implies {shape}")
            dtype = self._slice(name).get_dtype()
            if dtype not in _FLOAT_DTYPES:
                raise WeightError(f"{self.model_dir}: {name} has dtype {dtype}; floating-point weights are required "
                                  f"(quantized checkpoints are not supported)")
        if has_head:
            tied = torch.equal(self.get(TIED_HEAD), self.get("transformer.wte.weight"))
            if not tied and tie:
                raise WeightError(f"{self.model_dir}: config.json ties the LM head to the token embedding "
                                  f"(tie_word_embeddings true) but lm_head.weight differs from transformer.wte.weight")
            if tied:
                del self._tensors[TIED_HEAD]
        elif not tie:
            raise WeightError(f"{self.model_dir}: config.json has tie_word_embeddings false but the checkpoint lacks "
                              f"{TIED_HEAD}")
        else:
            tied = True
        self.config = ModelConfig(**fields, tied=tied)
        self.specs = expected_weights(self.config)

    def _slice(self, name: str):
        handle, key = self._tensors[name]
        return handle.get_slice(key)

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._slice(name).get_shape())

    def get(self, name: str) -> torch.Tensor:
        handle, key = self._tensors[name]
        return handle.get_tensor(key).to(torch.float64)



def _is_lean_dir(model_dir: Path) -> bool:
    from parties.lean_model import is_lean_dir

    return is_lean_dir(model_dir)


class _LeanCheckpoint(_Encodable):
    """A lean command model directory (parties.lean_model.save): config.json and model.safetensors, checked."""

    def __init__(self, model_dir: str | os.PathLike) -> None:
        from safetensors import SafetensorError, safe_open

        from parties.lean_model import WEIGHTS_FILE, LeanConfig

        self.model_dir = Path(model_dir)
        try:
            cfg = LeanConfig.load(self.model_dir)
        except (OSError, ValueError, TypeError) as exc:
            raise WeightError(f"{self.model_dir}: cannot read the lean model's config: {exc}") from None
        self.config = ModelConfig.from_lean(cfg)
        _check_config_values(self.config, str(self.model_dir / CONFIG_FILE))
        self.specs = expected_weights(self.config)
        path = self.model_dir / WEIGHTS_FILE
        try:
            self._handle = safe_open(str(path), framework="pt")
        except (SafetensorError, OSError) as exc:
            raise WeightError(f"{path}: not a readable safetensors file: {exc}") from None
        names = set(self._handle.keys())
        expected = dict(self.specs)
        if names != set(expected):
            odd = sorted(names ^ set(expected))
            raise WeightError(f"{path}: tensors {', '.join(odd[:5])} do not match the config's weights")
        for name, shape in self.specs:
            sl = self._handle.get_slice(name)
            if tuple(sl.get_shape()) != shape or sl.get_dtype() not in _FLOAT_DTYPES:
                raise WeightError(f"{path}: {name} is {sl.get_dtype()} {tuple(sl.get_shape())}, the config implies "
                                  f"a float tensor of shape {shape}")

    def get(self, name: str) -> torch.Tensor:
        return self._handle.get_tensor(name).to(torch.float64)



def load_hf_gpt2(model_dir: str | os.PathLike) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """Read a Hugging Face GPT2LMHeadModel directory: its config and its weights as float64.

    Names are the HF state-dict keys; the attention-mask buffers are dropped and a
    tied LM head (no lm_head.weight, or one equal to wte) is kept only as
    transformer.wte.weight (config.tied is then True).
    """
    ckpt = _Checkpoint(model_dir)
    return ckpt.config, {name: ckpt.get(name) for name, _ in ckpt.specs}


def public_weights(model_dir: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The weights for the public-weights mode (every party holds the plaintext model)."""
    if _is_lean_dir(Path(model_dir)):
        ckpt = _LeanCheckpoint(model_dir)
        return {name: ckpt.get(name) for name, _ in ckpt.specs}
    return load_hf_gpt2(model_dir)[1]


def model_hash(config: ModelConfig, encoded: Iterable[tuple[str, torch.Tensor]] | dict[str, torch.Tensor],
               frac: int) -> str:
    """SHA-256 over the canonical config, the fixed-point settings and the encoded weights in state-dict order.

    `encoded` is a dict name -> int64 ring tensor, or (name, tensor) pairs in
    `expected_weights` order (streamed: one weight in memory at a time).
    """
    specs = expected_weights(config)
    pairs = iter([(n, encoded.get(n)) for n, _ in specs] if isinstance(encoded, dict) else encoded)
    h = hashlib.sha256(_HASH_DOMAIN)
    head = json.dumps({"config": config.canonical(), "ring_bits": RING_BITS, "frac_bits": frac},
                      sort_keys=True, separators=(",", ":")).encode()
    h.update(struct.pack("<Q", len(head)) + head)
    for name, shape in specs:
        got_name, ring = next(pairs, (None, None))
        if got_name != name or ring is None:
            raise WeightError(f"cannot hash the model: weight {name} is missing")
        if ring.dtype != RING_DTYPE or tuple(ring.shape) != shape:
            raise WeightError(f"cannot hash the model: {name} must be int64 of shape {shape}")
        encoded_name = name.encode()
        h.update(struct.pack("<I", len(encoded_name)) + encoded_name)
        h.update(struct.pack("<I", len(shape)) + struct.pack(f"<{len(shape)}Q", *shape))
        h.update(memoryview(ring.contiguous().numpy().astype("<i8", copy=False)).cast("B"))
    if next(pairs, None) is not None:
        raise WeightError("cannot hash the model: more weights than its config implies")
    return h.hexdigest()


# -- writing shares --------------------------------------------------------------------
def _split(ring: torch.Tensor, r0: torch.Tensor, r1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three components of `ring`: two uniform ones and the difference (sum = ring mod 2^64)."""
    return r0, r1, ring - r0 - r1


def _create_private(path: Path) -> tuple[int, Path]:
    """A new temporary file next to `path`, created with mode 0600 (never readable by others)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            return os.open(tmp, flags, PARTY_FILE_MODE), tmp
        except FileExistsError:
            continue
    raise WeightError(f"could not create a temporary file next to {path}")  # pragma: no cover


def _write_party_file(path: Path, ckpt: _Checkpoint | _LeanCheckpoint, frac: int, party: int,
                      seeds: tuple[bytes, bytes], metadata: dict[str, str]) -> tuple[Path, str, int]:
    """Stream party `party`'s two components of every weight into a safetensors file; returns (tmp, sha256, size).

    The components are regenerated from the two seeds in the same order on every
    pass, so the three files agree without ever holding all of them in memory.
    """
    comps = party_components(party)
    header: dict[str, object] = {"__metadata__": metadata}
    offset = 0
    for name, shape in ckpt.specs:
        nbytes = 8
        for d in shape:
            nbytes *= d
        for c in comps:
            header[component_name(name, c)] = {"dtype": "I64", "shape": list(shape),
                                               "data_offsets": [offset, offset + nbytes]}
            offset += nbytes
    header_bytes = json.dumps(header, separators=(",", ":")).encode()
    header_bytes += b" " * (-len(header_bytes) % 8)  # safetensors aligns the data to 8 bytes
    prefix = struct.pack("<Q", len(header_bytes)) + header_bytes
    digest = hashlib.sha256()
    fd, tmp = _create_private(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(prefix)
            digest.update(prefix)
            prg0, prg1 = PRG(seeds[0], bytes(16)), PRG(seeds[1], bytes(16))
            for _name, ring in ckpt.encoded(frac):
                split = _split(ring, prg0.random(ring.shape), prg1.random(ring.shape))
                for c in comps:
                    data = memoryview(split[c].contiguous().numpy().astype("<i8", copy=False)).cast("B")
                    fh.write(data)
                    digest.update(data)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return tmp, digest.hexdigest(), len(prefix) + offset


def share_model(model_dir: str | os.PathLike, out_dir: str | os.PathLike, frac: int = FRAC_BITS,
                overwrite: bool = False) -> Manifest:
    """Secret-share a GPT-2 checkpoint into out_dir/party-{0,1,2}.safetensors + manifest.json (model owner).

    Every weight is range-checked and hashed before any file is written.  Refuses
    an out_dir that already holds shares unless `overwrite`.
    """
    if not isinstance(frac, int) or isinstance(frac, bool) or not 0 <= frac < TRUNC_SAFE_BITS - 1:
        raise WeightError(f"frac bits must be an integer in 0..{TRUNC_SAFE_BITS - 2}, got {frac!r}")
    ckpt = _LeanCheckpoint(model_dir) if _is_lean_dir(Path(model_dir)) else _Checkpoint(model_dir)
    digest = model_hash(ckpt.config, ckpt.encoded(frac), frac)  # also refuses out-of-range weights

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise WeightError(f"output {out} exists and is not a directory")
    existing = [p.name for p in [out / MANIFEST_FILE, *(out / party_file_name(i) for i in range(NUM_PARTIES))]
                if p.exists()]
    if existing and not overwrite:
        raise WeightError(f"{out} already holds shares ({', '.join(existing)}); pass overwrite=True "
                          f"(privswarm model share --overwrite) to replace them")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)

    sharing_id = secrets.token_hex(16)
    seeds = (fresh_key(), fresh_key())
    written: list[tuple[Path, Path]] = []
    entries = []
    try:
        for party in range(NUM_PARTIES):
            path = out / party_file_name(party)
            meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "sharing_id": sharing_id,
                    "party": str(party), "components": ",".join(map(str, party_components(party))),
                    "frac_bits": str(frac), "model_hash": digest}
            tmp, sha, size = _write_party_file(path, ckpt, frac, party, seeds, meta)
            written.append((tmp, path))
            entries.append(PartyFile(party=party, file=path.name, components=list(party_components(party)),
                                     sha256=sha, bytes=size))
        del seeds
        manifest = Manifest(
            format=FORMAT, format_version=FORMAT_VERSION, model_hash=digest, sharing_id=sharing_id,
            config=ckpt.config, fixed_point=FixedPoint(ring_bits=RING_BITS, frac_bits=frac),
            weights=[WeightEntry(name=n, shape=list(s)) for n, s in ckpt.specs], parties=entries,
        )
        with contextlib.suppress(FileNotFoundError):
            (out / MANIFEST_FILE).unlink()  # never leave an old manifest next to new party files
        for tmp, path in written:
            os.replace(tmp, path)
        written = []
        tmp_manifest = out / f".{MANIFEST_FILE}.{secrets.token_hex(8)}.tmp"
        tmp_manifest.write_text(manifest.model_dump_json(indent=2, exclude_none=True) + "\n", encoding="utf-8")
        os.replace(tmp_manifest, out / MANIFEST_FILE)
    finally:
        for tmp, _ in written:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return manifest


# -- reading shares ----------------------------------------------------------------------
class PartyShares(dict):
    """One party's components: weight name -> (component party, component party+1), int64."""

    def __init__(self, party: int, frac: int, items: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        super().__init__(items)
        self.party = party
        self.frac = frac

    def __repr__(self) -> str:  # never print component values
        return f"PartyShares(party={self.party}, weights={len(self)}, frac={self.frac})"


def read_manifest(share_dir: str | os.PathLike) -> Manifest:
    """Parse and check share_dir/manifest.json (format, version, consistency with its own config)."""
    path = Path(share_dir) / MANIFEST_FILE
    if not path.is_file():
        raise WeightError(f"{Path(share_dir)} is not a share directory: {MANIFEST_FILE} is missing")
    try:
        text = path.read_text(encoding="utf-8")
        raw = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightError(f"{path}: cannot read the manifest: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise WeightError(f"{path}: not a {FORMAT} manifest")
    if raw.get("format_version") != FORMAT_VERSION:
        raise WeightError(f"{path}: share format version {raw.get('format_version')!r} is not supported "
                          f"(this build reads version {FORMAT_VERSION})")
    try:
        manifest = Manifest.model_validate_json(text)
    except ValidationError as exc:
        raise WeightError(f"{path}: malformed manifest: {exc}") from None
    if manifest.fixed_point.ring_bits != RING_BITS:
        raise WeightError(f"{path}: ring of 2^{manifest.fixed_point.ring_bits}, the engine computes mod 2^{RING_BITS}")
    if not _HEX64.match(manifest.model_hash):
        raise WeightError(f"{path}: model_hash is not a SHA-256 hex digest")
    _check_config_values(manifest.config, str(path))
    expected = expected_weights(manifest.config)
    listed = [(w.name, tuple(w.shape)) for w in manifest.weights]
    if listed != expected:
        listed_d, expected_d = dict(listed), dict(expected)
        missing = [n for n in expected_d if n not in listed_d]
        extra = [n for n in listed_d if n not in expected_d]
        wrong = [n for n in expected_d if n in listed_d and listed_d[n] != expected_d[n]]
        if missing:
            reason = f"lacks weight {missing[0]}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
        elif extra:
            reason = f"lists unexpected weight {extra[0]}"
        elif wrong:
            reason = f"gives {wrong[0]} shape {listed_d[wrong[0]]}, its config implies {expected_d[wrong[0]]}"
        else:
            reason = "lists the weights out of order or twice"
        raise WeightError(f"{path}: the weight list does not match the model config: it {reason}")
    for i in range(NUM_PARTIES):
        entry = manifest.parties[i] if i < len(manifest.parties) else None
        if (entry is None or entry.party != i or entry.file != party_file_name(i)
                or entry.components != list(party_components(i)) or not _HEX64.match(entry.sha256)):
            raise WeightError(f"{path}: the entry for party {i} is missing or malformed")
    if len(manifest.parties) != NUM_PARTIES:
        raise WeightError(f"{path}: lists {len(manifest.parties)} party files, expected {NUM_PARTIES}")
    return manifest


def check_party_file(share_dir: str | os.PathLike, manifest: Manifest, party: int) -> bytearray:
    """Read party `party`'s file and check its size and SHA-256 against the manifest; returns its bytes."""
    entry = manifest.parties[party]
    path = Path(share_dir) / entry.file
    try:
        with path.open("rb") as f:  # a writable buffer: the tensors are views into it (_tensors_in)
            data = bytearray(os.fstat(f.fileno()).st_size)
            f.readinto(data)
    except FileNotFoundError:
        raise WeightError(f"party file {path} is missing") from None
    except OSError as exc:
        raise WeightError(f"party file {path} cannot be read: {exc}") from None
    if len(data) != entry.bytes:
        raise WeightError(f"party file {path} is truncated or altered: {len(data)} bytes, the manifest says "
                          f"{entry.bytes}")
    if hashlib.sha256(data).hexdigest() != entry.sha256:
        raise WeightError(f"party file {path} is altered or from another sharing: its SHA-256 does not match "
                          f"{MANIFEST_FILE}")
    return data


def _tensors_in(data: bytearray) -> tuple[dict[str, torch.Tensor], dict]:
    """The int64 tensors of a safetensors file's bytes, as views into `data` (no copy), and its metadata.

    safetensors' own `load` copies every tensor out of the buffer, which for GPT-2 base's 2 GB share file held
    4 GB at once; views keep it at the file's size.  The layout is checked as safetensors defines it: an 8-byte
    little-endian header length, a JSON header of {name: {dtype, shape, data_offsets}}, then the tensors' bytes,
    which must tile the data region exactly (no gaps, no overlaps, nothing after).
    """
    (header_len,) = struct.unpack_from("<Q", data, 0)
    if not 2 <= header_len <= len(data) - 8:
        raise ValueError(f"header length {header_len} does not fit the {len(data)}-byte file")
    header = json.loads(bytes(data[8 : 8 + header_len]))
    if not isinstance(header, dict):
        raise ValueError("the header is not a JSON object")
    base, size = 8 + header_len, len(data) - 8 - header_len
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(v, dict) for v in header.values()):
        raise ValueError("the header's metadata and tensor entries must be JSON objects")
    spans, tensors = [], {}
    for name, info in header.items():
        start, end = (int(x) for x in info["data_offsets"])
        shape = [int(d) for d in info["shape"]]
        count = math.prod(shape)
        if info["dtype"] != "I64" or min(shape, default=0) < 0 or not 0 <= start <= end <= size \
                or end - start != 8 * count or (base + start) % 8:
            raise ValueError(f"tensor {name} is {info['dtype']} {tuple(shape)} at bytes {start}..{end}, not an "
                             f"aligned int64 tensor inside the data region")
        spans.append((start, end))
        tensors[name] = torch.frombuffer(data, dtype=RING_DTYPE, offset=base + start, count=count).view(shape) \
            if count else torch.empty(shape, dtype=RING_DTYPE)
    at = 0
    for start, end in sorted(spans):
        if start != at:
            raise ValueError("the tensors do not tile the data region (a gap or an overlap)")
        at = end
    if at != size:
        raise ValueError("bytes after the last tensor")
    return tensors, meta


def load_party_shares(share_dir: str | os.PathLike, party: int,
                      expected_model_hash: str | None = None) -> tuple[Manifest, PartyShares]:
    """Party `party`'s two components of every weight, after checking the manifest and the file.

    Refuses (WeightError) a manifest of another format version or fixed-point
    precision than this engine's, another model than `expected_model_hash`, and
    a party file whose hash, tensor names, shapes or dtypes do not match.
    """

    if party not in range(NUM_PARTIES):
        raise WeightError(f"party must be 0, 1 or 2, got {party!r}")
    manifest = read_manifest(share_dir)
    where = Path(share_dir) / MANIFEST_FILE
    if manifest.fixed_point.frac_bits != FRAC_BITS:
        raise WeightError(f"{where}: weights are encoded with {manifest.fixed_point.frac_bits} fractional bits, "
                          f"the engine uses {FRAC_BITS}")
    if expected_model_hash is not None and manifest.model_hash != expected_model_hash.strip().lower():
        raise WeightError(f"{where}: model hash {manifest.model_hash} is not the expected {expected_model_hash}")
    data = check_party_file(share_dir, manifest, party)
    path = Path(share_dir) / manifest.parties[party].file
    try:
        tensors, meta = _tensors_in(data)
    except (struct.error, ValueError, TypeError, KeyError) as exc:
        raise WeightError(f"party file {path} is not a valid safetensors file: {exc}") from None
    if meta.get("sharing_id") != manifest.sharing_id or meta.get("party") != str(party):
        raise WeightError(f"party file {path} belongs to another sharing or party than {MANIFEST_FILE}")
    comps = party_components(party)
    out: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    expected_names = set()
    for w in manifest.weights:
        pair = []
        for c in comps:
            key = component_name(w.name, c)
            expected_names.add(key)
            t = tensors.get(key)
            if t is None:
                raise WeightError(f"party file {path} lacks tensor {key}")
            if t.dtype != RING_DTYPE or list(t.shape) != w.shape:
                raise WeightError(f"party file {path}: {key} is {t.dtype} {tuple(t.shape)}, the manifest says "
                                  f"int64 {tuple(w.shape)}")
            pair.append(t)
        out[w.name] = (pair[0], pair[1])
    extra = sorted(set(tensors) - expected_names)
    if extra:
        raise WeightError(f"party file {path} holds unexpected tensors ({', '.join(extra[:3])}); a party file "
                          f"must hold only its own two components")
    return manifest, PartyShares(party, manifest.fixed_point.frac_bits, out)


def party_weights(party_ctx: Party, shares: dict[str, tuple[torch.Tensor, torch.Tensor]],
                  frac: int | None = None) -> dict[str, AShare]:
    """AShare(party_ctx, a, b, frac) per weight, for SecureGPT2 (the components are not copied)."""
    owner = getattr(shares, "party", None)
    if owner is not None and owner != party_ctx.index:
        raise WeightError(f"these are party {owner}'s shares, not party {party_ctx.index}'s")
    if frac is None:
        frac = getattr(shares, "frac", FRAC_BITS)
    return {name: AShare(party_ctx, a, b, frac) for name, (a, b) in shares.items()}


def load_party_weights(party_ctx: Party, share_dir: str | os.PathLike,
                       expected_model_hash: str | None = None) -> tuple[Manifest, dict[str, AShare]]:
    """`load_party_shares` for this party's index, wrapped by `party_weights`."""
    manifest, shares = load_party_shares(share_dir, party_ctx.index, expected_model_hash)
    return manifest, party_weights(party_ctx, shares)
