"""Tests of command_model.text_metrics against the real bundled all-MiniLM-L6-v2 model and hand-computed values."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from command_model import text_metrics as tm

PARA_A = "Move to position (10, 10, -25) at 5 m/s"
PARA_B = "Fly to (10, 10, -25) at 5 m/s"
UNRELATED = "Land"


@pytest.fixture(scope="module")
def embedder() -> tm.SentenceEmbedder:
    return tm.default_embedder()


def test_default_embedder_is_cached(embedder):
    assert tm.default_embedder() is embedder


def test_constants_match_model_files():
    d = tm.model_dir()
    assert json.loads((d / "sentence_bert_config.json").read_text())["max_seq_length"] == tm.MAX_SEQ_LENGTH
    assert json.loads((d / tm.POOLING_CONFIG).read_text())["word_embedding_dimension"] == tm.EMBEDDING_DIM


def test_identical_texts_score_one(embedder):
    texts = [PARA_A, "Take off to 10 m altitude", "Return to launch"]
    cos = tm.cosine_similarity(texts, texts, embedder)
    f1 = tm.bertscore_f1(texts, texts, embedder)
    assert cos.shape == f1.shape == (3,)
    np.testing.assert_allclose(cos, 1.0, atol=1e-4)
    np.testing.assert_allclose(f1, 1.0, atol=1e-4)


def test_paraphrase_beats_unrelated(embedder):
    cos = tm.cosine_similarity([PARA_B, UNRELATED], [PARA_A, PARA_A], embedder)
    f1 = tm.bertscore_f1([PARA_B, UNRELATED], [PARA_A, PARA_A], embedder)
    assert cos[0] > cos[1] + 0.1, cos
    assert f1[0] > f1[1] + 0.1, f1


def test_embeddings_match_raw_transformers(embedder):
    """Recompute with the raw transformers API: mean over all tokens of one unpadded sentence, then normalise."""
    from transformers import AutoModel, AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(tm.model_dir()), local_files_only=True)
    model = AutoModel.from_pretrained(str(tm.model_dir()), local_files_only=True).eval()
    ids = tok(PARA_A, return_tensors="pt")
    with torch.no_grad():
        hidden = model(**ids).last_hidden_state[0]  # (n_tokens, 384) including [CLS] and [SEP]
    expected = hidden.mean(dim=0)
    expected = expected / expected.norm()
    got = embedder.embed([PARA_A])
    assert got.shape == (1, tm.EMBEDDING_DIM)
    torch.testing.assert_close(got[0], expected, atol=1e-5, rtol=0)
    assert abs(float(got[0].norm()) - 1.0) < 1e-5

    tokens = embedder.token_embeddings([PARA_A])[0]
    assert tokens.shape == (ids["input_ids"].shape[1] - 2, tm.EMBEDDING_DIM)  # [CLS] and [SEP] dropped
    expected_tokens = hidden[1:-1] / hidden[1:-1].norm(dim=1, keepdim=True)
    torch.testing.assert_close(tokens, expected_tokens, atol=1e-5, rtol=0)


class FixedTokens:
    """Test double of the model: each text maps to unit token vectors chosen by hand."""

    def __init__(self, table: dict[str, list[list[float]]]) -> None:
        self.table = table

    def token_embeddings(self, texts: list[str]) -> list[torch.Tensor]:
        out = []
        for t in texts:
            v = torch.tensor(self.table[t], dtype=torch.float32).reshape(-1, 2)
            assert torch.allclose(v.norm(dim=1), torch.ones(len(v)))  # the metric assumes unit vectors
            out.append(v)
        return out


def test_bertscore_hand_checked():
    # pred tokens p1=(1,0), p2=(0,1); ref tokens r1=(1,0), r2=(0.6,0.8), r3=(0.8,0.6).
    # cos matrix rows p, cols r: p1 -> [1, 0.6, 0.8], p2 -> [0, 0.8, 0.6].
    # precision = mean(max rows) = (1 + 0.8) / 2 = 0.9
    # recall = mean(max cols) = (1 + 0.8 + 0.8) / 3 = 2.6 / 3
    # F1 = 2 * 0.9 * (2.6/3) / (0.9 + 2.6/3) = 1.56 / (5.3/3) = 4.68 / 5.3
    double = FixedTokens({"pred": [[1, 0], [0, 1]], "ref": [[1, 0], [0.6, 0.8], [0.8, 0.6]], "empty": []})
    s = tm.bertscore(["pred", "ref", "empty", "pred"], ["ref", "pred", "ref", "empty"], double)
    assert s.precision[0] == pytest.approx(0.9, abs=1e-6)
    assert s.recall[0] == pytest.approx(2.6 / 3, abs=1e-6)
    assert s.f1[0] == pytest.approx(4.68 / 5.3, abs=1e-6)
    # swapping the roles swaps precision and recall, F1 is symmetric
    assert s.precision[1] == pytest.approx(2.6 / 3, abs=1e-6)
    assert s.recall[1] == pytest.approx(0.9, abs=1e-6)
    assert s.f1[1] == pytest.approx(s.f1[0], abs=1e-12)
    # no tokens on either side: all zero by definition
    assert list(s.precision[2:]) == list(s.recall[2:]) == list(s.f1[2:]) == [0.0, 0.0]
    np.testing.assert_array_equal(tm.bertscore_f1(["pred"], ["ref"], double), s.f1[:1])


def test_empty_strings_with_real_model(embedder):
    f1 = tm.bertscore_f1(["", PARA_A, "   "], [PARA_A, "", ""], embedder)
    np.testing.assert_array_equal(f1, [0.0, 0.0, 0.0])
    assert embedder.token_embeddings([""])[0].shape == (0, tm.EMBEDDING_DIM)
    cos = tm.cosine_similarity(["", ""], [PARA_A, ""], embedder)
    assert -1.0 <= cos[0] < 0.9 and math.isfinite(cos[0])
    assert cos[1] == pytest.approx(1.0, abs=1e-4)


def test_batch_equals_one_by_one(embedder):
    texts = [PARA_A, PARA_B, UNRELATED, "Hover for 30 s then return to base at 3 m/s", ""]
    refs = list(reversed(texts))
    batched = embedder.embed(texts, batch_size=2)
    single = torch.cat([embedder.embed([t]) for t in texts])
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=0)
    batched_tokens = embedder.token_embeddings(texts, batch_size=3)
    single_tokens = [embedder.token_embeddings([t])[0] for t in texts]
    for a, b in zip(batched_tokens, single_tokens, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    cos = tm.cosine_similarity(texts, refs, embedder)
    f1 = tm.bertscore_f1(texts, refs, embedder)
    for i in range(len(texts)):
        assert cos[i] == pytest.approx(tm.cosine_similarity([texts[i]], [refs[i]], embedder)[0], abs=1e-5)
        assert f1[i] == pytest.approx(tm.bertscore_f1([texts[i]], [refs[i]], embedder)[0], abs=1e-5)


def test_long_text_truncated_to_max_seq_length(embedder):
    tokens = embedder.token_embeddings(["go " * 1000])[0]
    assert tokens.shape == (tm.MAX_SEQ_LENGTH - 2, tm.EMBEDDING_DIM)


def test_mismatched_lengths_raise(embedder):
    with pytest.raises(ValueError):
        tm.cosine_similarity([PARA_A, PARA_B], [PARA_A], embedder)
    with pytest.raises(ValueError):
        tm.bertscore_f1([PARA_A], [], embedder)
    with pytest.raises(ValueError):
        tm.bertscore([], ["x"], FixedTokens({}))


def test_empty_lists():
    assert tm.cosine_similarity([], []).shape == (0,)
    assert tm.bertscore_f1([], []).shape == (0,)


def test_summarize():
    s = tm.summarize([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0])
    # p05 with linear interpolation: position 0.05 * 10 = 0.5 between 0 and 1
    assert s == {"n": 11, "mean": 5.0, "median": 5.0, "min": 0.0, "p05": 0.5}
    assert tm.summarize(np.array([0.25]))["p05"] == 0.25
    with pytest.raises(ValueError):
        tm.summarize([])
    with pytest.raises(ValueError):
        tm.summarize([1.0, float("nan")])
