# PrivLLMSwarm developer and CI entry points.  `make test` is what .ci/run calls.

VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: venv test lint demo bench

venv: $(STAMP)

# Reinstall only when the project metadata changes (or the venv is new).
# torch is installed FIRST and exactly as torch==2.13.0: on these machines that
# takes the CPU wheel on disk, while any other spec downloads a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[test]'
	# Flower for the federated baseline (pyproject's `federated` extra): its own pins would downgrade typer, rich,
	# cryptography and packaging, and its FedAvg strategy needs none of them, so it goes in without its deps,
	# beside the packages that `flwr.server.strategy` imports.
	$(PIP) install 'protobuf>=5.28,<7' 'grpcio>=1.70,<2' 'iterators==0.0.2' 'pycryptodome>=3.18,<4' 'httpx>=0.28.1,<1'
	$(PIP) install --no-deps 'flwr>=1.42,<2'
	touch $(STAMP)

test: venv
	OMP_NUM_THREADS=1 $(PY) -m pytest -q $(PYTEST_ARGS)

lint: venv
	$(VENV)/bin/ruff check .

# The main job: the end-to-end secure swarm mission on the shipped model (docs/demo.md); the report's
# location is printed at the end.  DEMO_ARGS passes options, e.g. DEMO_ARGS="--scenario urban-2 --max-cycles 5".
DEMO_ARGS ?=
demo: venv
	OMP_NUM_THREADS=1 $(VENV)/bin/privswarm demo --report demo-report $(DEMO_ARGS)

bench: venv
	$(VENV)/bin/privswarm bench ops
