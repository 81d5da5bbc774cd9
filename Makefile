# Every target sets itself up: a fresh clone needs only `make demo` or `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
KERNEL := robustemg

.PHONY: install demo test test-fast bench lint ui lab clean-runs

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "Python (robustemg)" >/dev/null
	touch $(STAMP)

install: $(STAMP)

## The main job: the demo grid on synthetic data, then the summary notebook.
demo: $(STAMP)
	$(PY) -m robustemg grid params/demo.yaml
	$(PY) -m robustemg summary params/demo.yaml

## Every test, the end-to-end ones (notebooks, grids, clusters, servers) included.
test: $(STAMP)
	$(PY) -m pytest

## The tests not marked slow: the quick check while editing.
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow"

bench: $(STAMP)
	$(PY) bench/run_all.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests bench

ui: $(STAMP)
	$(VENV)/bin/mlflow ui --host 127.0.0.1 --port 5000 \
		--backend-store-uri sqlite:///$(CURDIR)/mlruns/mlflow.db \
		--default-artifact-root $(CURDIR)/mlruns/artifacts

lab: $(STAMP)
	$(VENV)/bin/jupyter lab --notebook-dir=$(CURDIR)/notebooks

clean-runs:
	rm -rf mlruns/mlflow.db mlruns/artifacts outputs
