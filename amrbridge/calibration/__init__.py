"""Calibration of the drive geometry (``amrbridge calibrate``): pure maths, no I/O.

- :mod:`~amrbridge.calibration.umbmark`: Borenstein & Feng's UMBmark (square runs, return offsets → the
  wheel-diameter ratio E_d and the wheelbase error E_b) for differential and skid-steer drives;
- :mod:`~amrbridge.calibration.fit`: least squares of a drive model's geometry parameters against
  reference poses (a small Levenberg–Marquardt in numpy, covariance from the Jacobian);
- :mod:`~amrbridge.calibration.geometry`: which numbers of a robot's ``drive:`` section are its geometry
  parameters, and the drive model for any values of them (built by the configuration loader itself).
"""
