"""Model import and weight shares (parties/weights.py, `privswarm model`).

A tiny random GPT2LMHeadModel (tied and untied head) is saved with
save_pretrained and shared: the three party files reconstruct exactly the
encoded weights and each holds only its own two components; the secure model
run on the loaded shares matches transformers' logits; one party file is
statistically independent of the weights (two-sample KS, with leaky variants
the same test must catch); malformed or mismatched share directories and model
directories are refused with clear errors; the CLI prints hashes and paths, never
weight values.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import stat
import struct
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from scipy import stats
from typer.testing import CliRunner

from parties import weights as W
from parties.gpt2 import GPT2Shape, SecureGPT2
from privswarm.cli import app
from protocol.mpc import io
from protocol.mpc.ring import FRAC_BITS, decode, encode, to_unsigned_float
from protocol.mpc.runner import run_local
from protocol.mpc.shares import AShare

transformers = pytest.importorskip("transformers")

pytestmark = pytest.mark.timeout(120)

TINY = dict(n_layer=2, n_embd=32, n_head=2, vocab_size=50, n_positions=16)


def _buffers(key: str) -> bool:
    return key.endswith(".attn.bias") or key.endswith(".attn.masked_bias")


def make_model(path: Path, tied: bool = True, seed: int = 0, zero: bool = False, **overrides):
    torch.manual_seed(seed)
    cfg = transformers.GPT2Config(**{**TINY, **overrides}, tie_word_embeddings=tied)
    model = transformers.GPT2LMHeadModel(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            if zero:
                p.zero_()
            else:  # spread the values out (HF init has zero biases and unit LayerNorm gains)
                p.add_(0.05 * torch.randn_like(p))
    model.save_pretrained(path, safe_serialization=True)
    return model


def hf_weights(model) -> dict[str, torch.Tensor]:
    sd = {k: v.detach().double() for k, v in model.state_dict().items() if not _buffers(k)}
    if model.config.tie_word_embeddings:
        sd.pop("lm_head.weight", None)
    return sd


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, tuple[Path, object]]:
    root = tmp_path_factory.mktemp("models")
    out = {}
    for name, tied in (("tied", True), ("untied", False)):
        out[name] = (root / name, make_model(root / name, tied=tied, seed=1 if tied else 2))
    return out


@pytest.fixture(scope="module")
def shared(models, tmp_path_factory) -> dict[str, tuple[Path, W.Manifest]]:
    root = tmp_path_factory.mktemp("shares")
    return {name: (root / name, W.share_model(d, root / name)) for name, (d, _) in models.items()}


def copy_dir(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def edit_manifest(share_dir: Path, edit) -> None:
    path = share_dir / W.MANIFEST_FILE
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))


def rewrite_party_file(share_dir: Path, party: int, edit) -> None:
    """Replace a party file by an edited one and update the manifest's hash and size (a consistent forgery)."""
    path = share_dir / W.party_file_name(party)
    tensors = load_file(path)
    with safe_open(path, framework="pt") as f:
        metadata = f.metadata()
    edit(tensors)
    save_file(tensors, path, metadata=metadata)
    data = path.read_bytes()

    def fix(raw):
        raw["parties"][party]["sha256"] = hashlib.sha256(data).hexdigest()
        raw["parties"][party]["bytes"] = len(data)

    edit_manifest(share_dir, fix)


# -- (1) reconstruction, and each file holds only its own two components ---------------------
@pytest.mark.parametrize("variant", ["tied", "untied"])
def test_party_files_reconstruct_encoded_weights(models, shared, variant):
    model_dir, model = models[variant]
    share_dir, manifest = shared[variant]
    expected = hf_weights(model)
    assert manifest.config.tied is (variant == "tied")
    assert [w.name for w in manifest.weights] == list(expected)  # state-dict order, lm_head only when untied
    assert ("lm_head.weight" in expected) is (variant == "untied")

    files = [load_file(share_dir / W.party_file_name(i)) for i in range(3)]  # read with safetensors itself
    for i, tensors in enumerate(files):
        j = (i + 1) % 3
        assert set(tensors) == {f"{n}::c{i}" for n in expected} | {f"{n}::c{j}" for n in expected}
        suffixes = {k.rsplit("::", 1)[1] for k in tensors}
        assert suffixes == {f"c{i}", f"c{j}"}, "a party file must not hold all three components"
        assert all(t.dtype == torch.int64 for t in tensors.values())
        mode = stat.S_IMODE(os.stat(share_dir / W.party_file_name(i)).st_mode)
        assert mode == 0o600, oct(mode)
    for name, w in expected.items():
        c = [files[k][f"{name}::c{k}"] for k in range(3)]
        for i in range(3):  # replicated: party i's second component is party i+1's first
            j = (i + 1) % 3
            assert torch.equal(files[i][f"{name}::c{j}"], files[j][f"{name}::c{j}"])
        assert torch.equal(c[0] + c[1] + c[2], encode(w, FRAC_BITS)), name
        assert not torch.equal(c[0], torch.zeros_like(c[0])) and not torch.equal(c[1], c[2])

    for i in range(3):  # the loader returns the same components, each party only its own
        m, shares = W.load_party_shares(share_dir, i, expected_model_hash=manifest.model_hash)
        assert m == manifest and shares.party == i and shares.frac == FRAC_BITS
        for name in expected:
            a, b = shares[name]
            assert torch.equal(a, files[i][f"{name}::c{i}"]) and torch.equal(b, files[i][f"{name}::c{(i + 1) % 3}"])
    assert "::" not in repr(shares) and "tensor" not in repr(shares)

    # The model hash names the model, not the sharing: a second sharing is fresh, with the same hash.
    again = W.share_model(model_dir, share_dir.parent / f"{variant}-again")
    assert again.model_hash == manifest.model_hash and again.sharing_id != manifest.sharing_id
    other = load_file(share_dir.parent / f"{variant}-again" / W.party_file_name(0))
    assert not torch.equal(other["transformer.wte.weight::c0"], files[0]["transformer.wte.weight::c0"])


# -- (2) the secure model on loaded shares matches transformers ------------------------------
@pytest.mark.parametrize("variant", ["tied", "untied"])
def test_secure_logits_from_shares_match_transformers(models, shared, variant):
    model_dir, _ = models[variant]
    share_dir, manifest = shared[variant]
    hf = transformers.GPT2LMHeadModel.from_pretrained(model_dir, local_files_only=True).eval().double()
    gen = torch.Generator().manual_seed(5)
    ids = torch.randint(0, TINY["vocab_size"], (2, 6), generator=gen)
    lengths = [6, 6]

    def program(p):
        m, w = W.load_party_weights(p, share_dir, expected_model_hash=manifest.model_hash)
        assert all(isinstance(v, AShare) for v in w.values())
        onehot = torch.nn.functional.one_hot(ids, TINY["vocab_size"]).to(torch.int64)
        x = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
        logits = SecureGPT2(p, m.config.gpt2_shape(), w).forward_logits(x, lengths)
        return decode(io.reveal(logits))

    logits = run_local(program, timeout_s=60)[0]
    with torch.no_grad():
        ref = hf(ids).logits
    err = float((logits - ref).abs().max())
    assert err < 0.05, err
    assert float(ref.abs().max()) > 0.2  # the comparison is not between near-zero logits


def test_secure_logits_public_weights_mode(models):
    model_dir, model = models["untied"]
    pub = W.public_weights(model_dir)
    cfg, _ = W.load_hf_gpt2(model_dir)
    ids = torch.tensor([[3, 1, 4, 1, 5]])

    def program(p):
        onehot = torch.nn.functional.one_hot(ids, TINY["vocab_size"]).to(torch.int64)
        x = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
        return decode(io.reveal(SecureGPT2(p, GPT2Shape.from_hf(cfg), pub).forward_logits(x, [5])))

    logits = run_local(program, timeout_s=60)[0]
    with torch.no_grad():
        ref = model.double()(ids).logits
    assert float((logits - ref).abs().max()) < 0.05


# -- (3) one party's file is independent of the weights ----------------------------------------
def _seeded_keys(monkeypatch, seed: int) -> None:
    """Deterministic (still uniform) seeds, so the KS p-values below are reproducible, not flaky."""
    rnd = random.Random(seed)
    monkeypatch.setattr(W, "fresh_key", lambda: rnd.randbytes(16))


def _party1_view(share_dir: Path) -> dict[str, torch.Tensor]:
    tensors = load_file(share_dir / W.party_file_name(1))
    names = sorted({k.rsplit("::", 1)[0] for k in tensors})
    c1 = torch.cat([tensors[f"{n}::c1"].flatten() for n in names])
    c2 = torch.cat([tensors[f"{n}::c2"].flatten() for n in names])
    return {"c1": c1, "c2": c2, "c1+c2": c1 + c2}


def _ks_pvalues(zero_dir: Path, rand_dir: Path) -> dict[str, float]:
    a, b = _party1_view(zero_dir), _party1_view(rand_dir)
    return {k: float(stats.ks_2samp(to_unsigned_float(a[k]), to_unsigned_float(b[k])).pvalue) for k in a}


def _share_pair(tmp_path: Path, monkeypatch, tag: str) -> tuple[Path, Path]:
    zero_model, rand_model = tmp_path / "zero-model", tmp_path / "rand-model"
    if not zero_model.exists():
        make_model(zero_model, zero=True)
        make_model(rand_model, seed=3)
    _seeded_keys(monkeypatch, 101)
    W.share_model(zero_model, tmp_path / f"{tag}-zero")
    _seeded_keys(monkeypatch, 202)
    W.share_model(rand_model, tmp_path / f"{tag}-rand")
    return tmp_path / f"{tag}-zero", tmp_path / f"{tag}-rand"


def test_one_party_file_reveals_nothing_and_leaks_are_caught(tmp_path, monkeypatch):
    zero_dir, rand_dir = _share_pair(tmp_path, monkeypatch, "ok")
    n = _party1_view(zero_dir)["c1"].numel()
    assert n > 20_000
    p = _ks_pvalues(zero_dir, rand_dir)
    assert min(p.values()) > 1e-3, p

    # Leaky variant 1: the encoded weight itself stored as component 1 (party 1 holds it outright).
    monkeypatch.setattr(W, "_split", lambda ring, r0, r1: (r0, ring, -r0))
    zero_dir, rand_dir = _share_pair(tmp_path, monkeypatch, "leak1")
    p = _ks_pvalues(zero_dir, rand_dir)
    assert p["c1"] < 1e-6, p

    # Leaky variant 2: component 0 is zero, so party 1's two components sum to the weight
    # (each one alone still looks uniform: only the combination leaks).
    monkeypatch.setattr(W, "_split", lambda ring, r0, r1: (torch.zeros_like(ring), r1, ring - r1))
    zero_dir, rand_dir = _share_pair(tmp_path, monkeypatch, "leak2")
    p = _ks_pvalues(zero_dir, rand_dir)
    assert min(p["c1"], p["c2"]) > 1e-3 and p["c1+c2"] < 1e-6, p


# -- (4) mismatched or damaged share directories are refused ----------------------------------
def test_share_directory_mismatches_are_refused(shared, tmp_path):
    src, manifest = shared["tied"]

    def fresh(name: str) -> Path:
        return copy_dir(src, tmp_path / name)

    with pytest.raises(W.WeightError, match="model hash .* is not the expected"):
        W.load_party_shares(src, 0, expected_model_hash="0" * 64)

    d = fresh("frac")
    edit_manifest(d, lambda raw: raw["fixed_point"].update(frac_bits=16))
    with pytest.raises(W.WeightError, match="16 fractional bits, the engine uses 18"):
        W.load_party_shares(d, 0)

    d = fresh("version")
    edit_manifest(d, lambda raw: raw.update(format_version=2))
    with pytest.raises(W.WeightError, match="format version 2 is not supported"):
        W.load_party_shares(d, 0)

    d = fresh("weight-missing-manifest")
    edit_manifest(d, lambda raw: raw["weights"].pop(3))
    with pytest.raises(W.WeightError, match="lacks weight transformer.h.0.ln_1.bias"):
        W.load_party_shares(d, 0)

    d = fresh("weight-missing-file")
    rewrite_party_file(d, 2, lambda t: t.pop("transformer.h.1.mlp.c_fc.weight::c2"))
    with pytest.raises(W.WeightError, match=r"party-2.safetensors lacks tensor transformer.h.1.mlp.c_fc.weight::c2"):
        W.load_party_shares(d, 2)

    d = fresh("third-component")
    third = "transformer.wte.weight::c2"
    rewrite_party_file(d, 0, lambda t: t.update({third: t["transformer.wte.weight::c0"].clone()}))
    with pytest.raises(W.WeightError, match="unexpected tensors"):
        W.load_party_shares(d, 0)

    d = fresh("dtype")
    rewrite_party_file(d, 1, lambda t: t.update({"transformer.wpe.weight::c1": t["transformer.wpe.weight::c1"]
                                                 .to(torch.int32)}))
    with pytest.raises(W.WeightError, match="wpe.weight::c1 is I32"):
        W.load_party_shares(d, 1)

    d = fresh("truncated")
    f = d / "party-1.safetensors"
    f.write_bytes(f.read_bytes()[:-1000])
    with pytest.raises(W.WeightError, match=r"party-1\.safetensors is truncated or altered"):
        W.load_party_shares(d, 1)
    W.load_party_shares(d, 0)  # the other parties' files are still fine

    d = fresh("altered")
    f = d / "party-0.safetensors"
    data = bytearray(f.read_bytes())
    data[-5] ^= 1
    f.write_bytes(bytes(data))
    with pytest.raises(W.WeightError, match=r"party-0\.safetensors is altered .* SHA-256"):
        W.load_party_shares(d, 0)

    d = fresh("no-file")
    (d / "party-2.safetensors").unlink()
    with pytest.raises(W.WeightError, match=r"party file .*party-2\.safetensors is missing"):
        W.load_party_shares(d, 2)

    with pytest.raises(W.WeightError, match="manifest.json is missing"):
        W.load_party_shares(tmp_path, 0)

    with pytest.raises(W.WeightError, match="party must be 0, 1 or 2"):
        W.load_party_shares(src, 3)

    _, shares = W.load_party_shares(src, 1)

    class FakeParty:
        index = 2

    with pytest.raises(W.WeightError, match="party 1's shares, not party 2's"):
        W.party_weights(FakeParty(), shares)


def test_model_directory_errors(models, tmp_path):
    tied_dir, _ = models["tied"]
    untied_dir, _ = models["untied"]

    with pytest.raises(W.WeightError, match="does not exist"):
        W.load_hf_gpt2(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(W.WeightError, match="config.json is missing"):
        W.load_hf_gpt2(tmp_path / "empty")

    d = copy_dir(tied_dir, tmp_path / "no-weights")
    (d / "model.safetensors").unlink()
    with pytest.raises(W.WeightError, match="has no model.safetensors"):
        W.load_hf_gpt2(d)
    (d / "pytorch_model.bin").write_bytes(b"not read")
    with pytest.raises(W.WeightError, match="only safetensors checkpoints are read"):
        W.load_hf_gpt2(d)

    def with_config(name: str, src: Path, **changes) -> Path:
        d = copy_dir(src, tmp_path / name)
        raw = json.loads((d / "config.json").read_text())
        raw.update(changes)
        (d / "config.json").write_text(json.dumps(raw))
        return d

    with pytest.raises(W.WeightError, match="model_type is 'bert'"):
        W.load_hf_gpt2(with_config("bert", tied_dir, model_type="bert"))
    with pytest.raises(W.WeightError, match="do not include GPT2LMHeadModel"):
        W.load_hf_gpt2(with_config("arch", tied_dir, architectures=["GPT2ForSequenceClassification"]))
    with pytest.raises(W.WeightError, match=r"transformer.wpe.weight has shape \(16, 32\) .* implies \(32, 32\)"):
        W.load_hf_gpt2(with_config("positions", tied_dir, n_positions=32))
    with pytest.raises(W.WeightError, match="lacks weight transformer.h.2.ln_1.weight"):
        W.load_hf_gpt2(with_config("layers", tied_dir, n_layer=3))
    with pytest.raises(W.WeightError, match="not a multiple of n_head"):
        W.load_hf_gpt2(with_config("heads", tied_dir, n_head=3))
    with pytest.raises(W.WeightError, match="activation_function 'relu' is not supported"):
        W.load_hf_gpt2(with_config("relu", tied_dir, activation_function="relu"))
    with pytest.raises(W.WeightError, match="tie_word_embeddings false but the checkpoint lacks lm_head.weight"):
        W.load_hf_gpt2(with_config("untie", tied_dir, tie_word_embeddings=False))
    with pytest.raises(W.WeightError, match="lm_head.weight differs from transformer.wte.weight"):
        W.load_hf_gpt2(with_config("tie", untied_dir, tie_word_embeddings=True))

    d = copy_dir(tied_dir, tmp_path / "extra")
    t = load_file(d / "model.safetensors")
    t["score.weight"] = torch.zeros(2, 32)
    save_file(t, d / "model.safetensors")
    with pytest.raises(W.WeightError, match="score.weight are not weights of a GPT2LMHeadModel"):
        W.load_hf_gpt2(d)

    d = copy_dir(tied_dir, tmp_path / "huge")
    t = load_file(d / "model.safetensors")
    t["transformer.h.1.mlp.c_proj.bias"][7] = 1e15  # beyond 2^43, the fixed-point range at 18 bits
    save_file(t, d / "model.safetensors")
    with pytest.raises(W.WeightError, match=r"weight transformer.h.1.mlp.c_proj.bias cannot be encoded .*range"):
        W.share_model(d, tmp_path / "huge-shares")
    assert not (tmp_path / "huge-shares").exists(), "nothing is written when a weight is out of range"

    out = tmp_path / "shares"
    W.share_model(tied_dir, out)
    with pytest.raises(W.WeightError, match="already holds shares"):
        W.share_model(tied_dir, out)
    assert W.share_model(tied_dir, out, overwrite=True).sharing_id == W.read_manifest(out).sharing_id
    assert sorted(p.name for p in out.iterdir()) == [W.MANIFEST_FILE] + [W.party_file_name(i) for i in range(3)]


# -- (5) public weights ---------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["tied", "untied"])
def test_public_weights_match_hf_state_dict(models, variant):
    model_dir, model = models[variant]
    pub = W.public_weights(model_dir)
    sd = model.state_dict()
    expected = hf_weights(model)
    assert list(pub) == list(expected)
    assert not any(_buffers(k) for k in pub)
    for k, v in pub.items():
        assert v.dtype == torch.float64 and torch.equal(v, sd[k].double()), k
    cfg, _ = W.load_hf_gpt2(model_dir)
    assert GPT2Shape.from_hf(cfg) == GPT2Shape.from_hf(model.config)
    assert cfg.tied is (variant == "tied")


def test_old_style_checkpoint_keys(models, tmp_path):
    """The original gpt2 upload stores GPT2Model keys (no "transformer.") with the mask buffers and a
    copy of wte as lm_head.weight; it reads the same as the modern layout."""
    model_dir, model = models["tied"]
    d = copy_dir(model_dir, tmp_path / "old")
    t = load_file(d / "model.safetensors")
    old = {k.removeprefix("transformer."): v for k, v in t.items()}
    for i in range(TINY["n_layer"]):
        old[f"h.{i}.attn.bias"] = torch.tril(torch.ones(1, 1, 16, 16))
    old["lm_head.weight"] = t["transformer.wte.weight"].clone()
    save_file(old, d / "model.safetensors")
    cfg, pub = W.load_hf_gpt2(d)
    ref = W.public_weights(model_dir)
    assert cfg.tied and list(pub) == list(ref) and all(torch.equal(pub[k], ref[k]) for k in ref)


def test_sharded_checkpoint_with_n_inner(tmp_path):
    model = make_model(tmp_path / "m", n_inner=48)
    model.save_pretrained(tmp_path / "sharded", safe_serialization=True, max_shard_size="20KB")
    assert (tmp_path / "sharded" / W.SAFETENSORS_INDEX_FILE).is_file()
    cfg, pub = W.load_hf_gpt2(tmp_path / "sharded")
    ref = hf_weights(model)
    assert cfg.n_inner == 48 and pub["transformer.h.0.mlp.c_fc.weight"].shape == (32, 48)
    assert list(pub) == list(ref) and all(torch.equal(pub[k], ref[k]) for k in ref)


# -- (6) the CLI ------------------------------------------------------------------------------------
def test_cli_model_share_and_info(models, tmp_path):
    model_dir, model = models["untied"]
    out = tmp_path / "cli-shares"
    runner = CliRunner()
    result = runner.invoke(app, ["model", "share", str(model_dir), "--out", str(out)])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    manifest = W.read_manifest(out)
    assert manifest.model_hash in result.output
    for i in range(3):
        assert f"wrote {out / W.party_file_name(i)}" in result.output
        W.load_party_shares(out, i, expected_model_hash=manifest.model_hash)
    assert f"wrote {out / 'manifest.json'}" in result.output

    info = runner.invoke(app, ["model", "info", str(out), "--verify"])
    assert info.exit_code == 0, info.output
    assert manifest.model_hash in info.output and info.output.count("[ok]") == 3

    # No weight values: strip the hashes, ids and paths; no decimal or ring-sized number may remain.
    for text in (result.output, info.output):
        scrubbed = re.sub(r"\b[0-9a-f]{32,64}\b", "HEX", text.replace(str(out), "OUT").replace(str(model_dir), "M"))
        assert not re.search(r"\d\.\d{3,}", scrubbed), scrubbed
        assert not re.search(r"\d{7,}", scrubbed), scrubbed
        for v in model.transformer.wte.weight.flatten()[:20].tolist():
            assert f"{v:.4f}" not in scrubbed

    again = runner.invoke(app, ["model", "share", str(model_dir), "--out", str(out)])
    assert again.exit_code == 1 and "already holds shares" in again.output
    again = runner.invoke(app, ["model", "share", str(model_dir), "--out", str(out), "--overwrite"])
    assert again.exit_code == 0 and W.read_manifest(out).sharing_id != manifest.sharing_id

    (out / "party-2.safetensors").write_bytes(b"x")
    bad = runner.invoke(app, ["model", "info", str(out), "--verify"])
    assert bad.exit_code == 1 and "FAILED" in bad.output and "party-2.safetensors is truncated" in bad.output

    for args in (["model", "share", "--help"], ["model", "info", "--help"]):
        help_text = runner.invoke(app, args).output
        assert "--out" in help_text or "--verify" in help_text



def _safetensors_bytes(header: dict, body: bytes) -> bytearray:
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)  # safetensors pads the header so the data is 8-byte aligned
    return bytearray(struct.pack("<Q", len(raw)) + raw + body)


def test_share_file_tensors_are_views_of_the_file_and_its_layout_is_checked():
    from safetensors.torch import save

    a, b = torch.arange(6, dtype=torch.int64).reshape(2, 3), torch.tensor([-1, 2**62], dtype=torch.int64)
    data = bytearray(save({"a": a, "b": b}, metadata={"party": "1"}))
    tensors, meta = W._tensors_in(data)
    assert meta == {"party": "1"} and torch.equal(tensors["a"], a) and torch.equal(tensors["b"], b)
    data[-16:-8] = (7).to_bytes(8, "little")  # a view, not a copy: b's first element lives in the file's bytes
    assert int(tensors["b"][0]) == 7

    body = bytes(range(8)) * 4  # 32 bytes: room for four int64
    good = {"x": {"dtype": "I64", "shape": [2], "data_offsets": [0, 16]},
            "y": {"dtype": "I64", "shape": [2], "data_offsets": [16, 32]}}
    assert set(W._tensors_in(_safetensors_bytes(good, body))[0]) == {"x", "y"}
    bad = {
        "overlap": ({**good, "y": {**good["y"], "data_offsets": [8, 24]}}, body[:24], "tile"),
        "gap": ({"x": good["x"], "y": {**good["y"], "data_offsets": [24, 40]}}, body + bytes(8), "tile"),
        "trailing": (good, body + bytes(8), "after the last tensor"),
        "beyond": ({**good, "y": {**good["y"], "data_offsets": [16, 40]}}, body, "not an aligned int64"),
        "size": ({**good, "y": {**good["y"], "shape": [3]}}, body, "not an aligned int64"),
        "dtype": ({**good, "y": {**good["y"], "dtype": "F64"}}, body, "is F64"),
        "misaligned": ({"x": {"dtype": "I64", "shape": [1], "data_offsets": [4, 12]}}, bytes(12), "aligned"),
    }
    for header, payload, message in bad.values():
        with pytest.raises(ValueError, match=message):
            W._tensors_in(_safetensors_bytes(header, payload))
    with pytest.raises(ValueError, match="must be JSON objects"):  # a party file's metadata is read with .get
        W._tensors_in(_safetensors_bytes({"__metadata__": "party 1", **good}, body))
    with pytest.raises(ValueError, match="must be JSON objects"):
        W._tensors_in(_safetensors_bytes({"x": [0, 16]}, body[:16]))
    with pytest.raises(ValueError, match="header length"):
        W._tensors_in(bytearray(struct.pack("<Q", 10**9) + b"{}"))
