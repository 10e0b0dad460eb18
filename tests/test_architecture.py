"""The layering of docs/architecture.md, as tests: import-linter's contracts (pyproject [tool.importlinter]) and no
import cycle between modules but the documented one."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "parties", "operator_station", "compute_server", "uav_node", "scenarios", "privswarm",
            "command_model")
DISPATCH = frozenset({"protocol.mpc.shares", "protocol.mpc.arith", "protocol.mpc.boolean"})
"""The shares' operator dispatch, the one cycle allowed: `AShare.__mul__` and friends call the protocols in arith and
boolean, which build shares (docs/architecture.md)."""


def test_import_linter_contracts_hold():
    lint = Path(sys.executable).parent / "lint-imports"
    done = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert "0 broken" in done.stdout, done.stdout[-3000:]


def _cycles(graph: grimp.ImportGraph) -> set[frozenset[str]]:
    """Every pair of modules that import each other, directly or through others."""
    modules = sorted(m for m in graph.modules if m.split(".")[0] in PACKAGES)
    found = set()
    for a in modules:
        for b in graph.find_modules_directly_imported_by(a):
            if b != a and b.split(".")[0] in PACKAGES and graph.chain_exists(importer=b, imported=a):
                chain = graph.find_shortest_chain(importer=b, imported=a)
                found.add(frozenset(itertools.chain([a], chain or [])))
    return found


def test_no_import_cycles_between_modules_but_the_shares_dispatch():
    graph = grimp.build_graph(*PACKAGES)
    cycles = _cycles(graph)
    unexpected = sorted(sorted(c) for c in cycles if not (c <= DISPATCH and "protocol.mpc.shares" in c))
    assert not unexpected, "\n".join(" <-> ".join(c) for c in unexpected)
