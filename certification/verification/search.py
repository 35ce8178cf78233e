"""The branch and bound behind (a)-(c) for one candidate (see the package docstring)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.lyapunov import closed_loop_jacobian, growth_rates
from certification.verification.enclosures import DTYPE
from certification.verification.graph import BOXES_BOUNDED, CandidateGraph, ClosedLoopBounds, _evaluate_np
from certification.verification.settings import CHECKPOINT_FORMAT, VerificationSettings
from controllers.files import atomic_torch_save, safe_torch_load
from controllers.policy import PolicyNetwork
from controllers.training_loop import progress_bar, retain_freed_memory
from landers.errors import InputError
from landers.spec import LanderSpec, LandingTolerances


U_ROUND = 2.0 ** -53


class BudgetClock:
    """The clock every budget of the search reads [s]: wall time, or, with
    ``boxes_per_second`` set (VerificationSettings.boxes_per_minute), the boxes bounded
    so far divided by that rate, so that the same budget does the same work, and proves
    the same levels, on a busy machine and an idle one. Wall time then only guards: past
    ``guard_seconds`` of it the clock jumps 10^9 s ahead (every budget ends) and
    ``guard_fired`` says so."""

    def __init__(self):
        self.boxes_per_second = 0.0
        self.guard_seconds = math.inf
        self.guard_fired = False
        self._wall_start = time.perf_counter()

    def set(self, boxes_per_second: float, guard_seconds: float = math.inf) -> None:
        self.boxes_per_second, self.guard_seconds = float(boxes_per_second), float(guard_seconds)
        self.guard_fired, self._wall_start = False, time.perf_counter()

    def counting(self, settings: VerificationSettings, seconds: float):
        """A context in which this clock counts boxes when ``settings.boxes_per_minute``
        asks for it (guarded at wall_guard_factor x ``seconds``); inside an enclosing
        context (verify_lander's) it changes nothing."""
        import contextlib

        @contextlib.contextmanager
        def ctx():
            if self.boxes_per_second or not settings.boxes_per_minute:
                yield self
                return
            self.set(settings.boxes_per_minute / 60.0, settings.wall_guard_factor * seconds)
            try:
                yield self
            finally:
                self.set(0.0)
        return ctx()

    def now(self) -> float:
        if not self.boxes_per_second:
            return time.perf_counter()
        if time.perf_counter() - self._wall_start > self.guard_seconds:
            self.guard_fired = True
        # Once the guard fires every budget reads as spent (a finite offset: the
        # records' seconds stay numbers, and wall_guard_fired says why).
        return BOXES_BOUNDED[0] / self.boxes_per_second + (1e9 if self.guard_fired else 0.0)


CLOCK = BudgetClock()


def widened(c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """A half-width for the centre ``c`` computed in float64 from a box whose exact centre
    lies within u (|c| + r) of it: r widened by 4 u (|c| + r), so that [c - r', c + r']
    holds the exact box (and a box cut in two leaves no ulp-wide gap between its halves)."""
    return r + 4.0 * U_ROUND * (np.abs(c) + r) + 1e-300


def box_from_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres, half-widths) of boxes that hold [lo, hi] exactly, whatever the rounding."""
    c = 0.5 * (lo + hi)
    return c, widened(c, 0.5 * (hi - lo))


def bounds_from_box(c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) with [lo, hi] holding the exact box [c - r, c + r] (rounded outwards)."""
    return np.nextafter(c - r, -np.inf), np.nextafter(c + r, np.inf)


THIN_SPLIT_RATIO = 0.05
"""A box is not split along a coordinate narrower than this share of its widest one [-];
it is split along the widest instead (see _split_dims)."""


def _split_dims(score: np.ndarray, zr: np.ndarray) -> np.ndarray:
    """The coordinate each box [B, d] is split along: the largest ``score``
    (ClosedLoopBounds.split_score), unless that coordinate is already thinner than
    THIN_SPLIT_RATIO x the box's widest, and then the widest. A score that reads only
    V_dot's sensitivity to the box's own coordinates misses the relaxation's error terms:
    where the thrust saturates over a box, its clip keeps none of a coordinate's
    dependence, which moves into those terms, and that coordinate's sensitivity is near 0
    however wide the box is there. Split by the sensitivity alone, such a box was halved
    again and again along coordinates already 10^-8 of its width, and its bound never
    closed (a search's level then stays where it is for millions of boxes). The NNLF's
    score is that sensitivity, so the guard matters there; the quadratics' score also
    shares the error by width. Where each box is split never bears on soundness, only on
    how soon a box closes. benchmarks/split_rule.py measures the levels it reaches."""
    dims = np.argmax(score, 1)
    rows = np.arange(len(dims))
    widest = np.argmax(zr, 1)
    thin = zr[rows, dims] < THIN_SPLIT_RATIO * zr[rows, widest]
    return np.where(thin, widest, dims)


def _split(zc: np.ndarray, zr: np.ndarray, dims: np.ndarray):
    """Each box halved along its dimension ``dims``: children (2B, d) whose union holds
    the box exactly (the rounded children's centres get widened half-widths)."""
    idx = np.arange(len(zc))
    r = zr.copy()
    r[idx, dims] *= 0.5
    c1, c2 = zc.copy(), zc.copy()
    c1[idx, dims] -= r[idx, dims]
    c2[idx, dims] += r[idx, dims]
    r1, r2 = r.copy(), r.copy()
    r1[idx, dims] = widened(c1[idx, dims], r[idx, dims])
    r2[idx, dims] = widened(c2[idx, dims], r[idx, dims])
    return np.concatenate([c1, c2]), np.concatenate([r1, r2])


def minimum_of_v(bounds: ClosedLoopBounds, lower: np.ndarray, upper: np.ndarray, seconds: float,
                 relative_gap: float = 1e-3, chunk: int = 1024, stop_above: float = math.inf) -> dict:
    """A sound lower bound of min V over the union of the state boxes [lower_i, upper_i]
    (best-first branch and bound on V's lower bound, in state coordinates; a split halves
    the side that is longest in whitened units). It stops at the time limit, when the
    bound is within ``relative_gap`` of the least V seen, or once the bound exceeds
    ``stop_above`` (all a caller needing V > stop_above asks). Returns {"lower": the bound,
    "upper_sample": the least V seen at a box centre, "boxes", "seconds", "converged"}."""
    scale = np.abs(torch.linalg.inv(bounds.T).numpy()).sum(0)  # whitened length per state unit
    c_q, r_q = box_from_bounds(lower, upper)
    lo_q = _lower_or_minus_inf(_evaluate_np(bounds, c_q, r_q, "V_lo", chunk, in_state_coordinates=True)["V_lo"])
    best = float(bounds.true_value(c_q).min())
    start, boxes = CLOCK.now(), len(c_q)
    while (len(lo_q) and CLOCK.now() - start < seconds and best - lo_q.min() > relative_gap * abs(best)
           and lo_q.min() <= stop_above):
        k = min(chunk // 2, len(lo_q))
        sel = np.argpartition(lo_q, k - 1)[:k]
        keep = np.ones(len(lo_q), bool)
        keep[sel] = False
        cc, cr = _split(c_q[sel], r_q[sel], np.argmax(r_q[sel] * scale, axis=1))
        lo_c = _lower_or_minus_inf(_evaluate_np(bounds, cc, cr, "V_lo", chunk, in_state_coordinates=True)["V_lo"])
        boxes += len(cc)
        best = min(best, float(bounds.true_value(cc).min()))
        lo_q, c_q, r_q = np.concatenate([lo_q[keep], lo_c]), np.concatenate([c_q[keep], cc]), np.concatenate([r_q[keep], cr])
        live = lo_q <= best  # a box whose lower bound exceeds a value seen cannot hold the minimum
        lo_q, c_q, r_q = lo_q[live], c_q[live], r_q[live]
    lower_bound = min(float(lo_q.min()), best) if len(lo_q) else best
    return {"lower": lower_bound, "upper_sample": best, "boxes": boxes, "seconds": CLOCK.now() - start,
            "converged": bool(best - lower_bound <= relative_gap * abs(best) or lower_bound > stop_above)}


def _lower_or_minus_inf(lo: np.ndarray) -> np.ndarray:
    """Lower bounds with NaN (an enclosure that failed) read as -inf: such a box proves
    nothing, and a minimum over it is unknown."""
    return np.where(np.isnan(lo), -np.inf, lo)


def v_at_most(bounds: ClosedLoopBounds, lower: np.ndarray, upper: np.ndarray, level: float, seconds: float,
              chunk: int = 1024) -> Optional[bool]:
    """Whether V <= level on the whole state box [lower, upper]: True proved by bounds,
    False refuted by a state, None undecided within ``seconds``."""
    scale = np.abs(torch.linalg.inv(bounds.T).numpy()).sum(0)
    c_q, r_q = box_from_bounds(lower[None], upper[None])
    start = CLOCK.now()
    while len(c_q):
        if CLOCK.now() - start > seconds:
            return None
        take = min(len(c_q), chunk // 2)
        cc, cr, c_q, r_q = c_q[:take], r_q[:take], c_q[take:], r_q[take:]
        if bounds.true_value(cc).max() > level:
            return False
        # Proved only where the bound says so: a NaN bound keeps the box open.
        open_ = ~(_evaluate_np(bounds, cc, cr, "V_hi", chunk, in_state_coordinates=True)["V_hi"] <= level)
        if open_.any():
            sc, sr = _split(cc[open_], cr[open_], np.argmax(cr[open_] * scale, axis=1))
            c_q, r_q = np.concatenate([c_q, sc]), np.concatenate([r_q, sr])
    return True


def _tolerance_box(problem: "CandidateProblem") -> tuple[np.ndarray, np.ndarray]:
    """The box inscribed in the landing tolerances, cut to the domain (the tilt rate,
    which the tolerances leave free, spans D)."""
    t_lo, t_hi = problem.tolerances.inscribed_box(problem.spec)
    return np.maximum(t_lo, problem.domain_lower), np.minimum(t_hi, problem.domain_upper)


def _faces(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces of a box as degenerate boxes (lower, upper) [2n, n]."""
    los, his = [], []
    for i in range(len(lower)):
        for v in (lower[i], upper[i]):
            lo, hi = lower.copy(), upper.copy()
            lo[i] = hi[i] = v
            los.append(lo)
            his.append(hi)
    return np.array(los), np.array(his)


@dataclasses.dataclass
class _Search:
    """The main branch and bound's state (what a checkpoint holds)."""

    zc: np.ndarray
    zr: np.ndarray
    floor: np.ndarray  # per box, the least V an unproved state in it may have (see _floors)
    dims: np.ndarray
    aside_zc: np.ndarray  # boxes set aside: neither proved nor needed at this round's level
    aside_zr: np.ndarray  # (above its level cap, or outside its box); the next round starts from them
    level_cap: float
    counterexample: Optional[dict]
    boxes: int
    verified: int
    seconds: float
    bins: np.ndarray  # worst proved V_dot per level bin (-inf: none yet)
    vd_max_verified: float


def _image_half_widths(T, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Half-widths of the box [-h, h] of branching coordinates z (x = T z) that holds the
    image of the state box [lower, upper]."""
    return np.abs(torch.linalg.inv(torch.as_tensor(T)).numpy()) @ np.maximum(np.abs(lower), np.abs(upper))


def _in_prior(ev: dict, prior: Optional[dict]) -> np.ndarray:
    """Which boxes of ``ev`` (with x_lo, x_hi) lie inside the earlier round's box."""
    if prior is None:
        return np.zeros(len(ev["x_lo"]), bool)
    return np.all((ev["x_lo"] >= np.asarray(prior["domain_lower"]))
                  & (ev["x_hi"] <= np.asarray(prior["domain_upper"])), 1)


def _floors(v_lo: np.ndarray, inside: np.ndarray, prior: Optional[dict]) -> np.ndarray:
    """Per box, the least V that a state in it not covered by a proof may have: V's lower
    bound ``v_lo``, raised to the earlier round's level for a box ``inside`` that round's
    box (``prior``; see _in_prior), since that round proved every state there with
    rho <= V < its level. Sound for the same reason as the search's rule that drops a box
    inside the prior box with V <= that level; it lets a round the budget cuts short
    still prove a level above the earlier round's."""
    v_lo = _lower_or_minus_inf(v_lo)  # fail closed: a NaN floor would never reach the queue's front
    return v_lo if prior is None else np.where(inside, np.maximum(v_lo, prior["level"]), v_lo)


def _beyond(zc: np.ndarray, zr: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The parts of the boxes zc +- zr that lie outside the box [-half, half], as boxes
    (centres, half-widths): a box inside it is dropped, one outside it kept, and one
    across its faces cut, one dimension at a time, into the slabs beyond each face
    (at most two per dimension), which together with its part inside cover it."""
    lo, hi = bounds_from_box(zc, zr)
    pieces_lo, pieces_hi = [], []
    for i in range(zc.shape[1]):
        for below in (True, False):
            part = lo[:, i] < -half[i] if below else hi[:, i] > half[i]
            p_lo, p_hi = lo[part].copy(), hi[part].copy()
            if below:
                p_hi[:, i] = np.minimum(p_hi[:, i], -half[i])
            else:
                p_lo[:, i] = np.maximum(p_lo[:, i], half[i])
            pieces_lo.append(p_lo)
            pieces_hi.append(p_hi)
        # What is left of each box lies within the cut box along dimensions 0..i.
        lo[:, i], hi[:, i] = np.maximum(lo[:, i], -half[i]), np.minimum(hi[:, i], half[i])
        live = lo[:, i] < hi[:, i]
        lo, hi = lo[live], hi[live]
    p_lo, p_hi = np.concatenate(pieces_lo), np.concatenate(pieces_hi)
    return box_from_bounds(p_lo, p_hi)


def _time_bins(rho: float, aim: float, count: int = 64) -> np.ndarray:
    """A round's level bins: geometric from rho to its aim (at least 4 rho)."""
    return np.geomspace(rho, max(aim, rho * 4), count + 1)


def _rebin(edges: np.ndarray, worst: np.ndarray, new_edges: np.ndarray) -> np.ndarray:
    """The worst V_dot per bin of ``new_edges``: the largest of the old bins that overlap it
    (-inf where none does), so a bound carried over is never made smaller."""
    out = np.full(len(new_edges) - 1, -np.inf)
    for k in range(len(out)):
        touch = (edges[:-1] < new_edges[k + 1]) & (edges[1:] > new_edges[k])
        if touch.any():
            out[k] = float(worst[touch].max())
    return out


TIME_ROUNDING = 1.0 + 1e-12
"""The factor a time bound is raised by, for its float64 rounding (each operation's
relative error is 2^-53, far below it, for the 64 bins summed)."""


def reach_time(rho: float, c: float, edges: np.ndarray, worst: np.ndarray, rate: float = 0.0) -> float:
    """Seconds to go from level c to rho when V_dot + rate V <= worst[k] < 0 on each level
    bin [a, b] (rate [1/s] >= 0): V then falls through the bin within
    ln((rate b - w) / (rate a - w)) / rate, (b - a) / -w at rate 0. The sum is raised by
    TIME_ROUNDING, which covers its float64 rounding (a few ulps per bin)."""
    total = 0.0
    for k in range(len(worst)):
        a, b = max(edges[k], rho), min(edges[k + 1], c)
        if b <= a:
            continue
        w = worst[k]
        if not w < 0:
            return math.inf
        total += (b - a) / -w if rate <= 0 else math.log1p(rate * (b - a) / (rate * a - w)) / rate
    return total * TIME_ROUNDING


def simple_reach_time(rho: float, c: float, delta: float, rate: float = 0.0) -> float:
    """Seconds from level c to rho when V_dot <= -rate V - delta everywhere between them:
    ln((rate c + delta) / (rate rho + delta)) / rate, (c - rho) / delta at rate 0."""
    if rate <= 0:
        return (c - rho) / delta * TIME_ROUNDING
    return math.log1p(rate * (c - rho) / (rate * rho + delta)) / rate * TIME_ROUNDING


def _branching_map(graph: CandidateGraph, policy: PolicyNetwork, spec: LanderSpec) -> tuple[torch.Tensor, float]:
    """(T, gamma): the branching coordinates x = T z, and the candidate's local growth
    rate gamma [1/s] (V_dot <= gamma V on the linearisation at the target).

    For a quadratic candidate, z = R^T L^T x with Q = L L^T and R the eigenvectors of
    L^-1 (Q A + A^T Q) L^-T: then V = |z|^2 exactly and, on the linearisation, V_dot =
    sum_k rate_k z_k^2, so both forms are diagonal in z and their bounds nearly exact,
    however thin the ellipsoids. For the NNLF, whose bounds far from the target are loose,
    z = diag(Q)^(1/2) x only rescales the states: a box in z is then a box in x, and one
    that misses D is seen to miss it (a rotated box's interval hull often is not); the
    dual bound of the quadratic forms takes care of their cross terms."""
    rates, R, L = growth_rates(graph.Q, closed_loop_jacobian(policy, spec).to(DTYPE))
    if graph.kind in ("quadratic", "polynomial"):  # a quartic: the rotation of its quadratic part
        return torch.linalg.inv(L.T) @ R, float(rates[-1])
    return torch.diag(1.0 / torch.sqrt(torch.diagonal(graph.Q))), float(rates[-1])



@dataclasses.dataclass
class CandidateProblem:
    """Everything one verification needs, named."""

    name: str
    candidate: object
    policy: PolicyNetwork
    spec: LanderSpec
    domain_lower: np.ndarray
    domain_upper: np.ndarray
    tolerances: LandingTolerances


def _key(problem: CandidateProblem, settings: VerificationSettings) -> str:
    h = hashlib.sha256()
    for t in list(problem.candidate.state_dict().values()) + list(problem.policy.state_dict().values()):
        h.update(t.detach().cpu().double().numpy().tobytes())
    h.update(np.concatenate([problem.domain_lower, problem.domain_upper]).tobytes())
    h.update(repr((problem.name, problem.spec.name, dataclasses.asdict(problem.tolerances), settings.delta_fraction,
                   settings.inner_search_share, settings.batch_boxes, settings.seed,
                   settings.inner_level_fraction, settings.quadratic_inner_level_fraction,
                   settings.boxes_per_minute) + ((settings.rate_fraction,) if settings.rate_fraction else ())).encode())
    return h.hexdigest()[:20]


def verify_candidate(problem: CandidateProblem, settings: VerificationSettings, budget_seconds: float,
                     checkpoint: Optional[Path] = None, progress: bool = True,
                     log: Callable[[str], None] = lambda m: None, scheduler: Optional[str] = None,
                     device=None) -> dict:
    """Proves (a)-(c) for the largest level c it reaches within ``budget_seconds``.

    The search runs in rounds of growing ambition: round k aims at the level
    target_k = rho 4^(k+1) inside the box D_k = t_k D, the smallest scaling of D whose
    faces keep V above 2 target_k (sampled, then searched by branch and bound), so that a
    small set is not searched for over all of D, where V's bounds are loose. rho is
    ``settings.inner_level_fraction`` of the largest inner level (c) allows for the NNLF
    (``quadratic_inner_level_fraction`` for a quadratic). A round that
    covers its shell hands on to the next what it proved (every state of D_k with
    rho <= V < target_k, and the worst V_dot per level) and the boxes it set aside (those
    above its level cap, or outside D_k), so round k + 1 starts from those and from the
    parts of its own tiles beyond D_k's image (_beyond), and does not tile and split
    again what round k covered. A round the budget cuts short still proves the least floor left
    in its queue (see _floors). The result is the largest level proved, with the box it
    was proved in. A
    checkpoint of the current round's queue is written every ``settings.checkpoint_seconds``
    and at the end; a rerun with the same problem and a larger budget continues from it.

    Returns the ``verification.<candidate>`` record of report.json (see the module
    docstring and the README for each field). Boxes are bounded on ``settings.processes``
    local processes, or with ``scheduler`` (a Dask scheduler's address) on this process
    and the cluster's worker threads; ``device`` is where its sampled values are computed
    (ClosedLoopBounds' ``sample_device``). Freed memory is kept in this process's heap
    from here on (controllers.training_loop.retain_freed_memory)."""
    with CLOCK.counting(settings, budget_seconds):
        return _verify_candidate(problem, settings, budget_seconds, checkpoint, progress, log, scheduler, device)


def _verify_candidate(problem, settings, budget_seconds, checkpoint, progress, log, scheduler, device) -> dict:
    spec, pol = problem.spec, problem.policy
    start = CLOCK.now()
    retain_freed_memory()
    graph = CandidateGraph(problem.candidate)
    T, gamma = _branching_map(graph, pol, spec)
    bounds = ClosedLoopBounds(graph, pol, spec, T, sample_device=device, split_error_share=settings.split_error_share)
    bounds.start_pool(settings.processes or torch.get_num_threads(), scheduler)
    try:
        D_lo, D_hi = problem.domain_lower.astype(float), problem.domain_upper.astype(float)
        record = {"candidate": problem.name, "sound": False, "level": 0.0, "full_domain_lower": D_lo.tolist(),
                  "full_domain_upper": D_hi.tolist(), "domain_lower": D_lo.tolist(), "domain_upper": D_hi.tolist(),
                  "budget_seconds": float(budget_seconds), "growth_rate": gamma,
                  "tolerances": dataclasses.asdict(problem.tolerances)}
        key = _key(problem, settings)
        state = _load_checkpoint(checkpoint, key)
        # The seconds a checkpoint brings were spent in an earlier call: the record says so,
        # so that verify_lander charges them to the candidates' shared budget, and a resumed
        # verification splits its budget as an uninterrupted one does.
        record["resumed_seconds"] = float(state["seconds"]) if state is not None else 0.0
        if state is not None:
            log(f"{problem.name}: resuming round {state['round']} after {state['seconds']:.0f} s")
        else:
            # (c): rho below min V over the faces of the tolerance box T inscribed in the landing
            # tolerances (inside D). The search drops a box with V < rho only when it lies
            # inside T: a box with V < rho everywhere cannot cross T's faces.
            t_lo, t_hi = _tolerance_box(problem)
            inner = minimum_of_v(bounds, *_faces(t_lo, t_hi), settings.inner_search_share * budget_seconds)
            share = settings.inner_level_fraction if graph.kind == "nnlf" else settings.quadratic_inner_level_fraction
            rho = share * inner["lower"] * (1 - 1e-9)
            state = {"rho": rho, "inner": inner, "prior": None, "delta": settings.delta_fraction * max(-gamma, 0.0) * max(rho, 0.0),
                     "rate": settings.rate_fraction * max(-gamma, 0.0),
                     "round": 0, "best": None, "search": None, "scale": None, "target": None, "boxes": 0,
                     "seconds": CLOCK.now() - start}
        rho, delta, rate = state["rho"], state["delta"], state.get("rate", 0.0)
        record.update({"inner_level": float(rho), "delta": float(delta), "decay_rate": float(rate),
                       "inner_search": state["inner"]})
        if not (rho > 0 and delta > 0):
            why = ("the candidate grows near the target (local growth rate >= 0), so no margin delta > 0 exists there"
                   if gamma >= 0 else "no positive inner level inside the landing tolerances")
            record.update({"reason": why, "boxes": int(state["inner"]["boxes"]), "seconds": CLOCK.now() - start,
                           "inner_within_tolerance": bool(rho > 0)})
            return record
        base = state["seconds"]
        clock = CLOCK.now()

        def left() -> float:
            return budget_seconds - base - (CLOCK.now() - clock)

        reserve = settings.boundary_search_share * budget_seconds
        while left() > reserve:
            if state["search"] is None:  # a new round
                target = rho * 4.0 ** (state["round"] + 1)
                scale, c_sample = _domain_scale(bounds, D_lo, D_hi, 2 * target, settings.seed,
                                                settings.face_search_share * budget_seconds)
                if state["scale"] is not None and scale <= state["scale"] and c_sample <= state["target"]:
                    break  # nothing larger to aim at: D itself caps the level
                sub = _scaled(problem, scale)
                z_half = _image_half_widths(T, sub.domain_lower, sub.domain_upper)
                zc, zr = _shell_partition(bounds, sub, rho, z_half)
                prior = state["prior"]
                if prior is not None:
                    # What the last round tiled, its image box, is known: proved, or in a box
                    # it set aside. This round bounds those boxes and the parts of its own
                    # tiles that lie beyond that box.
                    zc, zr = _beyond(zc, zr, _image_half_widths(T, np.array(prior["domain_lower"]),
                                                                np.array(prior["domain_upper"])))
                    aside_zc, aside_zr = state.pop("aside")
                    zc, zr = np.concatenate([aside_zc, zc]), np.concatenate([aside_zr, zr])
                edges = _time_bins(rho, min(target, c_sample))
                bins = (np.full(64, -np.inf) if prior is None else
                        _rebin(np.array(prior["edges"]), np.array(prior["bins"]), edges))
                search = _Search(zc, zr, np.zeros(len(zc)), np.zeros(len(zc), int), np.zeros((0, len(z_half))),
                                 np.zeros((0, len(z_half))), min(target, c_sample), None, 0,
                                 0 if prior is None else prior["verified"], 0.0, bins,
                                 -np.inf if prior is None else prior["vd_max_verified"])
                ev = _evaluate_np(bounds, zc, zr, True, settings.bound_chunk, rho, delta, rate=rate)
                search.floor = _floors(ev["V_lo"], _in_prior(ev, prior), prior)
                search.dims = _split_dims(ev["score"], zr)
                search.boxes = len(zc)
                state.update({"search": search, "scale": scale, "target": min(target, c_sample), "c_sample": c_sample})
            sub = _scaled(problem, state["scale"])
            search = state["search"]
            edges = _time_bins(rho, state["target"])
            _branch_and_bound(bounds, search, sub, settings, rho, delta, edges, left() - reserve, checkpoint, key,
                              state, progress, rate)
            c_cert = min(search.level_cap, float(search.floor.min()) if len(search.floor) else search.level_cap)
            done = bool(len(search.floor) == 0 or search.floor.min() >= search.level_cap)
            # (a) for the level reached: V > c on every face of this round's box.
            boundary = minimum_of_v(bounds, *_faces(sub.domain_lower, sub.domain_upper), max(reserve, 0.5 * left()),
                                    stop_above=c_cert)
            c = min(c_cert, boundary["lower"]) * (1 - 1e-9)
            state["boxes"] += search.boxes + boundary["boxes"]
            if c > rho and (state["best"] is None or c > state["best"]["level"]):
                state["best"] = {
                    "level": float(c), "scale": float(state["scale"]), "domain_lower": sub.domain_lower.tolist(),
                    "domain_upper": sub.domain_upper.tolist(), "boundary_level": float(boundary["lower"]),
                    "verified_boxes": int(search.verified), "counterexample": search.counterexample,
                    "reach_time_simple": float(simple_reach_time(rho, c, delta, rate)),
                    "reach_time_bound": float(reach_time(rho, c, edges, search.bins, rate)), "round": int(state["round"]),
                    "converged": done, "time_bins": {"edges": edges.tolist(), "worst_vdot": search.bins.tolist()}}
            if search.counterexample is not None:
                state["counterexample"] = search.counterexample
            log(f"{problem.name}: round {state['round']} aimed at {state['target']:.3g} in {state['scale']:.3g} D, "
                f"{'covered' if done else 'not covered'} ({search.boxes} boxes), (a) holds to {boundary['lower']:.3g}; "
                f"{base + CLOCK.now() - clock:.0f} s so far")
            if not done or search.counterexample is not None:
                break  # the round fell short of its aim: a larger one would too
            # Every state of this round's box with rho <= V < c_cert lies in a proved box:
            # the next round takes that as known (with the worst V_dot per level bin) and
            # searches only the rest, in a larger box, for a 4-fold level. The level c of
            # this round may be lower (capped by (a) on this box's faces); the next round's
            # box is chosen for its own level, so (a) may hold there.
            state["prior"] = {"level": float(c_cert * (1 - 1e-9)), "domain_lower": sub.domain_lower.tolist(),
                              "domain_upper": sub.domain_upper.tolist(), "edges": edges.tolist(),
                              "bins": search.bins.tolist(), "verified": int(search.verified),
                              "vd_max_verified": float(search.vd_max_verified)}
            # The boxes left in the queue all lie at or above the round's level cap.
            state["aside"] = (np.concatenate([search.aside_zc, search.zc]), np.concatenate([search.aside_zr, search.zr]))
            state["round"] += 1
            state["search"] = None
        state["seconds"] = base + (CLOCK.now() - clock)
        if checkpoint is not None and state["search"] is not None:
            _save_checkpoint(checkpoint, key, state["search"], state)
        elif checkpoint is not None and Path(checkpoint).exists():
            # Ended between rounds: the file holds an earlier point of this search, and a
            # rerun resumed from it would prove a different level than this one did. A
            # rerun starts afresh instead, and repeats this result.
            Path(checkpoint).unlink()
        best = state["best"]
        record.update({"boxes": int(state["boxes"] + state["inner"]["boxes"]), "seconds": float(state["seconds"]),
                       "rounds": int(state["round"] + 1), "inner_within_tolerance": True,
                       "counterexample": state.get("counterexample")})
        if best is None:
            record["reason"] = "no level above the inner level was proved within the budget"
            return record
        record.update(best)
        record.update({"sound": True, "boxes_per_second": record["boxes"] / max(record["seconds"], 1e-9), "reason": None})
        return record

    finally:
        bounds.close_pool()

def _scaled(problem: "CandidateProblem", scale: float) -> "CandidateProblem":
    """The problem over D scaled by ``scale`` about the target."""
    return dataclasses.replace(problem, domain_lower=problem.domain_lower * scale,
                               domain_upper=problem.domain_upper * scale)


def _domain_scale(bounds: ClosedLoopBounds, D_lo: np.ndarray, D_hi: np.ndarray, level: float,
                  seed: int, seconds: float) -> tuple[float, float]:
    """(t, c): the smallest t in (0, 1] (to 2 %) with the least V found on the faces of t D
    at or above ``level`` (1 when none), and that least V at t.

    The bisection uses uniform samples of the faces. For a thin ellipsoid (a quadratic
    candidate with a condition number of 10^3) they miss the faces' minimum by a factor of
    several (the NNLF's small faces too, by 2.7 times), and the round's box would then sit
    too close to the level it aims at for (a) to hold there; so at the bisection's t a
    branch and bound on V's lower bound (``seconds`` each, up to four) looks for smaller
    values at the box centres it visits, and t grows (V scales as t^2 near the target)
    until none is found below ``level``. Neither is a proof; (a) is proved after the
    search."""
    seen = {}

    def sampled(t):  # the same draw for the same t: computed once
        if t not in seen:
            seen[t] = _least_sampled_on_faces(bounds, *_faces(D_lo * t, D_hi * t), seed, per_face=1024)
        return seen[t]

    if sampled(1.0) < level:
        return 1.0, sampled(1.0)
    lo, hi = 0.0, 1.0
    while hi - lo > 0.02 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if sampled(mid) >= level else (mid, hi)
    t, c = hi, sampled(hi)
    for _ in range(4):
        found = minimum_of_v(bounds, *_faces(D_lo * t, D_hi * t), seconds, relative_gap=1e-2, stop_above=level)
        c = min(c, found["upper_sample"])
        if c >= level or t >= 1.0:
            break
        t = min(1.0, 1.05 * t * math.sqrt(level / max(c, 1e-300)))
        c = sampled(t)
    return t, c


def _shell_partition(bounds: ClosedLoopBounds, problem: "CandidateProblem", rho: float, outer: np.ndarray):
    """The search's first boxes (centres, half-widths) in the branching coordinates: the
    shells between the cubes of half-width a 3^k and a 3^(k+1), each tiled by its 3^n - 1
    cubes of half-width a 3^k, out to the half-widths ``outer`` of D's image. The cube of half-width a around the
    target, the largest one the bounds show lies in {V < rho} inside the tolerance box, is
    left out: the search would otherwise spend its first hundred splits reaching it, and
    could not raise the level before."""
    n = problem.spec.num_states
    T_lo, T_hi = _tolerance_box(problem)
    a = math.sqrt(max(rho, 1e-300) / n)
    for _ in range(60):
        c0, r0 = np.zeros((1, n)), np.full((1, n), a)
        ev = _evaluate_np(bounds, c0, r0, False, 1)
        if ev["V_hi"][0] < rho and np.all(ev["x_lo"][0] > T_lo) and np.all(ev["x_hi"][0] < T_hi):
            break
        a *= 0.5
    else:
        a = 0.0
    offsets = np.array(np.meshgrid(*[[-2.0, 0.0, 2.0]] * n)).reshape(n, -1).T
    offsets = offsets[np.any(offsets != 0, 1)]
    centres, radii = [], []
    h = a if a > 0 else outer
    if a == 0:  # no inner cube: start from one box over everything
        return np.zeros((1, n)), outer[None].copy()
    while h < outer.max():
        c = offsets * h
        keep = np.all(np.abs(c) - h < outer, 1)  # boxes that reach D's image
        # Each box cut to the box [-outer, outer] that holds D's image: what is cut off
        # lies outside D, and a shell cube far wider than D in one coordinate (the
        # velocities, say) would otherwise cost the search most of its splits.
        lo, hi = np.maximum(c[keep] - h, -outer), np.minimum(c[keep] + h, outer)
        lo, hi = np.where(lo == -outer, lo, np.nextafter(lo, -np.inf)), np.where(hi == outer, hi, np.nextafter(hi, np.inf))
        centre, radius = box_from_bounds(lo, hi)
        centres.append(centre)
        radii.append(radius)
        h *= 3.0
    return np.concatenate(centres), np.concatenate(radii)


def _least_sampled_on_faces(bounds: ClosedLoopBounds, f_lo: np.ndarray, f_hi: np.ndarray, seed: int,
                            per_face: int = 4096) -> float:
    """The least V at uniform samples of the faces: an upper bound of min V over them."""
    rng = np.random.default_rng([seed, 5])
    x = np.concatenate([rng.uniform(lo, hi, (per_face, len(lo))) for lo, hi in zip(f_lo, f_hi)])
    return float(bounds.true_value(x).min())


def _branch_and_bound(bounds: ClosedLoopBounds, s: _Search, problem: CandidateProblem,
                      settings: VerificationSettings, rho: float, delta: float, edges: np.ndarray,
                      seconds: float, checkpoint: Optional[Path], key: str, fixed: dict, progress: bool,
                      rate: float = 0.0) -> None:
    """Best-first on V's lower bound until the queue holds nothing below the level cap or
    the time is up; updates ``s`` in place. A box is proved when V_dot + rate V <= -delta
    on it (``rate`` [1/s], 0: V_dot <= -delta); the level bins hold that bound's worst."""
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    T_lo, T_hi = _tolerance_box(problem)
    # D's image in the branching coordinates lies in this box: a box beyond it misses D,
    # which the state-space interval of a rotated box cannot always tell.
    z_reach = _image_half_widths(bounds.T, D_lo, D_hi)
    start = CLOCK.now()
    base_seconds = s.seconds
    last_save = start
    K = settings.batch_boxes
    prior = fixed.get("prior")
    with progress_bar(max(int(seconds), 1), f"verify {problem.name}", progress, unit="s") as bar:
        while len(s.floor) and CLOCK.now() - start < seconds:
            if s.floor.min() >= s.level_cap:
                break
            k = min(K, len(s.floor))
            sel = np.argpartition(s.floor, k - 1)[:k] if k < len(s.floor) else np.arange(len(s.floor))
            keep = np.ones(len(s.floor), bool)
            keep[sel] = False
            cc, cr = _split(s.zc[sel], s.zr[sel], s.dims[sel])
            ev = _evaluate_np(bounds, cc, cr, True, settings.bound_chunk, rho, delta, rate=rate)
            s.boxes += len(cc)
            outside_d = (np.any(ev["x_hi"] < D_lo, 1) | np.any(ev["x_lo"] > D_hi, 1)
                         | np.any(np.abs(cc) - cr > z_reach, 1))
            above = ev["V_lo"] > s.level_cap
            inner = (ev["V_hi"] < rho) & np.all((ev["x_lo"] > T_lo) & (ev["x_hi"] < T_hi), 1)
            proved = ev["Vd_hi"] <= -delta
            in_prior = _in_prior(ev, prior)
            known = inner | proved
            if prior is not None:  # proved by an earlier round: in its box, below its level
                known |= in_prior & (ev["V_hi"] <= prior["level"])
            aside = (outside_d | above) & ~known  # a later round, in a larger box or at a higher level, needs them
            done = known | aside
            # Level bins: the worst proved V_dot over each level the proved boxes touch.
            pv = proved & ~outside_d & ~inner & ~above
            if pv.any():
                first = np.searchsorted(edges, np.maximum(ev["V_lo"][pv], rho), side="right") - 1
                last = np.searchsorted(edges, np.minimum(ev["V_hi"][pv], edges[-1]), side="left")
                worst = ev["Vd_hi"][pv]
                for k in range(len(s.bins)):
                    touch = (first <= k) & (last > k)
                    if touch.any():
                        s.bins[k] = max(s.bins[k], float(worst[touch].max()))
                s.verified += int(pv.sum())
                s.vd_max_verified = max(s.vd_max_verified, float(worst.max()))
            # Refutation at the centres of the boxes left open.
            open_ = ~done
            if open_.any():
                xc = cc[open_] @ bounds.T.numpy().T
                in_d = np.all((xc >= D_lo) & (xc <= D_hi), 1)
                v, vd = bounds.true_values(xc)
                bad = in_d & (v >= rho) & (v <= s.level_cap) & (vd + rate * v > -delta)
                if bad.any():
                    i = int(np.argmin(np.where(bad, v, np.inf)))
                    s.level_cap = float(v[i])
                    s.counterexample = {"state": xc[i].tolist(), "V": float(v[i]), "V_dot": float(vd[i])}
            s.zc = np.concatenate([s.zc[keep], cc[open_]])
            s.zr = np.concatenate([s.zr[keep], cr[open_]])
            s.floor = np.concatenate([s.floor[keep], _floors(ev["V_lo"], in_prior, prior)[open_]])
            s.dims = np.concatenate([s.dims[keep], _split_dims(ev["score"][open_], cr[open_])])
            below = s.floor < s.level_cap
            s.aside_zc = np.concatenate([s.aside_zc, cc[aside], s.zc[~below]])
            s.aside_zr = np.concatenate([s.aside_zr, cr[aside], s.zr[~below]])
            s.zc, s.zr, s.floor, s.dims = s.zc[below], s.zr[below], s.floor[below], s.dims[below]
            now = CLOCK.now()
            s.seconds = base_seconds + (now - start)
            level = min(s.level_cap, float(s.floor.min()) if len(s.floor) else s.level_cap)
            if int(now - start) > bar.n:  # one refresh a second
                bar.update(min(int(now - start), bar.total) - bar.n)
                bar.set_postfix(level=f"{level:.4g}", queue=len(s.floor), boxes=s.boxes)
            if checkpoint is not None and now - last_save > settings.checkpoint_seconds:
                _save_checkpoint(checkpoint, key, s, fixed)
                last_save = now
    s.seconds = base_seconds + (CLOCK.now() - start)
    if checkpoint is not None:
        _save_checkpoint(checkpoint, key, s, fixed)


def _save_checkpoint(path: Path, key: str, s: _Search, state: dict) -> None:
    """The current round's queue and the verification's state, atomically."""
    import json

    plain = {k: v for k, v in state.items() if k not in ("search", "aside")}
    atomic_torch_save({
        "format": CHECKPOINT_FORMAT, "key": key,
        "zc": torch.as_tensor(s.zc), "zr": torch.as_tensor(s.zr), "floor": torch.as_tensor(s.floor),
        "dims": torch.as_tensor(s.dims), "bins": torch.as_tensor(s.bins),
        "aside_zc": torch.as_tensor(s.aside_zc), "aside_zr": torch.as_tensor(s.aside_zr),
        "search": json.dumps({"level_cap": s.level_cap, "counterexample": s.counterexample, "boxes": s.boxes,
                              "verified": s.verified, "seconds": s.seconds, "vd_max_verified": s.vd_max_verified}),
        "state": json.dumps(plain),
    }, Path(path))


def _load_checkpoint(path: Optional[Path], key: str) -> Optional[dict]:
    """The verification's state with its current round's queue when the checkpoint belongs
    to this problem; None otherwise (a damaged or foreign file is ignored, then replaced)."""
    import json

    if path is None or not Path(path).exists():
        return None
    try:
        ck = safe_torch_load(path, CHECKPOINT_FORMAT)
    except InputError:
        return None
    if ck.get("key") != key:
        return None
    st = json.loads(ck["search"])
    state = json.loads(ck["state"])
    state["search"] = _Search(ck["zc"].numpy(), ck["zr"].numpy(), ck["floor"].numpy(), ck["dims"].numpy(),
                              ck["aside_zc"].numpy(), ck["aside_zr"].numpy(),
                              st["level_cap"], st["counterexample"], st["boxes"], st["verified"], st["seconds"],
                              ck["bins"].numpy(), st["vd_max_verified"])
    return state


