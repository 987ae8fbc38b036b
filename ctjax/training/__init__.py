"""Training: losses, the hand-written Adam, the fit loop, both stages, checkpoints, sweeps, ablations, scale-out."""
