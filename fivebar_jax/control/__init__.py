"""The controller: the discrete CTC tick, its stable gain region, the reference trajectories."""
