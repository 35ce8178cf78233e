"""Sound certificates of the true closed loop: bounds over boxes, branch and bound.

For a Lyapunov candidate V (positive definite, V(0) = 0), the policy pi and the lander
f, over a domain box D, the verifier proves

  (a) V > c on the boundary of D, so {x in D : V(x) <= c} is closed and inside D;
  (b) V_dot(x) = grad V(x) . f(x, clip(pi(x))) <= -lambda V(x) - delta < 0 for every x
      in D with rho <= V(x) <= c (lambda >= 0 a decay rate, delta > 0 a margin);
  (c) {x in D : V(x) <= rho} lies inside the landing tolerances.

Then every trajectory that starts in {V <= c} ∩ D_c stays in it, reaches {V <= rho} within
ln((lambda c + delta) / (lambda rho + delta)) / lambda seconds ((c - rho) / delta when
lambda = 0; and within the sharper ``reach_time_bound``, which integrates the proved
bound on V_dot + lambda V level by level), and never leaves it again. Nothing here is a
sample: every number called proved comes from the sound bounds of
:mod:`certification.verification.enclosures` over boxes that cover the set. Samples are used only
to refute: a state where V_dot > -delta caps the level c at once.

The graph bounded is the one the Drake controller runs: the policy's float64 layers
with its normalisation and hover pin folded in (``PolicyNetwork.affine_layers``), the
saturation, the lander's own equations (``LanderSpec.derivatives``, called with
enclosures, sin and cos included) and the candidate's forward-mode derivative.

Branching happens in whitened coordinates z = L^T x, Q = L L^T the candidate's local
quadratic form (V = x^T Q x + O(|x|^4)), where V's level sets near the target are
spheres. Boxes are taken in increasing order of their floor, the least V that a state
in them not yet covered by a proof may have (V's lower bound, or the level an earlier
round proved below, for a box inside that round's box), so the level proved so far only
grows: at any moment, every state of D with rho <= V < (the least floor left in the
queue) lies in a box already proved. That makes the search an anytime one, even in a
round it does not finish, resumable from a checkpoint of its queue.

The package's modules name its parts:

- :mod:`.enclosures`: sound affine and second-order enclosures over batches of boxes;
- :mod:`.graph`: the closed loop as enclosure code (policy, saturation, dynamics, a
  candidate's value and derivative) and the pool that bounds boxes on several processes;
- :mod:`.candidates`: the quadratic candidates (Lyapunov equation, SDP, the funnel);
- :mod:`.search`: the branch and bound for (a)-(c) on one candidate;
- :mod:`.jacobian`: the Jacobian funnel, a second proof for quadratic candidates (an
  invariant set with a decay rate, from bounds of the closed loop's Jacobian);
- :mod:`.lander`: every candidate of one lander, the proved sets' sizes and their
  sampled cross-check;
- :mod:`.reach`: the reach certificate (a learned time to go W, its proof and the
  proved sub-boxes of the initial-condition box);
- :mod:`.settings`: the stage's typed settings.
"""

from certification.verification.settings import CANDIDATES, VerificationSettings
from certification.verification.graph import CandidateGraph, ClosedLoopBounds
from certification.verification.candidates import lyapunov_equation_P
from certification.verification.search import CandidateProblem, minimum_of_v, reach_time, v_at_most, verify_candidate
from certification.verification.reach import ReachSettings, certify_reach
from certification.verification.lander import CHECK_SHARE, describe_verified_set, sampled_check, verify_lander

__all__ = ["CANDIDATES", "CHECK_SHARE", "CandidateGraph", "CandidateProblem", "ClosedLoopBounds", "ReachSettings",
           "VerificationSettings", "certify_reach", "describe_verified_set", "lyapunov_equation_P", "minimum_of_v", "reach_time",
           "sampled_check", "v_at_most", "verify_candidate", "verify_lander"]
