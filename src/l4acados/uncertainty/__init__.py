r"""Uncertainty propagation and constraint tightening for zero-order GP-MPC.

- :mod:`~l4acados.uncertainty.propagate`: numpy reference of
  :math:`\Sigma_{k+1} = (A_k + B_k K)\Sigma_k(A_k + B_k K)^\top + B_d\Sigma^d_k B_d^\top
  + G\Sigma_w G^\top` and of the back-offs :math:`\gamma_j\sqrt{C_j\Sigma_k C_j^\top}`;
- :mod:`~l4acados.uncertainty.tightening`: which constraints are tightened at which stages,
  validated against the OCP and its ``ZoroDescription``, and the data layout;
- :mod:`~l4acados.uncertainty.custom_update`: the same maths in C (BLASFEO), rendered into
  the acados solver as custom update.

The controller using them is :class:`l4acados.ZeroOrderGPMPC`.
"""

from __future__ import annotations

from l4acados.uncertainty.propagate import constraint_backoffs as constraint_backoffs
from l4acados.uncertainty.propagate import gamma_from_probability as gamma_from_probability
from l4acados.uncertainty.propagate import process_noise_covariance as process_noise_covariance
from l4acados.uncertainty.propagate import propagate_covariances as propagate_covariances
from l4acados.uncertainty.tightening import TighteningLayout as TighteningLayout
from l4acados.uncertainty.tightening import ZoroDescriptionError as ZoroDescriptionError
from l4acados.uncertainty.tightening import tightening_layout as tightening_layout
