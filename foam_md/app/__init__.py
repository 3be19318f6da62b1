"""The application layer: config files, run orchestration, Dask sweeps and the CLI.

Nothing in the engine imports from here.
"""
