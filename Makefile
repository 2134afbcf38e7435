# Two commands on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo lint test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/setup_system.sh
	bash scripts/setup_system.sh
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt torch==2.13.0
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	$(BIN)/python -c "import open3d, gtsam, kiss_icp, torch; print('graphloc environment ready:', torch.__version__)"
	touch $(STAMP)

demo: setup
	MPLBACKEND=Agg $(BIN)/graphloc demo -o out/demo

lint: setup
	$(BIN)/ruff check graphloc priors tests bench scripts

test: lint
	MPLBACKEND=Agg $(BIN)/python -m pytest -q tests

bench: setup
	MPLBACKEND=Agg $(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) out build *.egg-info
