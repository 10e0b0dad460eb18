"""The three party daemons as real processes (mutual TLS, access control) serving a UAV client.

One deployment per module (tests/harness/daemons.py): `operator-station run
--index 0|1` and `compute-server run` on free 127.0.0.1 ports.  The test
process is the UAV client (uav_node.links.mpc_client.MpcClient with the uav-0
certificate).  Each engine op program is checked against a float64 reference
of the fixed-point input with the bound the in-process tests use
(tests/protocol/test_nonlinear.py, tests/protocol/test_arith.py, tests/protocol/test_compare.py).  The
last test stops the daemons with SIGTERM and checks their exit.
"""

from __future__ import annotations

import math
import threading
import time

import pytest
import torch

from protocol.mpc import approx
from protocol.mpc.ring import FRAC_BITS, decode, encode
from tests.harness.daemons import Collector, running, warm_client
from uav_node.links.mpc_client import MpcRequestError

ULP = 2.0**-FRAC_BITS
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    with running(tmp_path_factory.mktemp("daemons"), uavs=2, serve_ops_to_uavs=True) as d:
        yield d


@pytest.fixture(scope="module")
def uav0(daemons):
    return warm_client(daemons)


def _fixed(values) -> torch.Tensor:
    """The value the parties compute on: the client's fixed-point encoding of the input."""
    return decode(encode(torch.as_tensor(values, dtype=torch.float64)))


def _gelu_exact(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


# -- each case: (program, inputs, params, check(got, inputs)) ---------------------------------
def _mul():
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(4, 8, generator=g, dtype=torch.float64) - 0.5) * 200
    y = (torch.rand(4, 8, generator=g, dtype=torch.float64) - 0.5) * 200

    def check(got):
        ref = x * y
        bound = ULP * (1.0 + 0.5 * (x.abs() + y.abs()) + 0.25 * ULP) + 1e-12 * ref.abs()
        assert bool(((got - ref).abs() <= bound).all()), float((got - ref).abs().max())

    return "ops.mul", {"x": x, "y": y}, None, check


def _matmul():
    g = torch.Generator().manual_seed(2)
    x = (torch.rand(3, 4, 16, generator=g, dtype=torch.float64) - 0.5) * 20
    y = (torch.rand(16, 5, generator=g, dtype=torch.float64) - 0.5) * 20

    def check(got):
        ref = x @ y
        assert got.shape == ref.shape
        bound = ULP * (1.0 + 16 * 0.5 * (float(x.abs().max()) + float(y.abs().max()) + ULP))
        assert float((got - ref).abs().max()) <= bound

    return "ops.matmul", {"x": x, "y": y}, None, check


def _relu():
    x = torch.cat([torch.linspace(-50, 50, 101, dtype=torch.float64), torch.tensor([0.0, ULP, -ULP])])

    def check(got):
        assert torch.equal(got, torch.relu(_fixed(x)))

    return "ops.relu", {"x": x}, None, check


def _gelu(variant):
    x = torch.cat([torch.linspace(-8, 8, 401, dtype=torch.float64), torch.tensor([-500.0, 500.0, 3.15, -3.15, 0.0])])

    def check(got):
        fx = _fixed(x)
        mirror = approx.gelu_plain(fx, variant)
        if variant == "accurate":
            assert float((got - _gelu_exact(fx)).abs().max()) <= approx.GELU_ACCURATE_MAX_ERROR
            off_break = (fx.abs() - approx.GELU_BOUND).abs() > 1e-3
            assert float((got - mirror)[off_break].abs().max()) <= 1e-4
        else:
            assert float((got - mirror).abs().max()) <= 1e-4
            # the paper's formula as printed is far from GELU just right of -3
            assert float((got - _gelu_exact(fx)).abs().max()) > 1.0

    return "ops.gelu", {"x": x}, {"variant": variant}, check


def _softmax(temperature):
    g = torch.Generator().manual_seed(5)
    x = torch.rand(4, 16, generator=g, dtype=torch.float64) * 40 - 20

    def check(got):
        ref = torch.softmax(_fixed(x) / temperature, dim=-1)
        assert float((got - ref).abs().max()) <= 1e-3

    params = None if temperature == 1.0 else {"temperature": temperature}
    return "ops.softmax", {"x": x}, params, check


def _layernorm():
    g = torch.Generator().manual_seed(9)
    x = torch.randn(4, 48, generator=g, dtype=torch.float64) * 3 + 1.5

    def check(got):
        ref = torch.nn.functional.layer_norm(_fixed(x), (48,), eps=approx.LAYERNORM_EPS)
        rel = (got - ref).abs() / ref.abs().clamp(min=0.1)
        assert float(rel.max()) <= 1e-2

    return "ops.layernorm", {"x": x}, None, check


def _exp():
    x = torch.cat([torch.linspace(-14.0, 0.0, 501, dtype=torch.float64), torch.tensor([-ULP, -20.0, -1000.0])])

    def check(got):
        ref = torch.exp(_fixed(x))
        assert bool((got[x < approx.EXP_CLAMP] == 0).all())  # clamped to exactly 0 below the threshold
        err = (got - ref).abs()
        assert float(err.max()) <= 2 * ULP
        big = ref >= 2.0**-8
        assert float((err[big] / ref[big]).max()) <= 1e-3

    return "ops.exp", {"x": x}, None, check


def _reciprocal():
    lo, hi = approx.RECIPROCAL_REL_RANGE
    x = torch.logspace(math.log2(lo), math.log2(hi), 200, base=2.0, dtype=torch.float64)

    def check(got):
        ref = 1.0 / _fixed(x)
        assert float(((got - ref).abs() / ref).max()) <= 1e-3

    return "ops.reciprocal", {"x": x}, None, check


def _rsqrt():
    lo, hi = approx.RSQRT_REL_RANGE
    x = torch.logspace(math.log10(lo), math.log10(hi), 200, dtype=torch.float64)

    def check(got):
        ref = _fixed(x).rsqrt()
        assert float(((got - ref).abs() / ref).max()) <= 1e-3

    return "ops.rsqrt", {"x": x}, None, check


def _argmax():
    g = torch.Generator().manual_seed(11)
    x = torch.randn(4, 33, generator=g, dtype=torch.float64) * 4

    def check(got):
        assert torch.equal(got, torch.nn.functional.one_hot(_fixed(x).argmax(-1), 33).double())

    return "ops.argmax", {"x": x}, None, check


def _max():
    g = torch.Generator().manual_seed(12)
    x = torch.randn(4, 33, generator=g, dtype=torch.float64) * 10

    def check(got):
        assert torch.equal(got, _fixed(x).amax(-1))

    return "ops.max", {"x": x}, None, check


CASES = {
    "mul": _mul, "matmul": _matmul, "relu": _relu, "gelu-accurate": lambda: _gelu("accurate"),
    "gelu-paper": lambda: _gelu("paper"), "softmax": lambda: _softmax(1.0), "softmax-t2": lambda: _softmax(2.0),
    "layernorm": _layernorm, "exp": _exp, "reciprocal": _reciprocal, "rsqrt": _rsqrt, "argmax": _argmax,
    "max": _max,
}


@pytest.mark.parametrize("case", list(CASES))
def test_op_program_matches_float64_reference(uav0, case):
    program, inputs, params, check = CASES[case]()
    out = uav0.call(program, inputs, params, timeout_s=60)
    assert list(out) == ["y"]
    assert out["y"].dtype == torch.float64
    check(out["y"])
    assert len(uav0.last.upload_bytes) == 3 and uav0.last.seconds > 0


def test_results_go_only_to_the_requesting_client(daemons, uav0):
    """uav-1 subscribes to uav-0's result and error keys while uav-0 makes requests: it gets nothing."""
    spy_session = daemons.open_session("uav-1")
    spies = [Collector(spy_session, f"{daemons.base}/{kind}/uav-0/**") for kind in ("res", "err")]
    own = Collector(spy_session, f"{daemons.base}/res/uav-1/**")
    try:
        time.sleep(0.5)  # the subscriptions reach the parties
        x = torch.linspace(-2, 2, 16, dtype=torch.float64)
        for _ in range(3):
            out = uav0.call("ops.relu", {"x": x}, timeout_s=30)
            assert torch.equal(out["y"], torch.relu(_fixed(x)))
        with pytest.raises(MpcRequestError, match="unknown program"):
            uav0.call("ops.nope", {"x": x}, timeout_s=30)  # error reports are private too
        time.sleep(0.5)
        assert [s.drain() for s in spies] == [[], []]
        # uav-1's own session works: it gets its own result on the keys it may read
        spy_client = daemons.client("uav-1", session=spy_session)
        out = spy_client.call("ops.relu", {"x": x}, timeout_s=30)
        assert torch.equal(out["y"], torch.relu(_fixed(x)))
        assert len(own.collect(3, timeout_s=10.0)) == 3
    finally:
        for c in [*spies, own]:
            c.close()


def test_two_clients_concurrently(daemons, uav0):
    """Requests of two UAVs interleave (and may share a batch); each gets its own, correct result."""
    other = daemons.client("uav-1")
    errors: list[BaseException] = []

    def run(client, seed):
        try:
            g = torch.Generator().manual_seed(seed)
            for _ in range(4):
                x = torch.randn(8, generator=g, dtype=torch.float64) * 10
                y = torch.randn(8, generator=g, dtype=torch.float64) * 10
                got = client.call("ops.mul", {"x": x, "y": y}, timeout_s=60)["y"]
                ref = x * y
                bound = ULP * (1.0 + 0.5 * (x.abs() + y.abs()) + 0.25 * ULP) + 1e-12 * ref.abs()
                assert bool(((got - ref).abs() <= bound).all())
        except BaseException as exc:  # re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(c, s)) for c, s in ((uav0, 1), (other, 2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    assert not any(t.is_alive() for t in threads)
    assert not errors, errors[0]


def test_no_internal_error_or_traceback_in_the_logs(daemons):
    for i in range(3):
        log = daemons.log(i)
        assert "event=internal_error" not in log and "Traceback" not in log, log[-3000:]
        assert log.count("event=started") == 1


def test_sigterm_stops_every_daemon_with_exit_code_0(daemons):
    """Runs last in this module: SIGTERM makes each daemon log 'stopped' and exit 0."""
    marks = daemons.marks()
    codes = [daemons.stop_party(i, timeout_s=20) for i in range(3)]
    assert codes == [0, 0, 0], [daemons.log(i, marks[i]) for i in range(3)]
    for i in range(3):
        tail = daemons.log(i, marks[i])
        assert "event=signal signal=SIGTERM" in tail
        assert tail.count("event=stopped") == 1, tail
