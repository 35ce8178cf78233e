"""The verification stage's typed settings (YAML section ``verification``)."""

from __future__ import annotations

import dataclasses

from landers.errors import raise_first_bad

CANDIDATES = ("nnlf", "sos_quartic", "quadratic_lqr", "quadratic_funnel", "quadratic_lyapunov", "quadratic_sdp",
              "quadratic_half")
DEFAULT_CANDIDATES = tuple(c for c in CANDIDATES if c != "sos_quartic")
"""The candidates verified unless ``verification.candidates`` says otherwise: all but the
SOS quartic, whose program and candidate the paper preset and
benchmarks/certified_landing.py add (it shares the budget, and its SOS program takes
seconds of wall time beside it)."""
CHECKPOINT_FORMAT = "pinpoint-verification-checkpoint-v2"  # v2: floors and the boxes set aside


@dataclasses.dataclass
class VerificationSettings:
    """The sound verification stage (YAML section ``verification``)."""

    budget_minutes: float = 3.0
    """Wall-clock budget per lander [min], shared by the candidates, the cross-checks of
    their proved sets included (see verify_lander)."""
    boxes_per_minute: int = 0
    """0: ``budget_minutes`` is wall time. > 0: the budget counts boxes instead,
    budget_minutes x boxes_per_minute boxes bounded in all (every share and sub-budget
    of the search read off that count), so that two runs prove the same levels whatever
    the machine's load; wall time then only guards (``wall_guard_factor``)."""
    wall_guard_factor: float = 10.0
    """With a box budget: the search stops at wall_guard_factor x budget_minutes of wall
    time even if its boxes are not spent, and the record says the guard fired [-]."""
    candidates: tuple = DEFAULT_CANDIDATES
    """Which candidates to verify: nnlf, sos_quartic (a quartic from an SOS program on a
    polynomial surrogate near the target, candidates.sos_quartic; not in the default),
    quadratic_lqr (the Riccati S of the terminal law the policy was trained to follow,
    controllers.terminal_law; refused without one), quadratic_funnel (a quadratic shaped
    for the funnel around the tolerances' box, see candidates.funnel_quadratic),
    quadratic_lyapunov (A^T P + P A = -I at hover), quadratic_sdp (the SOS stage's best P
    on expert pairs), quadratic_half (V = x^T x / 2)."""
    batch_boxes: int = 512
    """Boxes split per step (each gives two children, bounded in one batch)."""
    processes: int = 0
    """Local processes that bound boxes side by side, this one included; 0: one per torch
    thread this process may use (torch.get_num_threads(): the cores, or 1 for a lander run
    side by side with another)."""
    bound_chunk: int = 128
    """Boxes bounded per call of the enclosures. The second-order forms are
    [chunk, 28, width] float64 tensors; small chunks keep them in cache, where a chunk of
    1,024 spends its time on memory traffic and page faults (benchmarks/verification.py
    measures the rates). Bounds differ between chunk sizes by float64 rounding only (BLAS
    blocks a product differently); each is sound."""
    delta_fraction: float = 0.01
    """delta = delta_fraction * |gamma| * rho, gamma < 0 the candidate's local growth
    rate [1/s]: the margin (b) asks for, as a small share of the decay at the inner level."""
    rate_fraction: float = 0.25
    """lambda = rate_fraction * |gamma| [1/s]: (b) is proved as V_dot <= -lambda V - delta,
    a decay rate, so that the time from level c down to rho is at most
    ln((lambda c + delta) / (lambda rho + delta)) / lambda, where delta alone gives
    (c - rho) / delta (delta is a small share of the decay, so that bound is long). 0: (b)
    as V_dot <= -delta. A larger share asks more of every box near the target, where the
    true rate is about |gamma|, and proves a smaller level in the same boxes:
    benchmarks/decay_rate.py measures the trade (docs/benchmarks.md)."""
    inner_search_share: float = 0.05
    """Share of a candidate's budget for the bound behind (c) [-]."""
    inner_level_fraction: float = 1.0 / 16.0
    """The NNLF's rho as a share of the largest inner level the tolerances allow (the
    proved lower bound of V on the tolerance box's faces) [-]. Any share in (0, 1] keeps
    (c). The NNLF's layers are nonlinear at the tolerances' scale, and its enclosures over
    a box tighten relative to V_dot towards the target, so a small rho lets the first
    rounds prove their shells quickly; each round then grows the level 4-fold outwards
    from the last (see verify_candidate)."""
    quadratic_inner_level_fraction: float = 1.0
    """The same share for the quadratic candidates [-]. Their V is exact at every scale
    and the loop is nearly linear at the tolerances', so a smaller rho only adds rounds."""
    face_search_share: float = 0.02
    """Share of a candidate's budget for each branch and bound on V over a round box's
    faces while choosing the box (see _domain_scale) [-]."""
    boundary_search_share: float = 0.15
    """Share of a candidate's budget kept for proving (a) at the level reached [-]."""
    split_error_share: str = "quadratics"
    """Which candidates' branch-and-bound split score also gives each coordinate a share of
    V_dot's relaxation error in proportion to its squared half-width
    (graph.ClosedLoopBounds.split_score): "quadratics" (the quadratic and quartic
    candidates, branched in whitened coordinates), "all" (the NNLF too) or "none" (the
    sensitivity alone). benchmarks/split_rule.py compares them at equal box counts."""
    checkpoint_seconds: float = 30.0
    """How often the branch-and-bound queue is written to disk [s]."""
    sample_states: int = 100000
    """States sampled to report a verified set's size (box_fraction, xmc_mass) [-]."""
    check_samples: int = 1000000
    """States drawn to cross-check every proved set by sampling (a proof admits no state
    with V_dot >= 0 there) [-]."""
    funnel_box_multiple: float = 1.5
    """quadratic_funnel: its sampled states reach this multiple of the tolerances' box [-]."""
    funnel_margin: float = 0.1
    """quadratic_funnel: the sampled decrease it asks for, V_dot <= -margin |x / h|^2, h the
    tolerances' box's half-widths [V/s]."""
    funnel_samples: int = 4000
    """quadratic_funnel: closed-loop states in its SDP's first round [-]."""
    funnel_rounds: int = 6
    """quadratic_funnel: the most counterexample rounds of its SDP [-]."""
    funnel_check_samples: int = 400000
    """quadratic_funnel: fresh states checked after each round; the violations join the
    next round's constraints [-]."""
    funnel_refutations: int = 2
    """quadratic_funnel: how many times a state the branch and bound finds with
    V_dot > -delta goes back into the SDP for a new P, proved again in what is left of
    the candidate's share [-]."""
    funnel_refutation_neighbours: int = 256
    """quadratic_funnel: states drawn around each refuting state for the next SDP [-]."""
    quartic_box: float = 1.0
    """sos_quartic: its SOS program asks V to decrease along the surrogate on this multiple
    of the tolerances' inscribed box [-]."""
    quartic_surrogate_degree: int = 1
    """sos_quartic: the degree of the least-squares polynomial of clip(pi) on that box [-]
    (1: seconds; 3 makes V_dot of degree 6 and the program takes over ten minutes)."""
    quartic_margin: float = 0.01
    """sos_quartic: the decrease its SOS program asks for, V_dot <= -margin |x / h|^2 along
    the surrogate, h that box's half-widths [1/s]."""
    quartic_trig_order: int = 1
    """sos_quartic: the order of the sin and cos expansions in the surrogate's equations
    (1 or 3) [-]. On the quartic's box (a few degrees of tilt) the third-order terms are
    far below the surrogate's own fit error, and they raise V_dot from degree 5 to 7 on
    the rigid body: the program's largest Gram block grows from 84 to 210 rows, and its
    solve outgrows a 24-GB machine's memory. The verifier proves V on the true loop either
    way."""
    quartic_solver: str = "clarabel"
    """sos_quartic: the SOS program's solver, clarabel or csdp (both in Drake's wheel).
    Clarabel factors each PSD block's dense KKT block, so its iterations grow fast with the
    largest Gram block: seconds on the point mass (28 rows), tens of seconds an iteration
    on the rigid body (84 rows), where CSDP's Schur-complement steps take minutes in all
    (benchmarks/sos_quartic.py); both presets give the rigid body csdp."""
    quartic_time_limit: float = 180.0
    """sos_quartic: the SOS program's time limit [s] (0: none), Clarabel's own option,
    read between its iterations (so one long iteration can pass it); CSDP has none in
    Drake. A program stopped there makes no candidate, and its record says so."""
    jacobian_boxes: int = 4000
    """Boxes for the Jacobian funnel of each quadratic candidate (jacobian.py: a second
    proof of {V <= c}, from bounds of the closed loop's Jacobian, with a decay rate and a
    time bound into the tolerances); 0: off. A count, so that it proves the same level on
    any machine; its wall time comes out of the candidate's share when the budget is wall
    time [-]."""
    jacobian_decay_fraction: float = 0.1
    """The Jacobian funnel's decay rate alpha as a share of the linearisation's own for the
    candidate [-]: smaller proves larger sets, with a longer time bound."""
    seed: int = 7

    def validate(self) -> None:
        bad = [c for c in self.candidates if c not in CANDIDATES]
        raise_first_bad("verification", self, [
            ("budget_minutes", self.budget_minutes > 0, "must be > 0 (the --budget-minutes of 'pinpoint verify')"),
            ("candidates", len(self.candidates) >= 1 and not bad, f"must be some of {', '.join(CANDIDATES)}"),
            ("boxes_per_minute", int(self.boxes_per_minute) == self.boxes_per_minute and self.boxes_per_minute >= 0,
             "must be an integer >= 0 (0: the budget is wall time)"),
            ("wall_guard_factor", self.wall_guard_factor >= 1, "must be >= 1"),
            ("batch_boxes", self.batch_boxes >= 1, "must be >= 1"),
            ("bound_chunk", self.bound_chunk >= 1, "must be >= 1"),
            ("processes", int(self.processes) == self.processes and self.processes >= 0,
             "must be an integer >= 0 (0: one per torch thread)"),
            ("delta_fraction", 0 < self.delta_fraction < 1, "must be in (0, 1)"),
            ("rate_fraction", 0 <= self.rate_fraction < 1, "must be in [0, 1) (0: no decay rate asked)"),
            ("inner_search_share", 0 < self.inner_search_share < 1, "must be in (0, 1)"),
            ("inner_level_fraction", 0 < self.inner_level_fraction <= 1, "must be in (0, 1]"),
            ("quadratic_inner_level_fraction", 0 < self.quadratic_inner_level_fraction <= 1, "must be in (0, 1]"),
            ("face_search_share", 0 < self.face_search_share < 0.2, "must be in (0, 0.2)"),
            ("boundary_search_share", 0 < self.boundary_search_share < 1 - self.inner_search_share,
             "must be in (0, 1 - inner_search_share)"),
            ("checkpoint_seconds", self.checkpoint_seconds > 0, "must be > 0"),
            ("split_error_share", self.split_error_share in ("quadratics", "all", "none"),
             "must be 'quadratics', 'all' or 'none'"),
            ("sample_states", self.sample_states >= 1, "must be >= 1"),
            ("check_samples", self.check_samples >= 0, "must be >= 0"),
            ("funnel_box_multiple", self.funnel_box_multiple > 0.05, "must be > 0.05"),
            ("funnel_margin", self.funnel_margin > 0, "must be > 0"),
            ("funnel_samples", self.funnel_samples >= 1, "must be >= 1"),
            ("funnel_rounds", self.funnel_rounds >= 1, "must be >= 1"),
            ("funnel_check_samples", self.funnel_check_samples >= 1, "must be >= 1"),
            ("funnel_refutations", int(self.funnel_refutations) == self.funnel_refutations
             and self.funnel_refutations >= 0, "must be an integer >= 0"),
            ("funnel_refutation_neighbours", self.funnel_refutation_neighbours >= 0, "must be >= 0"),
            ("quartic_box", self.quartic_box > 0, "must be > 0"),
            ("quartic_surrogate_degree", int(self.quartic_surrogate_degree) == self.quartic_surrogate_degree
             and 1 <= self.quartic_surrogate_degree <= 3, "must be 1, 2 or 3"),
            ("quartic_margin", self.quartic_margin > 0, "must be > 0"),
            ("quartic_trig_order", self.quartic_trig_order in (1, 3), "must be 1 or 3"),
            ("quartic_time_limit", self.quartic_time_limit >= 0, "must be >= 0 seconds (0: no limit)"),
            ("quartic_solver", self.quartic_solver in ("clarabel", "csdp"), "must be 'clarabel' or 'csdp'"),
            ("jacobian_boxes", int(self.jacobian_boxes) == self.jacobian_boxes and self.jacobian_boxes >= 0,
             "must be an integer >= 0 (0: no Jacobian funnel)"),
            ("jacobian_decay_fraction", 0 < self.jacobian_decay_fraction < 1, "must be in (0, 1)"),
        ])


