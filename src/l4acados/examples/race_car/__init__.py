"""Autonomous miniature racing with zero-order GP-MPC (paper Sec. IV-B, Table I).

- :mod:`~l4acados.examples.race_car.model`: 9-state dynamic bicycle model of a 1:43 RC car
  with simplified Pacejka tires; ground truth (4WD) and nominal model (RWD, more grip);
- :mod:`~l4acados.examples.race_car.track`: a closed circuit as a Fourier series in the
  arc length, contouring and lag errors;
- :mod:`~l4acados.examples.race_car.controller`: the MPCC ``AcadosOcp``;
- :mod:`~l4acados.examples.race_car.gp`: GP residual on the velocities (GPyTorch), its
  prior (constant mean, moment-matched for ``D = 0``);
- :mod:`~l4acados.examples.race_car.closed_loop`: one closed-loop run;
- :mod:`~l4acados.examples.race_car.experiment`: the rows and how one runs, with the
  calibration check of the GP rows;
- :mod:`~l4acados.examples.race_car.tasks`: the rows × seeds as study tasks, the tables
  over seeds;
- :mod:`~l4acados.examples.race_car.simulate`: ``l4acados race`` (tables, figures);
- :mod:`~l4acados.examples.race_car.plots`: Fig. 4/5, the confidence tube, calibration.

Nothing is imported at package import.
"""
