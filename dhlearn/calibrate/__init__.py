"""DH calibration from measured tool positions (``dhlearn calibrate``; docs/calibration.md).

One concept a module:

- :mod:`~dhlearn.calibrate.io`: the measurement / pose CSV files, errors naming file, row, column;
- :mod:`~dhlearn.calibrate.model`: the identification model (DH table, tool point, device
  frame), its residuals and analytic identification Jacobian;
- :mod:`~dhlearn.calibrate.identify`: parameter selection (identifiability), Levenberg-Marquardt,
  covariance, held-out validation;
- :mod:`~dhlearn.calibrate.output`: the calibrated robot YAML, the JSON report, the residual PNG;
- :mod:`~dhlearn.calibrate.plan`: observability-optimal pose sets (D-optimality);
- :mod:`~dhlearn.calibrate.device`: a simulated true arm and measuring device;
- :mod:`~dhlearn.calibrate.measure`: drive the arm over the MCU protocol and measure;
- :mod:`~dhlearn.calibrate.geometry`: the geometry hash (torch-free; policy export and deploy).

Nothing is imported here: torch-free users (deploy) import :mod:`.geometry` alone.
"""

__all__: list[str] = []
