"""Learned constraint: a keep-out disc known only from a GP, zoGPMPC with and without the
GP's variance in the tightening."""
