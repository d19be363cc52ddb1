"""Pendulum on a cart: the small closed-loop demo of residual learning."""
