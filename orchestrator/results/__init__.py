"""What a run leaves: the recording, its journal, metrics, plots, report, run.mcap and the live views."""
