"""AES-128-CTR pseudorandom generator for correlated randomness without a dealer.

Two parties holding the same key and nonce draw identical streams, as long as
they draw the same sizes in the same order (the SPMD party programs guarantee
this).  AES-CTR from `cryptography` gives ~10 GB/s here, far above what the
protocols consume.  Keys never leave this object and are never logged.
"""

from __future__ import annotations

import math
import os

import torch
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

KEY_BYTES = 16
"""AES-128 key size; also the size of the seeds a client sends for seed-compressed shares."""

NONCE_BYTES = 16
"""CTR initial counter block size (the per-session nonce)."""

_ZERO_CHUNK = bytes(1 << 20)


class PRG:
    """A deterministic keystream of random ring elements or bytes."""

    __slots__ = ("_encryptor", "_drawn")

    def __init__(self, key: bytes, nonce: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"PRG key must be {KEY_BYTES} bytes")
        if len(nonce) != NONCE_BYTES:
            raise ValueError(f"PRG nonce must be {NONCE_BYTES} bytes")
        self._encryptor = Cipher(algorithms.AES(key), modes.CTR(nonce)).encryptor()
        self._drawn = 0

    def __repr__(self) -> str:  # never show the key
        return f"PRG(drawn={self._drawn} bytes)"

    @property
    def bytes_drawn(self) -> int:
        return self._drawn

    def random_bytes(self, n: int) -> bytearray:
        out = bytearray(n)
        view = memoryview(out)
        pos = 0
        while pos < n:
            step = min(len(_ZERO_CHUNK), n - pos)
            view[pos : pos + step] = self._encryptor.update(_ZERO_CHUNK[:step])
            pos += step
        self._drawn += n
        return out

    def random(self, shape: tuple[int, ...] | torch.Size, dtype: torch.dtype = torch.int64) -> torch.Tensor:
        """Uniform random tensor: int64 = uniform over Z_2^64, uint8 = uniform bytes."""
        shape = tuple(shape)
        count = math.prod(shape)
        if count == 0:
            return torch.empty(shape, dtype=dtype)
        buf = self.random_bytes(count * dtype.itemsize)
        return torch.frombuffer(buf, dtype=dtype).reshape(shape)


def fresh_key() -> bytes:
    """A new random 128-bit key or seed from the OS CSPRNG."""
    return os.urandom(KEY_BYTES)


def private_prg() -> PRG:
    """A PRG seeded from OS randomness, for values only this process may know."""
    return PRG(fresh_key(), os.urandom(NONCE_BYTES))
