"""Monte-Carlo closed loop of many cart-poles with one batched residual-learning MPC."""
