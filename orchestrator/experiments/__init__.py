"""Experiments over many runs: compare, stress sweeps, bench, soak."""
