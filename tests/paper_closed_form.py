"""The paper's closed-form forward kinematics of its 6R arm, transcribed as printed (Markova,
Biryukova, Shidlovsky, "Modeling the robotic complex control system"), in NumPy float64. An
independent reference for the DH module."""

import numpy as np

D2, A2, D4 = 0.015, 0.312, 0.230  # m, the paper's values


def paper_fk(q: np.ndarray) -> np.ndarray:
    """q: (N, 6) rad -> (N, 4, 4) pose of frame 6 (the wrist centre) in frame 0."""
    c = np.cos(q)
    s = np.sin(q)
    c1, c2, c4, c5, c6 = c[:, 0], c[:, 1], c[:, 3], c[:, 4], c[:, 5]
    s1, s2, s4, s5, s6 = s[:, 0], s[:, 1], s[:, 3], s[:, 4], s[:, 5]
    c23 = np.cos(q[:, 1] + q[:, 2])
    s23 = np.sin(q[:, 1] + q[:, 2])

    px = c1 * (A2 * c2 - D4 * s23) - D2 * s1
    py = s1 * (A2 * c2 - D4 * s23) + D2 * c1
    pz = -A2 * s2 - D4 * c23

    r11 = c1 * (c23 * (c4 * c5 * c6 - s4 * s6) - s23 * s5 * c6) + s1 * (s4 * c5 * c6 + c4 * s6)
    r21 = s1 * (c23 * (c4 * c5 * c6 - s4 * s6) - s23 * s5 * c6) - c1 * (s4 * c5 * c6 + c4 * s6)
    r31 = -s23 * (c4 * c5 * c6 - s4 * s6) - c23 * s5 * c6
    r13 = -c1 * (c23 * c4 * s5 + s23 * c5) - s1 * s4 * s5
    r23 = -s1 * (c23 * c4 * s5 + s23 * c5) + c1 * s4 * s5
    r33 = s23 * c4 * s5 - c23 * c5

    n = np.stack([r11, r21, r31], -1)
    a = np.stack([r13, r23, r33], -1)
    s_ = np.cross(a, n)  # s = a x n
    T = np.zeros((q.shape[0], 4, 4))
    T[:, :3, 0] = n
    T[:, :3, 1] = s_
    T[:, :3, 2] = a
    T[:, :3, 3] = np.stack([px, py, pz], -1)
    T[:, 3, 3] = 1.0
    return T
