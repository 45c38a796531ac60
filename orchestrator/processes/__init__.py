"""Launching and supervising a run: the processes (launch, run, supervision, secure mode) or one process (harness)."""
