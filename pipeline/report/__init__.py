"""The HTML report of a detect run: pure rendering from the run's documents."""
