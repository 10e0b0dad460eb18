"""The whole suite's set-up: headless MuJoCo, one torch thread, the markers, party logs in failure reports.

Each package's tests sit in a folder of their own (tests/protocol, tests/parties, tests/uav_node, tests/command_model,
tests/scenarios, tests/scripts); tests/system holds the tests across real processes; tests/harness the helpers
that start daemons and namespaces for them.
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend at its first import: headless EGL for the camera tests (scenarios.sim.camera).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


TEST_FOLDERS = ("protocol", "parties", "uav_node", "command_model", "scenarios", "scripts", "system")
"""Each folder's tests carry its name as a marker: `pytest -m protocol`, or `pytest -m "not system"` for everything
but the tests across real processes."""


def pytest_configure(config: pytest.Config) -> None:
    # Also declared in pyproject.toml; repeated so the tests do not depend on it.
    config.addinivalue_line("markers", "slow: long statistical tests")
    for folder in TEST_FOLDERS:
        config.addinivalue_line("markers", f"{folder}: the tests in tests/{folder}/")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        parts = item.path.relative_to(config.rootpath).parts
        if len(parts) > 2 and parts[0] == "tests" and parts[1] in TEST_FOLDERS:
            item.add_marker(parts[1])


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """A failing test that runs party daemons gets their log tails in its report (CI shows only that)."""
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        from tests.harness.daemons import OPEN_DEPLOYMENTS

        for d in OPEN_DEPLOYMENTS:
            report.sections.append((f"party logs ({d.deployment}, {d.root})", d.log_tails()))


@pytest.fixture
def gen() -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(20240601)
    return g


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240601)
