"""Named programs the party daemons run for clients.

A program takes this party's shares of the client's inputs (by name) and the
request's public parameters, and returns shares of its outputs (by name).  It
is the same code at all three parties.  Parameters are public and validated
here; anything unexpected is a clear error before any communication.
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


def _unary(fn: Callable[[AShare], AShare]) -> ProgramFn:
    return lambda ins, params: {"y": fn(ins["x"])}


REGISTRY: dict[str, Program] = {}


def register(name: str, inputs: tuple[str, ...], fn: ProgramFn | None, description: str,
             params: dict[str, tuple[type, ...]] | None = None, check: ShapeCheck | None = None,
             model_check: ModelCheck | None = None, batched: BatchFn | None = None) -> None:
    if (fn is None) == (batched is None):
        raise ValueError(f"program {name!r} needs exactly one of fn and batched")
    REGISTRY[name] = Program(name, inputs, params or {}, fn, description, check, model_check, batched)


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
