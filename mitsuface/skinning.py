"""Linear blend skinning (LBS) of a template over its :class:`~mitsuface.types.Skeleton`.

Forward kinematics. Joint j has rest position p_j and rest frame O_j (columns = local axes in
world, both from the skeleton), parent π(j). A pose gives each joint a *local* rotation R_j
(3, 3), expressed in the joint's rest frame, and optionally a translation t_j (world metres,
added at the joint). The world transform of joint j, mapping rest positions to posed ones, is

    G_j(x) = G_π(j)( p_j + t_j + O_j R_j O_jᵀ (x − p_j) ),        G_root's parent = identity,

i.e. A_j = A_π(j) · O_j R_j O_jᵀ and b_j = A_π(j)(p_j + t_j) + b_π(j) − A_j p_j, with
G_j(x) = A_j x + b_j. Each vertex moves by the weighted blend of its joints' transforms:

    v'_i = Σ_j W_ij (A_j v_i + b_j).

Identity rotations and zero translations give v' = v exactly (rows of W sum to 1).
"""
from __future__ import annotations

import numpy as np

from mitsuface.types import Skeleton


def joint_transforms(skeleton: Skeleton, rotations: np.ndarray, translations=None):
    """World transforms ``(A (J, 3, 3), b (J, 3))`` of every joint (see the module docstring)."""
    J = len(skeleton.names)
    R = np.asarray(rotations, np.float64)
    if R.shape != (J, 3, 3):
        raise ValueError(f"lbs(): expected ({J}, 3, 3) rotations, got {R.shape}")
    t = np.zeros((J, 3)) if translations is None else np.asarray(translations, np.float64)
    if t.shape != (J, 3):
        raise ValueError(f"lbs(): expected ({J}, 3) translations, got {t.shape}")
    p = skeleton.positions.astype(np.float64)
    O = skeleton.orientations.astype(np.float64)
    A = np.zeros((J, 3, 3))
    b = np.zeros((J, 3))
    for j in range(J):                                   # parents precede children
        L = O[j] @ R[j] @ O[j].T
        q = skeleton.parents[j]
        Ap, bp = (np.eye(3), np.zeros(3)) if q < 0 else (A[q], b[q])
        A[j] = Ap @ L
        b[j] = Ap @ (p[j] + t[j]) + bp - A[j] @ p[j]
    return A, b


def lbs(vertices: np.ndarray, skeleton: Skeleton, weights: np.ndarray, rotations: np.ndarray,
        translations=None) -> np.ndarray:
    """Posed vertices (V, 3) float32, world metres.

    vertices: (V, 3) rest positions, world metres; weights: (V, J) rows summing to 1;
    rotations: (J, 3, 3) local joint rotations (in each joint's rest frame);
    translations: optional (J, 3) world metres.
    """
    v = np.asarray(vertices, np.float64)
    W = np.asarray(weights, np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"lbs(): expected (V, 3) vertices, got {v.shape}")
    if W.shape != (v.shape[0], len(skeleton.names)):
        raise ValueError(f"lbs(): expected ({v.shape[0]}, {len(skeleton.names)}) weights, "
                         f"got {W.shape}")
    A, b = joint_transforms(skeleton, rotations, translations)
    posed = np.einsum("jab,vb->vja", A, v) + b[None]      # (V, J, 3)
    return np.einsum("vj,vja->va", W, posed).astype(np.float32)
