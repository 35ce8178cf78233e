"""Quadratic Lyapunov candidates for the verifier, made from the closed loop's
linearisation at the target."""

from __future__ import annotations

from typing import Optional

import numpy as np

from certification.lyapunov import QuadraticLyapunov, closed_loop_jacobian
from controllers.policy import PolicyNetwork


def lyapunov_equation_P(policy: PolicyNetwork) -> Optional[np.ndarray]:
    """P with A^T P + P A = -I for the closed loop's Jacobian A at hover, or None when A
    is not Hurwitz."""
    from scipy.linalg import solve_continuous_lyapunov

    A = closed_loop_jacobian(policy, policy.spec).numpy()
    if np.linalg.eigvals(A).real.max() >= 0:
        return None
    P = solve_continuous_lyapunov(A.T, -np.eye(A.shape[0]))
    return 0.5 * (P + P.T)



def sdp_candidate(P, spec) -> Optional[QuadraticLyapunov]:
    if P is None:
        return None
    P = np.asarray(P, float)
    P = 0.5 * (P + P.T)
    if P.shape != (spec.num_states, spec.num_states) or np.linalg.eigvalsh(P).min() <= 0:
        return None
    return QuadraticLyapunov(P, spec.num_states)


