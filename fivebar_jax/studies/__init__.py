"""Studies over many rollouts: gain tuning, Monte Carlo under uncertainty."""
