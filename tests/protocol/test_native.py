"""protocol.mpc.native: the C ring product equals torch's int64 product mod 2^64 on every shape the engine uses,
and the engine falls back to torch's kernels when it is switched off."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from protocol.mpc import native
from protocol.mpc import ring_matmul as rm
from tests.protocol.conftest import random_int64


def test_the_kernel_is_built_here():
    """The CI machine and this one have a C compiler: the engine must not silently run on the slow kernels."""
    assert native.library() is not None


@pytest.mark.parametrize("sa,sb", [((4, 1, 256), (256, 768)), ((1, 7), (7, 3)), ((300, 1024), (1024, 256)),
                                   ((2, 3, 5, 2048), (2048, 9)), ((5,), (5, 4)), ((3, 0), (0, 2)), ((0, 4), (4, 3))])
def test_the_native_product_is_exact_mod_2_64(sa, sb, gen):
    a, b = random_int64(sa, gen), random_int64(sb, gen)
    if a.numel() and b.numel():
        a.view(-1)[0], b.view(-1)[-1] = -(1 << 63), (1 << 63) - 1  # the ring's extremes
    got = native.ring_gemm(a, b)
    assert got is not None and got.dtype == torch.int64
    assert torch.equal(got, a @ b)
    assert torch.equal(rm.ring_matmul(a, b), a @ b)


def test_non_contiguous_operands(gen):
    a = random_int64((64, 30), gen).T  # (30, 64), strided
    b = random_int64((40, 64), gen).T[:, ::2]  # (64, 20), strided
    assert torch.equal(native.ring_gemm(a, b), a @ b)


def test_switched_off_the_engine_keeps_torchs_kernels(tmp_path):
    code = ("from protocol.mpc import native, ring_matmul as rm; import torch; "
            "a = torch.randint(-9, 9, (3, 4)); b = torch.randint(-9, 9, (4, 2)); "
            "assert native.library() is None and native.ring_gemm(a, b) is None; "
            "assert torch.equal(rm.ring_matmul(a, b), a @ b); print('ok')")
    env = dict(os.environ, PRIVSWARM_NATIVE="0", PRIVSWARM_NATIVE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing built


def test_a_fresh_cache_builds_the_kernel_once(tmp_path):
    code = "from protocol.mpc import native; assert native.library() is not None; print(native._build())"
    env = dict(os.environ, PRIVSWARM_NATIVE_DIR=str(tmp_path))
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
            for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    assert runs[0].stdout == runs[1].stdout  # the second process loads the first's build
    assert [p.name for p in tmp_path.iterdir()] == [os.path.basename(runs[0].stdout.strip())]


def test_a_strided_weight_is_made_contiguous_once_and_its_product_is_exact(gen):
    """With the native kernel the transposed LM head is not copied at every product: the cache keeps one
    contiguous copy per name, and each session's wrapper gets it."""
    from protocol.mpc import arith
    from protocol.mpc.party import Party, new_session_id
    from protocol.mpc.shares import AShare

    party = Party(0, None, new_session_id())
    head = AShare(party, random_int64((48, 16), gen), random_int64((48, 16), gen))
    cache = arith.RightLimbCache()
    first = cache.attach("head^T", AShare(party, head.a, head.b).T)
    again = cache.attach("head^T", AShare(party, head.a, head.b).T)
    assert first.a.is_contiguous() and first.a.data_ptr() == again.a.data_ptr()
    assert cache.nbytes == 2 * 8 * 48 * 16
    x = AShare(party, random_int64((3, 16), gen), random_int64((3, 16), gen))
    assert torch.equal(arith.additive_matmul(x, again), x.a @ (head.a + head.b).T + x.b @ head.a.T)


def test_a_portable_build_is_loaded_without_a_compiler(tmp_path):
    """The image's way (Dockerfile): built beforehand without -march=native, loaded through PRIVSWARM_NATIVE_LIB
    by a process that has no compiler on its PATH and builds nothing."""
    lib = native.build_portable(tmp_path / "lib" / "ring_gemm.so")
    cache = tmp_path / "cache"
    cache.mkdir()
    code = ("from protocol.mpc import native; import torch; "
            "a = torch.randint(-2**62, 2**62, (5, 7)); b = torch.randint(-2**62, 2**62, (7, 3)); "
            "assert native.library() is not None; assert torch.equal(native.ring_gemm(a, b), a @ b); print('ok')")
    env = dict(os.environ, PRIVSWARM_NATIVE_LIB=str(lib), PRIVSWARM_NATIVE_DIR=str(cache), PATH="/nonexistent")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    assert list(cache.iterdir()) == []  # loaded, not built
