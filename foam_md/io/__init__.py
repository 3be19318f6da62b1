"""File formats: run directories, trajectories (extended XYZ, GSD), tables and their readers."""
