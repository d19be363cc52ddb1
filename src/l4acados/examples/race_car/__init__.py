"""Autonomous miniature racing with zero-order GP-MPC (paper Sec. IV-B, Table I).

- :mod:`~l4acados.examples.race_car.model`: 9-state dynamic bicycle model of a 1:43 RC car
  with simplified Pacejka tires; ground truth (4WD) and nominal model (RWD, more grip);
- :mod:`~l4acados.examples.race_car.track`: a closed circuit as a Fourier series in the
  arc length, contouring and lag errors;
- :mod:`~l4acados.examples.race_car.controller`: the MPCC ``AcadosOcp``;
- :mod:`~l4acados.examples.race_car.gp`: GP residual on the velocities (GPyTorch);
- :mod:`~l4acados.examples.race_car.closed_loop`: one closed-loop run;
- :mod:`~l4acados.examples.race_car.simulate`: the study and ``l4acados race``;
- :mod:`~l4acados.examples.race_car.plots`: Fig. 4/5 and the confidence tube.

Nothing is imported at package import.
"""
