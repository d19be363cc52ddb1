"""Gaussian-process internals of :mod:`l4acados.models.gpytorch` (the public module).

- :mod:`~l4acados.models.gp.data`: data strategies and the residual targets of Eq. (2)
  (numpy only, public, re-exported by :mod:`l4acados.models.gpytorch`);
- ``_kernels``: closed-form RBF / Matérn kernels and their gradients;
- ``_cholesky``: :math:`O(n^2)` Cholesky up-/downdates, append, delete, replace;
- ``_posterior``: exact and subset-of-regressors posteriors on those;
- ``_structure``: reading a GPyTorch model (layout, data, hyperparameters, own posterior).

Nothing here imports torch at package import time.
"""
