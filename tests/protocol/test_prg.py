"""AES-CTR PRG (protocol.mpc.prg)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from scipy import stats

from protocol.mpc import prg
from protocol.mpc.prg import PRG

KEY = bytes(range(16))
NONCE = bytes(range(100, 116))
SIZES = [(1,), (7,), (3, 5), (1000,), (), (0,), (2, 2, 2)]


def draw_sequence(g: PRG) -> list[torch.Tensor]:
    out = []
    for i, shape in enumerate(SIZES):
        out.append(g.random(shape, torch.uint8 if i % 2 else torch.int64))
    return out


def test_same_key_and_nonce_same_sequence():
    a, b = draw_sequence(PRG(KEY, NONCE)), draw_sequence(PRG(KEY, NONCE))
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert torch.equal(x, y)


def test_output_is_aes_ctr_keystream():
    # independent reference: the AES-128-CTR keystream (encryption of zeros)
    ref = Cipher(algorithms.AES(KEY), modes.CTR(NONCE)).encryptor().update(bytes(48))
    g = PRG(KEY, NONCE)
    first = g.random((2,), torch.int64)
    assert first.numpy().tobytes() == ref[:16]
    assert bytes(g.random_bytes(32)) == ref[16:48]
    assert g.bytes_drawn == 48


def test_large_draw_crosses_internal_chunks():
    n = (1 << 20) * 2 + 12345
    ref = Cipher(algorithms.AES(KEY), modes.CTR(NONCE)).encryptor().update(bytes(n))
    assert bytes(PRG(KEY, NONCE).random_bytes(n)) == ref


def test_successive_draws_differ():
    g = PRG(KEY, NONCE)
    assert not torch.equal(g.random((64,)), g.random((64,)))


@pytest.mark.parametrize("which", ["key", "nonce"])
def test_different_key_or_nonce_differs(which):
    key2 = bytes([KEY[0] ^ 1]) + KEY[1:] if which == "key" else KEY
    nonce2 = bytes([NONCE[0] ^ 1]) + NONCE[1:] if which == "nonce" else NONCE
    a = PRG(KEY, NONCE).random((256,))
    b = PRG(key2, nonce2).random((256,))
    # any equal word would be a 2^-64 event; require all words to differ
    assert bool((a != b).all())


def test_shapes_and_dtypes():
    g = PRG(KEY, NONCE)
    assert g.random((3, 4)).dtype == torch.int64
    assert g.random((3, 4)).shape == (3, 4)
    u = g.random((5,), torch.uint8)
    assert u.dtype == torch.uint8 and u.shape == (5,)
    assert g.random(()).shape == ()
    assert g.random((0, 3)).shape == (0, 3)
    assert g.random(torch.Size([2, 1])).shape == (2, 1)


def test_byte_accounting():
    g = PRG(KEY, NONCE)
    g.random((10,))
    g.random((3,), torch.uint8)
    g.random((0,))
    assert g.bytes_drawn == 83


@pytest.mark.parametrize("key,nonce", [(bytes(15), NONCE), (bytes(17), NONCE), (KEY, bytes(8)), (KEY, b"")])
def test_rejects_wrong_key_or_nonce_length(key, nonce):
    with pytest.raises(ValueError):
        PRG(key, nonce)


def test_byte_uniformity_chi_square():
    data = np.frombuffer(bytes(PRG(KEY, NONCE).random_bytes(1 << 20)), dtype=np.uint8)
    counts = np.bincount(data, minlength=256)
    assert stats.chisquare(counts).pvalue > 1e-6


def test_bit_positions_balanced_int64():
    words = PRG(bytes(16), bytes(16)).random((1 << 16,)).numpy().view(np.uint64)
    bits = (words[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    ones = bits.sum(axis=0).astype(np.float64)
    n = len(words)
    z = (ones - n / 2) / np.sqrt(n / 4)
    assert np.all(np.abs(z) < 5.5), f"bit bias z-scores up to {np.abs(z).max():.1f}"


def test_ring_values_uniform_ks():
    from protocol.mpc.ring import to_unsigned_float

    u = to_unsigned_float(PRG(KEY, NONCE).random((20000,)))
    assert stats.kstest(u, "uniform").pvalue > 1e-6


def test_private_prgs_are_independent():
    a, b = prg.private_prg(), prg.private_prg()
    assert bool((a.random((32,)) != b.random((32,))).all())


def test_fresh_key():
    keys = {prg.fresh_key() for _ in range(100)}
    assert len(keys) == 100
    assert all(len(k) == prg.KEY_BYTES == 16 for k in keys)


def test_repr_does_not_reveal_key():
    key = bytes.fromhex("8f3a9c21d4e5b60718293a4b5c6d7e8f")
    g = PRG(key, NONCE)
    g.random((4,))
    for text in (repr(g), str(g), format(g)):
        for enc in (key.hex(), key.hex().upper(), str(key), str(list(key))):
            assert enc not in text
        assert NONCE.hex() not in text
    assert not hasattr(g, "__dict__")  # slots only: nothing else to dump
