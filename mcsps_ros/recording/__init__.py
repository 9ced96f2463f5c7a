"""Files of a run: MCAP recordings of trajectories (``bag``), their replay, search checkpoints."""
