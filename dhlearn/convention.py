"""Which Denavit-Hartenberg convention a DH table uses."""

from __future__ import annotations

from enum import Enum

__all__ = ["DHConvention"]


class DHConvention(str, Enum):
    """Denavit-Hartenberg convention of a DH table.

    ``STANDARD`` (classic DH, joint i turns about z_{i-1})::

        T_{i-1,i} = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i)

    ``MODIFIED`` (Craig's, used by the paper; joint i turns about z_i)::

        T_{i-1,i} = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)

    In both, ``theta_i = q_i + theta_offset_i``.
    """

    STANDARD = "standard"
    MODIFIED = "modified"
