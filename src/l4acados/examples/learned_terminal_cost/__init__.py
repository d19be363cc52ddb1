"""Learned terminal cost: a value network as the terminal cost of a short-horizon MPC."""
