"""Training: the config, the loop, resuming, run directories and their log, atomic writes, data-parallel ranks, sweeps, plots."""
