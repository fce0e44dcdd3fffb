# The two commands of the contract: `make run` and `make test` (see README).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test validate bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	$(BIN)/mpsflow warmup  # the seed's case's kernels compiled into numba's cache (~45 s, once)
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/mpsflow run dam_break_2d --out runs/dam_break_2d --force

test: $(STAMP)
	$(BIN)/python -m pytest -q

validate: $(STAMP)
	$(BIN)/python -m mpsflow.validate
	$(BIN)/python -m mpsflow.studies.pressure
	$(BIN)/python -c "from mpsflow.sph.study import run_study; run_study('runs/validate/mps-vs-sph')"

bench: $(STAMP)
	$(BIN)/mpsflow bench --quick
	$(BIN)/python benchmarks/bench_ppe.py --quick
	$(BIN)/python benchmarks/bench_sph.py --quick
	$(BIN)/python benchmarks/bench_shell.py --quick

clean:
	rm -rf runs
