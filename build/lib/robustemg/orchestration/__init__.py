"""Running experiments: notebooks executed with papermill, one MLflow run per grid key.

- :mod:`~robustemg.orchestration.kernel`: the Jupyter kernel the notebooks run on.
- :mod:`~robustemg.orchestration.notebook`: a notebook's ``parameters`` cell, papermill
  execution with kernel-start retries, error reports.
- :mod:`~robustemg.orchestration.runs`: what both drivers share: planning (the resume
  rule), parent and child runs, one run's execution, closing.
- :mod:`~robustemg.orchestration.local`: the sequential driver (``run_grid``).
- :mod:`~robustemg.orchestration.cluster`: the Dask driver (``run_grid_on_cluster``).
- :mod:`~robustemg.orchestration.server`: the ``mlflow server`` concurrent runs log through.
- :mod:`~robustemg.orchestration.summary`: a grid's results and the summary notebook.

Nothing is imported here, so importing one module loads only what it needs.
"""
