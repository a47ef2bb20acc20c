"""``regctl sweep``: Monte Carlo robustness over plant parameters and designs, on Dask.

:mod:`.spec` reads and validates SWEEP.toml and draws the plant samples,
:mod:`.tasks` holds the task (one closed-loop run, a pure function of its
inputs) and its content hash, :mod:`.execute` runs the missing tasks on a
``dask.distributed`` cluster and stores each result as it completes, and
:mod:`.results` assembles the Parquet table, ``summary.json`` and the page.
"""
