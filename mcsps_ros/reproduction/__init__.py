"""The paper's experiments: the trial runner, its results files, the figures and tables."""
