"""Native kernels for the ring, built with the system's C compiler on first use and loaded with ctypes.

Why native: torch has no fast int64 matmul (protocol.mpc.ring_matmul), and a secure model's matmuls are ring
products. C's unsigned 64-bit arithmetic wraps mod 2^64, so `protocol/mpc/native/ring_gemm.c` computes the ring
product exactly in one pass. It is built once per machine and source version with `cc -O3 -march=native` into the
user's cache (`$PRIVSWARM_NATIVE_DIR`, else `$XDG_CACHE_HOME/privswarm/native`, else `~/.cache/privswarm/native`),
named by the source's hash, and atomically renamed into place, so the three party processes of one host may
build it at the same time. Without a compiler (a slim container) or with `PRIVSWARM_NATIVE=0`, `ring_gemm` is None
and the callers keep torch's kernels: the results are the same, only slower.

An image without a compiler carries a build made beforehand: `python -m protocol.mpc.native --out FILE` builds
with PORTABLE_CFLAGS (no -march=native: the image may run on another CPU than the one that built it), and
`PRIVSWARM_NATIVE_LIB=FILE` makes `library()` load that file instead of building (the Dockerfile does both).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

log = logging.getLogger("privswarm.native")

SOURCE = Path(__file__).with_name("native") / "ring_gemm.c"
CFLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-std=c99")
PORTABLE_CFLAGS = tuple(f for f in CFLAGS if not f.startswith("-march"))
"""For a build that runs on any CPU of the machine's architecture (an image's, built on another host)."""
_lib: ctypes.CDLL | None = None
_tried = False


def _cache_dir() -> Path:
    explicit = os.environ.get("PRIVSWARM_NATIVE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "privswarm" / "native"


def _target(compiler: str) -> bytes:
    """What a build is specific to beyond its source: the machine, the compiler and the CPU's features
    (-march=native), so a cache shared between hosts never loads a build for another CPU (SIGILL)."""
    def run(*args: str) -> bytes:
        try:
            return subprocess.run([compiler, *args], capture_output=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            return b""

    flags = b""
    with contextlib.suppress(OSError):
        flags = next((line for line in Path("/proc/cpuinfo").read_bytes().splitlines()
                      if line.startswith(b"flags")), b"")
    return b"\0".join([platform.machine().encode(), run("--version"), run("-march=native", "-Q", "--help=target"),
                       flags])


def _build() -> Path | None:
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        return None
    source = SOURCE.read_bytes()
    tag = hashlib.sha256(source + " ".join(CFLAGS).encode() + _target(compiler)).hexdigest()[:16]
    out_dir = _cache_dir()
    target = out_dir / f"ring_gemm-{tag}.so"
    if target.is_file():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".ring_gemm-", suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        subprocess.run([compiler, *CFLAGS, "-o", tmp, str(SOURCE)], check=True, capture_output=True, timeout=120)
        os.replace(tmp, target)
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("native ring kernels not built (%s); using torch's", type(exc).__name__)
        Path(tmp).unlink(missing_ok=True)
        return None
    return target


def build_portable(out: Path) -> Path:
    """Build the kernels into `out` with PORTABLE_CFLAGS (for `PRIVSWARM_NATIVE_LIB`); errors propagate."""
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler (cc or gcc) on PATH")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([compiler, *PORTABLE_CFLAGS, "-o", str(out), str(SOURCE)], check=True, timeout=120)
    return out


def library() -> ctypes.CDLL | None:
    """The loaded kernels: `PRIVSWARM_NATIVE_LIB`'s build, else built on first call; None if disabled or not
    buildable here."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("PRIVSWARM_NATIVE", "1") == "0":
        return None
    try:  # any failure (no home, a read-only or noexec cache, a broken build) leaves torch's kernels
        prebuilt = os.environ.get("PRIVSWARM_NATIVE_LIB")
        path = Path(prebuilt) if prebuilt else _build()
        if path is None:
            return None
        lib = ctypes.CDLL(str(path))
        lib.ring_gemm.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                  ctypes.c_int64, ctypes.c_int64, ctypes.c_int64]
        lib.ring_gemm.restype = None
    except Exception as exc:  # noqa: BLE001
        log.warning("native ring kernels not loaded (%s); using torch's", type(exc).__name__)
        return None
    _lib = lib
    return lib


def ring_gemm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor | None:
    """a (..., K) @ b (K, N) mod 2^64 as int64, or None without the native kernel (the caller falls back)."""
    lib = library()
    if lib is None:
        return None
    if a.dtype != torch.int64 or b.dtype != torch.int64 or a.device.type != "cpu" or b.device.type != "cpu":
        raise ValueError(f"ring_gemm takes int64 CPU tensors, got {a.dtype}/{a.device} and {b.dtype}/{b.device}")
    if b.dim() != 2 or a.dim() < 1 or a.shape[-1] != b.shape[0]:
        raise ValueError(f"ring_gemm: shapes {tuple(a.shape)} and {tuple(b.shape)} do not multiply")
    k, n = b.shape
    rows = a.numel() // k if k else int(torch.Size(a.shape[:-1]).numel())
    a2 = a.reshape(rows, k).contiguous()
    b2 = b.contiguous()
    out = torch.empty((a2.shape[0], n), dtype=torch.int64)
    lib.ring_gemm(a2.data_ptr(), b2.data_ptr(), out.data_ptr(), a2.shape[0], k, n)
    return out.reshape(*a.shape[:-1], n)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Build the native ring kernels for PRIVSWARM_NATIVE_LIB.")
    parser.add_argument("--out", type=Path, required=True, help="the shared library to write")
    print(build_portable(parser.parse_args().out))
