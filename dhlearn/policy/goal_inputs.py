"""Graph inputs fixed when a goal is set, computed on the host: the goal-time part of a policy step.

An exported graph takes :data:`~dhlearn.policy.metadata.STEP_INPUTS` ``(q, q_target, goal)``
every control period, and may take more inputs that depend only on the goal and the joints at the
moment it was set. ``policy.json`` lists them in ``inputs`` and a section says how each is made;
:class:`GoalInputs` computes them once per goal, and the control loop feeds the same arrays on
every step (as the training task carried them in its state). Today there is one such section:

- ``goal_ik`` (runs with ``env.lm_ik``): input ``q_ik`` (n + 1,), the goal's batched LM IK answer
  from the measured joints, :func:`dhlearn.reach.goal_ik.solve_goal_ik` with the parameters the
  metadata records, and its valid flag (1.0 converged, 0.0 not: then the angles are the start and
  the policy's IK slices are 0, exactly as in training).

- ``goal_pose`` (runs with ``env.pose``, pose reach): input ``goal_rot`` (9,), the goal
  orientation given with the goal (a rotation matrix, row-major); with ``goal_ik`` ``target: pose``
  the IK is the full-pose one (:func:`dhlearn.reach.goal_ik_pose.solve_goal_ik_pose`).

:class:`~dhlearn.policy.runtime.PolicyRuntime` and the deploy loop only pass the dict through.

``goal_ik`` needs torch (the LM solver and the differentiable FK it runs on); it is imported
only for policies whose metadata asks for it, so every other deploy host stays torch-free.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dhlearn.policy.metadata import PolicyError, PolicyMetadata

__all__ = ["GoalInputs", "ik_valid", "NOT_ON_MCU"]

_ROTATION_TOL = 1e-6  # |R R^T - I| above which a goal orientation is refused (float32 round trips stay far below)

# why a policy with a goal-time IK does not run on the MCU, and what to use instead (export --target c,
# deploy --on-mcu and mcu-sim --policy all say it)
NOT_ON_MCU = ("the policy observes the goal's LM IK answer (q_ik, solved on the host when a goal is set; policy.json "
              "goal_ik), which the MCU cannot compute (no LM solver on board, SET_GOAL carries only the goal): deploy it "
              "in host mode (dhlearn deploy without --on-mcu)")


class GoalInputs:
    """The goal-time inputs of one exported policy (none for most policies).

    Args:
        meta: the policy's metadata.
    """

    def __init__(self, meta: PolicyMetadata) -> None:
        self.meta = meta
        self.names = meta.goal_input_names
        self._robot: Any = None  # the goal_ik arm, built on first use (torch)

    def prepare(self) -> None:
        """Import and build what :meth:`solve` needs (the goal_ik arm), if anything."""
        if self.meta.goal_ik is not None and self.meta.goal_ik.input in self.names:
            self._ik_robot()

    def _ik_robot(self) -> Any:
        if self._robot is None:
            # lazy: torch and the LM solver only for policies that need a goal-time IK
            import torch

            from dhlearn.config import RobotConfig
            from dhlearn.robot import Robot

            gi = self.meta.goal_ik
            assert gi is not None
            src = f"{self.meta.source}: goal_ik.robot_config"
            try:
                cfg = RobotConfig.from_dict(gi.robot_config, src)
            except ValueError as e:
                raise PolicyError(str(e)) from None
            if cfg.config_hash() != self.meta.config_hash:
                raise PolicyError(f"{src} hashes to {cfg.config_hash()[:12]}, not robot.config_hash "
                                  f"{self.meta.config_hash[:12]}: the file was edited after export; re-export")
            self._robot = Robot(cfg).to(getattr(torch, self.meta.task.dtype))  # the training task's dtype
        return self._robot

    def _rotation(self, rotation: Any, batch: int) -> np.ndarray:
        """The goal orientation for ``goal_pose``: (3, 3) or (B, 3, 3) rotation matrices -> (B, 9)."""
        if rotation is None:
            raise PolicyError(f"{self.meta.source}: a pose-reach policy (goal_pose) needs the goal orientation "
                              "(deploy --rpy R P Y)")
        R = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
        if R.shape[0] != batch or not np.all(np.isfinite(R)):
            raise PolicyError(f"goal orientation must be {batch} finite 3x3 rotation matrices, got {np.shape(rotation)}")
        err = np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max()
        if err > _ROTATION_TOL or bool((np.linalg.det(R) < 0).any()):
            raise PolicyError(f"goal orientation is not a rotation (|R R^T - I| = {err:.2g}, or det < 0)")
        return R.reshape(batch, 9)

    def solve(self, goal: Any, q: Any, rotation: Any = None) -> dict[str, np.ndarray]:
        """The goal-time inputs for ``goal`` (3,) or (B, 3) m, from the joints ``q`` (n,) or (B, n)
        rad measured when it is set; ``rotation`` (3, 3) or (B, 3, 3): the goal orientation of a
        pose-reach policy (``goal_pose``; None otherwise). Returns ``{name: (width,) or (B, width)}``
        float64 (empty when the policy has none)."""
        gi, gp = self.meta.goal_ik, self.meta.goal_pose
        if gp is None and rotation is not None:
            raise PolicyError(f"{self.meta.source}: a goal orientation was given, but the policy reaches positions "
                              "only (no goal_pose section)")
        if not self.names:
            return {}
        single = np.ndim(q) == 1
        g = np.asarray(goal, dtype=np.float64).reshape(-1, 3)
        qa = np.asarray(q, dtype=np.float64).reshape(g.shape[0], -1)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(qa))):
            raise PolicyError(f"goal {g.tolist()} and joints {qa.tolist()} must be finite to solve the goal's IK")
        out: dict[str, np.ndarray] = {}
        R9 = self._rotation(rotation, g.shape[0]) if gp is not None else None
        for name in self.names:
            if gp is not None and name == gp.input:
                out[name] = R9  # type: ignore[assignment]
            elif gi is not None and name == gi.input:
                # lazy: torch (see the module docstring)
                import torch

                gen = torch.Generator().manual_seed(gi.rng_seed)
                if gi.target == "pose":
                    from dhlearn.reach.goal_ik_pose import solve_goal_ik_pose  # lazy: torch, as above

                    ans = solve_goal_ik_pose(self._ik_robot(), torch.from_numpy(np.concatenate((g, R9), -1)),
                                             torch.from_numpy(qa), gen, gi.seeds, reseeds=gi.reseeds, tol=gi.tol_m,
                                             rot_tol=gi.rot_tol_rad)
                else:
                    from dhlearn.reach.goal_ik import solve_goal_ik  # lazy: torch, as above

                    ans = solve_goal_ik(self._ik_robot(), torch.from_numpy(g), torch.from_numpy(qa), gen, gi.seeds,
                                        reseeds=gi.reseeds, tol=gi.tol_m)
                out[name] = ans.numpy()
            else:  # metadata validation refuses inputs no section provides; a newer file's may land here
                raise PolicyError(f"{self.meta.source}: graph input {name!r} is computed at goal time by a section "
                                  "this dhlearn does not know; upgrade dhlearn")
        return {k: (v[0] if single else v) for k, v in out.items()}


def ik_valid(meta: PolicyMetadata, inputs: dict[str, np.ndarray]) -> np.ndarray | None:
    """The goal IK's valid flags ((,) or (B,) bool) in ``inputs`` from :meth:`GoalInputs.solve`;
    None when the policy has no goal-time IK."""
    gi = meta.goal_ik
    if gi is None or gi.input not in inputs:
        return None
    return np.asarray(inputs[gi.input])[..., -1] > 0.5
