"""Pure tensor kernels for serial-chain kinematics (no state, no classes with buffers)."""

from dhlearn.convention import DHConvention
from dhlearn.kinematics.dh import (
    check_joint_shape,
    dh_transform,
    fk_and_jacobian,
    fk_chain,
    fk_position,
    jacobian_chain,
    position_jacobian_columns,
)
from dhlearn.kinematics.rotations import (
    make_pose,
    matrix_to_rpy,
    pose_error,
    rotation_angle,
    rotation_log,
    rpy_to_matrix,
)

__all__ = [
    "position_jacobian_columns",
    "DHConvention",
    "dh_transform",
    "fk_chain",
    "fk_position",
    "fk_and_jacobian",
    "jacobian_chain",
    "matrix_to_rpy",
    "rpy_to_matrix",
    "rotation_log",
    "pose_error",
    "rotation_angle",
    "make_pose",
    "check_joint_shape",
]
