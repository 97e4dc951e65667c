"""IK on a calibrated arm: the nominal arm's closed form seeds Levenberg-Marquardt.

The solver lives in :mod:`dhlearn.ik.seeded` (``robot.ik(T, method="analytic")`` uses it on a
calibrated arm); this module keeps the calibration package's names for it.
"""

from __future__ import annotations

from dhlearn.ik.seeded import closed_form_seed, nominal_closed_form, seeded_ik

__all__ = ["seeded_ik", "closed_form_seed", "nominal_closed_form"]
