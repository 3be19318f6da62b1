"""The application layer: config files, run orchestration, Dask sweeps, the
shipped example scenes and the CLI.

Nothing in the engine imports from here.
"""
