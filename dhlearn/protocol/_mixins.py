"""Hand-written conveniences of some generated message classes (dhlearn.protocol._generated),
and the error the generated unpackers raise."""

from __future__ import annotations

__all__ = ["MessageError", "JointStateMixin", "InfoMixin", "NackMixin"]


class MessageError(ValueError):
    """A frame with a valid CRC whose payload does not fit its type. ``code`` is the NACK code
    (an ErrorCode), ``detail`` the NACK detail."""

    def __init__(self, code: int, message: str, detail: int = 0) -> None:
        self.code = code
        self.detail = detail
        super().__init__(message)


class JointStateMixin:
    positions: tuple[float, ...]
    velocities: tuple[float, ...]

    @property
    def n_joints(self) -> int:
        return len(self.positions)

    @property
    def q(self):  # type: ignore[no-untyped-def]
        """positions as a float64 NumPy array: (n,) rad."""
        import numpy as np

        return np.asarray(self.positions, dtype=np.float64)

    @property
    def qd(self):  # type: ignore[no-untyped-def]
        """velocities as a float64 NumPy array: (n,) rad/s."""
        import numpy as np

        return np.asarray(self.velocities, dtype=np.float64)


class InfoMixin:
    fw_major: int
    fw_minor: int
    fw_patch: int

    @property
    def fw_version(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"


class NackMixin:
    code: int

    @property
    def error(self) -> str:
        from dhlearn.protocol._generated import ErrorCode

        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"error {self.code}"
