"""Named programs the party daemons run for clients.

A program takes this party's shares of the client's inputs (by name) and the
request's public parameters, and returns shares of its outputs (by name).  It
is the same code at all three parties.  Parameters are public and validated
here; anything unexpected is a clear error before any communication.

Every program declares who may call it (`Program.callers`): `UAV` for what a UAV
identity (role uav-N, the only client identity the deployment's PKI issues) may run,
i.e. the model programs `command.generate` and `gpt2.generate`; `BENCHMARK` for the
engine's `ops.*` programs, which a daemon serves to clients only with its
`serve_ops_to_uavs` switch (benchmarks and tests): an op on a large input makes the
parties send far more than the request (a 131 KB bit input to ops.exp made party 0
send 275 MB).  The daemon checks it (`authorize`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol.mpc import arith, compare, nonlinear
from protocol.mpc.errors import ProtocolError
from protocol.mpc.shares import AShare, broadcast_shape
from protocol.net.messages import MAX_INPUT_ELEMENTS

ProgramFn = Callable[[dict[str, AShare], dict], dict[str, AShare]]

UAV = "uav"
"""Caller class of a UAV identity (a client certificate's role uav-N): may call programs that declare it."""
BENCHMARK = "benchmark"
"""Caller class the engine's ops.* declare: served to UAV identities only by a daemon whose config sets
serve_ops_to_uavs (benchmarks and tests)."""
CALLER_CLASSES = (UAV, BENCHMARK)


class ProgramError(ProtocolError):
    """A request names an unknown program or passes inputs or parameters it does not take."""


ShapeCheck = Callable[[list[tuple[int, ...]], dict], None]
ModelCheck = Callable[[Any, list[tuple[int, ...]], list[int], dict], None]
"""(model, input shapes, input fracs, params) -> None, or ProgramError: a model program's own request check."""
BatchFn = Callable[[Any, Any, list[dict[str, AShare]], dict], list[dict[str, AShare]]]
"""(party, model, each request's input shares, the shared params) -> each request's outputs, in one forward."""


@dataclass(frozen=True)
class Program:
    name: str
    inputs: tuple[str, ...]
    params: dict[str, tuple[type, ...]]
    fn: ProgramFn
    description: str
    check: ShapeCheck | None = None
    """Raises ProgramError for input shapes or parameter values the program cannot take."""
    model_check: ModelCheck | None = None
    """For a program on the deployment's model: raises ProgramError for a request that model cannot take."""
    batched: BatchFn | None = None
    """For a program on the deployment's model: requests with the same parameters run as one batch (then `fn` is
    unused); every round of the batch is shared by its requests."""
    callers: frozenset[str] = frozenset({BENCHMARK})
    """Who may call it (UAV, BENCHMARK): see the module docstring and `authorize`."""


def _unary(fn: Callable[[AShare], AShare]) -> ProgramFn:
    return lambda ins, params: {"y": fn(ins["x"])}


REGISTRY: dict[str, Program] = {}


def register(name: str, inputs: tuple[str, ...], fn: ProgramFn | None, description: str,
             params: dict[str, tuple[type, ...]] | None = None, check: ShapeCheck | None = None,
             model_check: ModelCheck | None = None, batched: BatchFn | None = None,
             callers: tuple[str, ...] = (BENCHMARK,)) -> None:
    if (fn is None) == (batched is None):
        raise ValueError(f"program {name!r} needs exactly one of fn and batched")
    if not callers or not set(callers) <= set(CALLER_CLASSES):
        raise ValueError(f"program {name!r}: callers must be some of {CALLER_CLASSES}")
    REGISTRY[name] = Program(name, inputs, params or {}, fn, description, check, model_check, batched,
                             frozenset(callers))


# -- shape and parameter checks: run by `lookup` on the public metadata, so a request the
# engine cannot compute is refused before any party starts a session (instead of failing
# inside it, for every request of the batch, possibly with an error that is not a ProtocolError).
def _bounded_output(shape: tuple[int, ...]) -> None:
    if math.prod(shape) > MAX_INPUT_ELEMENTS:
        raise ProgramError(f"output of shape {list(shape)} exceeds {MAX_INPUT_ELEMENTS} elements")


def _broadcastable(shapes: list[tuple[int, ...]], params: dict) -> None:
    out = broadcast_shape(*shapes)
    if out is None:
        raise ProgramError(f"input shapes {[list(s) for s in shapes]} do not broadcast")
    _bounded_output(out)


def _matmul_shapes(shapes: list[tuple[int, ...]], params: dict) -> None:
    x, y = shapes
    if len(x) < 2 or len(y) < 2 or x[-1] != y[-2]:
        raise ProgramError(f"cannot multiply matrices of shapes {list(x)} and {list(y)}")
    batch = broadcast_shape(x[:-2], y[:-2])
    if batch is None:
        raise ProgramError(f"batch dimensions of {list(x)} and {list(y)} do not broadcast")
    _bounded_output((*batch, x[-2], y[-1]))


def _last_axis(shapes: list[tuple[int, ...]], params: dict) -> None:
    (x,) = shapes
    if len(x) < 1 or x[-1] < 1:
        raise ProgramError(f"needs at least one element along the last axis, got shape {list(x)}")


SOFTMAX_TEMPERATURE_RANGE = (1e-3, 1e3)


def _softmax_check(shapes: list[tuple[int, ...]], params: dict) -> None:
    _last_axis(shapes, params)
    lo, hi = SOFTMAX_TEMPERATURE_RANGE
    try:
        t = float(params.get("temperature", 1.0))  # JSON integers may be arbitrarily large
    except OverflowError:
        t = math.inf
    if not (math.isfinite(t) and lo <= t <= hi):
        raise ProgramError(f"softmax temperature must be within [{lo:g}, {hi:g}]")


register("ops.mul", ("x", "y"), lambda ins, p: {"y": arith.mul(ins["x"], ins["y"])}, "element-wise product",
         check=_broadcastable)
register("ops.matmul", ("x", "y"), lambda ins, p: {"y": arith.matmul(ins["x"], ins["y"])}, "matrix product",
         check=_matmul_shapes)
register("ops.relu", ("x",), _unary(compare.relu), "ReLU")
register("ops.exp", ("x",), _unary(nonlinear.exp), "e^x for x <= 0")
register("ops.reciprocal", ("x",), _unary(nonlinear.reciprocal), "1/x for 0 < x < 2^22")
register("ops.rsqrt", ("x",), _unary(nonlinear.rsqrt), "1/sqrt(x) for 0 < x < 2^22")
register("ops.layernorm", ("x",), _unary(nonlinear.layernorm), "LayerNorm over the last axis, no affine",
         check=_last_axis)
register("ops.argmax", ("x",), _unary(compare.argmax), "one-hot argmax over the last axis", check=_last_axis)
register("ops.max", ("x",), _unary(lambda x: compare.maximum(x, -1)), "max over the last axis", check=_last_axis)
register(
    "ops.gelu", ("x",), lambda ins, p: {"y": nonlinear.gelu(ins["x"], p.get("variant", "accurate"))},
    "GELU ('accurate' or 'paper')", {"variant": (str,)},
)
register(
    "ops.softmax", ("x",),
    lambda ins, p: {"y": nonlinear.softmax(ins["x"], temperature=float(p.get("temperature", 1.0)))},
    "softmax over the last axis", {"temperature": (int, float)}, check=_softmax_check,
)


def lookup(name: str, input_names: list[str], params: dict, shapes: list[tuple[int, ...]] | None = None,
           fracs: list[int] | None = None, model: Any = None) -> Program:
    """Check a request against the registry before any party starts computing.

    With `shapes` (the request's public input shapes), also checks that the program
    can take them and its parameter values; a program on the deployment's model also checks the request
    against `model` (with the inputs' `fracs`).
    """
    program = REGISTRY.get(name)
    if program is None:
        raise ProgramError(f"unknown program '{name}'")
    if tuple(input_names) != program.inputs:
        raise ProgramError(f"program '{name}' takes inputs {list(program.inputs)}, got {input_names}")
    for key, value in params.items():
        if key not in program.params:
            raise ProgramError(f"program '{name}' has no parameter '{key}'")
        if isinstance(value, bool) or not isinstance(value, program.params[key]):
            raise ProgramError(f"parameter '{key}' of program '{name}' has the wrong type")
    if name == "ops.gelu" and params.get("variant", "accurate") not in ("accurate", "paper"):
        raise ProgramError("ops.gelu variant must be 'accurate' or 'paper'")
    if shapes is not None and program.check is not None:
        program.check([tuple(s) for s in shapes], params)
    if shapes is not None and program.model_check is not None:
        program.model_check(model, [tuple(s) for s in shapes], list(fracs or []), params)
    return program


def authorize(program: Program, caller_classes: set[str] | frozenset[str]) -> None:
    """ProgramError unless a caller of one of `caller_classes` may call `program` (the daemon passes {UAV}, plus
    BENCHMARK when its config serves the engine's ops to UAV identities)."""
    if not program.callers & set(caller_classes):
        served = sorted(p.name for p in REGISTRY.values() if p.callers & set(caller_classes))
        raise ProgramError(f"program '{program.name}' is not served to UAV identities here (they may call "
                           f"{', '.join(served) or 'nothing'}; the engine's ops.* only with the daemon's "
                           f"serve_ops_to_uavs switch, for benchmarks and tests)")


def elements(program: Program, shapes: list[tuple[int, ...]]) -> tuple[int, int]:
    """(input elements, output elements) of a request, for the daemon's per-request bound on the engine's ops: the
    output is as large as the largest input or, for the binary ops, their broadcast or matrix-product shape (a
    broadcast of [n, 1] by [1, n] has n^2 outputs from 2n inputs)."""
    n_in = sum(math.prod(s) for s in shapes)
    out = max((math.prod(s) for s in shapes), default=0)
    if program.name == "ops.mul" and len(shapes) == 2:
        b = broadcast_shape(*shapes)
        out = math.prod(b) if b is not None else out
    elif program.name == "ops.matmul" and len(shapes) == 2 and min(len(shapes[0]), len(shapes[1])) >= 2:
        batch = broadcast_shape(shapes[0][:-2], shapes[1][:-2])
        if batch is not None:
            out = math.prod((*batch, shapes[0][-2], shapes[1][-1]))
    return n_in, out
