# Every target sets itself up: a fresh clone needs only `make demo` or `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
KERNEL := robustemg

.PHONY: install demo demo-real test test-fast bench lint ui lab clean-runs

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "Python (robustemg)" >/dev/null
	$(PY) -c "from robustemg.orchestration.kernel import ensure_kernel, quiet_kernel_spec; quiet_kernel_spec(ensure_kernel())"
	touch $(STAMP)

install: $(STAMP)

## The main job: the demo grid on synthetic data, then the summary notebook. One run at a
## time with torch's default threads: on a 2-core machine `--workers 2` (two one-thread runs
## at once) took as long (the runs contend for memory bandwidth), so the simple driver stays.
demo: $(STAMP)
	$(PY) -m robustemg grid params/demo.yaml
	$(PY) -m robustemg summary params/demo.yaml

## Real recordings: FlexEMG subject 1 (fetched into data/flexemg, or $ROBUSTEMG_FLEXEMG,
## when missing; the fetch checks every file and does nothing when all are in place), the
## CPU-sized grid params/flexemg_cpu.yaml (15 minutes on 2 cores; params/flexemg.yaml is the
## whole grid, hours on a CPU), then the summary.
demo-real: $(STAMP)
	$(PY) -m robustemg data fetch flexemg --subject 1
	$(PY) -m robustemg grid params/flexemg_cpu.yaml
	$(PY) -m robustemg summary params/flexemg_cpu.yaml

## Every test, the end-to-end ones (notebooks, grids, clusters, servers) included; ends with
## the 30 slowest (the suite's budget is watched from these lines in CI's log).
test: $(STAMP)
	$(PY) -m pytest -n auto --dist loadgroup --durations=30

## The quick tests (not marked slow), spread over every core by pytest-xdist.
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow" -n auto --dist loadgroup

bench: $(STAMP)
	$(PY) bench/run_all.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests bench

## The MLflow UI on 127.0.0.1:5000; prints each experiment's runs-table link once it answers.
ui: $(STAMP)
	$(PY) -m robustemg ui

## JupyterLab on the repository: notebooks/ and the executed run notebooks under outputs/.
## As root (containers, many lab machines) Jupyter refuses to start without --allow-root: added, and said.
lab: $(STAMP)
	@if [ "$$(id -u)" = 0 ]; then \
	  echo "make lab: running as root, so JupyterLab is started with --allow-root"; \
	  $(VENV)/bin/jupyter lab --notebook-dir=$(CURDIR) --allow-root; \
	else \
	  $(VENV)/bin/jupyter lab --notebook-dir=$(CURDIR); \
	fi

clean-runs:
	rm -rf mlruns/mlflow.db mlruns/artifacts outputs
