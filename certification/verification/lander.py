"""Every candidate of one lander: shares of the budget, the proved sets' sizes and their
sampled cross-check."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov, PolynomialLyapunov, QuadraticLyapunov
from certification.verification.candidates import funnel_quadratic, lyapunov_equation_P, sdp_candidate, sos_quartic
from certification.verification.graph import CandidateGraph, ClosedLoopBounds
from certification.verification.search import (CLOCK, CandidateProblem, _branching_map, _scaled, reach_time,
                                               simple_reach_time,
                                               v_at_most, verify_candidate)
from certification.verification.settings import VerificationSettings
from controllers.policy import PolicyNetwork
from landers.spec import LandingTolerances


def describe_verified_set(bounds: ClosedLoopBounds, problem: CandidateProblem, level: float,
                          settings: VerificationSettings, seconds: float) -> dict:
    """Sizes of {x in D : V(x) <= level} a reader can picture.

    ``box_fraction`` and ``xmc_mass`` are shares of independent samples (of the
    initial-condition box and of X_MC) that fall inside; they measure the set, they do
    not certify anything. ``inner_box_half_widths`` is proved: the largest box around
    the target, shaped like the initial-condition box, on which the bounds show V <= level."""
    spec = problem.spec
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    rng = np.random.default_rng(settings.seed)
    n = settings.sample_states
    out = {"size_samples": int(n)}
    for name, X in (("box_fraction", spec.sample_initial_states(rng, n)), ("xmc_mass", spec.sample_xmc(rng, n))):
        in_d = np.all((X >= D_lo) & (X <= D_hi), 1)
        v = np.concatenate([bounds.true_value(X[i:i + 65536]) for i in range(0, n, 65536)])
        out[name] = float(np.mean(in_d & (v <= level)))
    w = np.maximum(np.abs(spec.box_lower), np.abs(spec.box_upper))
    t_max = float(np.min(np.minimum(np.abs(D_lo), D_hi) / w))
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * spec.num_states)).reshape(spec.num_states, -1).T
    probe = np.concatenate([corners, rng.uniform(-1, 1, (4000, spec.num_states))])
    lo, hi = 0.0, t_max
    for _ in range(40):  # the largest factor whose probes stay below the level
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if bounds.true_value(probe * (mid * w)).max() <= level else (lo, mid)
    out["inner_box_half_widths"], out["inner_box_proved"] = None, False
    deadline = CLOCK.now() + seconds / 2
    for f in (1.0, 0.95, 0.9, 0.8, 0.65, 0.5, 0.35, 0.2, 0.1, 0.05):
        t = f * lo
        if t <= 0:
            break
        left = deadline - CLOCK.now()
        if left <= 0:
            break
        # A third of what is left: an undecided large box must not take the time of the
        # smaller ones after it, which are easier to prove.
        if v_at_most(bounds, -t * w, t * w, level, left / 3) is True:
            out["inner_box_half_widths"], out["inner_box_proved"] = (t * w).tolist(), True
            break
    out.update(tolerance_box_multiple(bounds, problem, level, seconds / 2, probe))
    return out


def tolerance_half_widths(spec, tolerances: LandingTolerances) -> np.ndarray:
    """The landing tolerances' inscribed box (half-widths, state units), with the tilt
    rate, which the tolerances leave free, bounded by the tilt tolerance's number in rad/s
    (our choice, stated in the report)."""
    _, hi = tolerances.inscribed_box(spec)
    hi = np.asarray(hi, float).copy()
    hi[~(np.abs(hi) < 1e300)] = tolerances.tilt  # the unbounded side is ±inf or ±DBL_MAX
    return hi


def tolerance_box_multiple(bounds: ClosedLoopBounds, problem: CandidateProblem, level: float, seconds: float,
                           probe: np.ndarray) -> dict:
    """The largest k tried with k x the tolerances' box proved inside {V <= level} (by
    an upper bound of V over the box, v_at_most): ``tolerance_box_multiple`` (0.0 when
    none is proved) and ``contains_tolerance_box`` (k >= 1 proved). The factors tried
    are the sampled estimate's (probes at the box's corners and inside) and fractions of
    it, largest first, and 1 itself."""
    h = tolerance_half_widths(problem.spec, problem.tolerances)
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    k_max = float(np.min(np.minimum(np.abs(D_lo), D_hi) / h))
    lo, hi = 0.0, k_max
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if bounds.true_value(probe * (mid * h)).max() <= level else (lo, mid)
    tried = sorted({f * lo for f in (1.0, 0.9, 0.75, 0.5, 0.25, 0.1)} | ({1.0} if lo >= 1.0 else set()), reverse=True)
    out = {"tolerance_box_half_widths": h.tolist(), "tolerance_box_multiple": 0.0, "contains_tolerance_box": False,
           "tolerance_box_sampled_multiple": lo}
    deadline = CLOCK.now() + seconds
    for k in tried:
        left = deadline - CLOCK.now()
        if k <= 0 or left <= 0:
            break
        if v_at_most(bounds, -k * h, k * h, level, left / 3) is True:
            out["tolerance_box_multiple"] = float(k)
            break
    if out["tolerance_box_multiple"] < 1.0 and lo >= 1.0 and deadline > CLOCK.now():
        out["contains_tolerance_box"] = v_at_most(bounds, -h, h, level, deadline - CLOCK.now()) is True
    else:
        out["contains_tolerance_box"] = out["tolerance_box_multiple"] >= 1.0
    return out



def verify_lander(policy: PolicyNetwork, nnlf: NeuralLyapunov, settings: VerificationSettings,
                  tolerances: LandingTolerances, domain_lower: np.ndarray, domain_upper: np.ndarray,
                  sdp_P: Optional[np.ndarray] = None, checkpoint_dir: Optional[Path] = None,
                  progress: bool = True, log: Callable[[str], None] = print,
                  scheduler: Optional[str] = None, device=None, terminal_S: Optional[np.ndarray] = None) -> dict:
    """{candidate: record} for the candidates in ``settings.candidates``.

    The candidates share ``settings.budget_minutes``: each, in the order quadratic_half,
    quadratic_sdp, quadratic_lyapunov, quadratic_lqr, quadratic_funnel, nnlf (cheapest
    first), gets an equal share of the
    time still left, so what a candidate does not need (one that grows near the target is
    refused in milliseconds) goes to those after it. Of a share, 10 % describes a proved
    set (describe_verified_set), the cross-check's expected time (check_seconds) is kept
    for sampled_check when it is at most CHECK_SHARE of the share (else the check runs
    past the budget), and the branch and bound gets the rest.
    Each record's ``sampled_check`` gives the check's seconds, the pilot's estimate of
    them and the seconds kept.

    Args:
        policy, nnlf: the trained policy and NNLF.
        tolerances: the landing tolerances the inner set must lie in.
        domain_lower, domain_upper: the box D [state units].
        sdp_P: the SOS stage's best quadratic on expert pairs (None: not available).
        terminal_S: the Riccati solution S of the terminal law the policy was trained to
            follow near the target (controllers.terminal_law; None: no terminal law), the
            ``quadratic_lqr`` candidate.
        checkpoint_dir: where each candidate's queue is checkpointed (None: nowhere).
        scheduler: a Dask scheduler's address to bound boxes on (None: local processes).
        device: where the sampled values run ("cpu", the default, or "cuda"): the
            search's refutation samples and the cross-check of each proved set; the
            bounds are computed on the CPU.
    """
    settings.validate()
    total = 60.0 * settings.budget_minutes
    by_boxes = settings.boxes_per_minute > 0
    with CLOCK.counting(settings, total):
        return _verify_lander(policy, nnlf, settings, tolerances, domain_lower, domain_upper, sdp_P, checkpoint_dir,
                              progress, log, scheduler, device, total, by_boxes, terminal_S)


def _verify_lander(policy, nnlf, settings, tolerances, domain_lower, domain_upper, sdp_P, checkpoint_dir, progress,
                   log, scheduler, device, total: float, by_boxes: bool, terminal_S=None) -> dict:
    spec = policy.spec
    clock = CLOCK.now()
    P_lyap = lyapunov_equation_P(policy)
    funnel = None  # the funnel quadratic's SDP runs in its turn, on its own share (below)
    made = {
        "nnlf": (nnlf, None),
        "quadratic_half": (QuadraticLyapunov(num_states=spec.num_states), None),
        "quadratic_lyapunov": (QuadraticLyapunov(P_lyap, spec.num_states) if P_lyap is not None else None,
                               "the closed loop's linearisation at hover is not Hurwitz"),
        "quadratic_funnel": (None, None),
        "sos_quartic": (None, None),
        "quadratic_sdp": (sdp_candidate(sdp_P, spec), "the SOS stage found no best quadratic (its SDP failed "
                                                       "or the stage did not run)"),
        "quadratic_lqr": (sdp_candidate(terminal_S, spec), "the policy was trained without a terminal law "
                                                           "(terminal_law.box_multiple: 0)"),
    }
    out = {}
    order = [c for c in ("quadratic_half", "quadratic_sdp", "quadratic_lyapunov", "quadratic_lqr", "quadratic_funnel",
                         "sos_quartic", "nnlf")
             if c in settings.candidates]
    program = None  # the last candidate program's output (funnel SDP or SOS quartic)
    resumed = 0.0  # seconds the candidates' checkpoints brought from an earlier call
    for i, name in enumerate(order):
        per = max(total - (CLOCK.now() - clock) - resumed, 0.0) / (len(order) - i)
        candidate, why_not = made[name]
        sdp_seconds = 0.0
        if name in _PROGRAMS:
            build, key, kind, _, _ = _PROGRAMS[name]
            t = CLOCK.now()
            program = build(policy, tolerance_half_widths(spec, tolerances), settings, log)
            candidate = kind(program[key], spec.num_states) if program[key] is not None else None
            why_not = program["reason"]
            sdp_seconds = CLOCK.now() - t  # wall time only: a box budget does not count the program
            if name == "quadratic_funnel":
                funnel = program
        if candidate is None:
            out[name] = {"candidate": name, "sound": False, "level": 0.0, "reason": why_not, "boxes": 0,
                         "contains_tolerance_box": False, "tolerance_box_multiple": 0.0,
                         "seconds": 0.0, "budget_seconds": per, "domain_lower": list(map(float, domain_lower)),
                         "domain_upper": list(map(float, domain_upper))}
            if name in _PROGRAMS:
                out[name].update(_program_record(name, program))
            continue
        problem = CandidateProblem(name, candidate, policy, spec, np.asarray(domain_lower, float),
                                   np.asarray(domain_upper, float), tolerances)
        ck = Path(checkpoint_dir) / f"verify_{name}.ckpt" if checkpoint_dir is not None else None
        size_share = 0.1
        graph = CandidateGraph(candidate)
        bounds = ClosedLoopBounds(graph, policy, spec, _branching_map(graph, policy, spec)[0], sample_device=device)
        # The cross-check of a proved set comes out of the candidate's share too, at the
        # time a pilot batch says it will take, when that is at most CHECK_SHARE of it.
        # When it is more (one torch thread, as beside another lander; a slow machine),
        # the search keeps the whole share, which it then needs, and the check runs past
        # the budget.
        expected = check_seconds(bounds, problem, settings.check_samples)
        # A box budget keeps nothing for the check (a wall-time estimate would make the
        # search's share depend on the machine's load): the check runs after it.
        reserve = expected if expected <= CHECK_SHARE * per and not by_boxes else 0.0
        wall = time.perf_counter()
        jacobian = None
        if isinstance(candidate, QuadraticLyapunov) and settings.jacobian_boxes > 0:
            # The second proof of a quadratic: from its Jacobian's bounds (jacobian.py). Its
            # boxes are its own count; with a wall-time budget its seconds come out of the share.
            t = time.perf_counter()
            jacobian = jacobian_funnel(bounds, candidate, problem, settings, progress)
            if not by_boxes:
                sdp_seconds += time.perf_counter() - t
            log(f"[{spec.name}] verify {name} by its Jacobian: "
                + (f"sound at {jacobian['level']:.4g}, {jacobian['tolerance_box_multiple']:.3g} x the tolerances' box, "
                   f"into them within {_fmt(jacobian.get('time_to_tolerances'))} s" if jacobian["sound"]
                   else f"not sound ({jacobian['reason']})") + f"; {jacobian['boxes']} boxes")
        search_share = per * (1 - size_share) - reserve - sdp_seconds
        rec = verify_candidate(problem, settings, search_share, ck, progress, log, scheduler, device)
        resumed += rec.get("resumed_seconds", 0.0)
        if name == "quadratic_funnel":
            # Counterexample-guided: a state the search found with V_dot > -delta goes back
            # into the SDP, and its new P is proved in what is left of the share. The
            # attempt kept is the one whose proved level is the largest multiple of its
            # own R (V <= R on the tolerances' box: level / R >= 1 would hold the box).
            def reach_of(r, f):
                return r["level"] / f["ratio"] if r["sound"] and f["ratio"] else 0.0

            best = (rec, candidate, problem, bounds, funnel)
            refuting, spent, tries = [], rec.get("seconds", 0.0), [_attempt(rec, funnel)]
            last = rec
            while (last.get("counterexample") is not None and len(refuting) < settings.funnel_refutations
                   and search_share - spent > 0):
                refuting.append(last["counterexample"]["state"])
                f2 = funnel_quadratic(policy, tolerance_half_widths(spec, tolerances), settings, log,
                                      refuting_states=np.array(refuting))
                if f2["P"] is None:
                    tries.append({"sound": False, "reason": f2["reason"]})
                    break
                c2 = QuadraticLyapunov(f2["P"], spec.num_states)
                p2 = dataclasses.replace(problem, candidate=c2)
                g2 = CandidateGraph(c2)
                b2 = ClosedLoopBounds(g2, policy, spec, _branching_map(g2, policy, spec)[0], sample_device=device)
                last = verify_candidate(p2, settings, search_share - spent, ck, progress, log, scheduler, device)
                resumed += last.get("resumed_seconds", 0.0)
                spent += last.get("seconds", 0.0)
                tries.append(_attempt(last, f2))
                if reach_of(last, f2) > reach_of(best[0], best[4]):
                    best = (last, c2, p2, b2, f2)
            rec, candidate, problem, bounds, funnel = best
            rec["funnel_attempts"] = tries
        if rec["sound"]:
            proved_in = _scaled(problem, rec["scale"])  # the box the set was proved in
            rec.update(describe_verified_set(bounds, proved_in, rec["level"], settings, per * size_share))
            t = time.perf_counter()
            rec["sampled_check"] = sampled_check(bounds, proved_in, rec["level"], rec["inner_level"],
                                                 settings.check_samples, settings.seed + 1, delta=rec["delta"],
                                                 rate=rec.get("decay_rate", 0.0))
            rec["sampled_check"].update({"seconds": time.perf_counter() - t, "seconds_expected": expected,
                                         "seconds_reserved": reserve})
        else:
            rec.update({"box_fraction": 0.0, "xmc_mass": 0.0, "inner_box_half_widths": None, "inner_box_proved": False,
                        "tolerance_box_multiple": 0.0, "contains_tolerance_box": False,
                        "tolerance_box_half_widths": tolerance_half_widths(spec, tolerances).tolist()})
        if isinstance(candidate, QuadraticLyapunov):
            rec["P"] = candidate.P.numpy().tolist()
        if name in _PROGRAMS:
            rec.update(_program_record(name, funnel if name == "quadratic_funnel" else program))
        if isinstance(candidate, PolynomialLyapunov):
            rec["M"] = candidate.M.numpy().tolist()
        if jacobian is not None:
            rec["jacobian"] = jacobian
        rec["landing_time_bound"] = landing_time_bound(rec, jacobian)
        rec["budget_seconds"] = per
        rec["budget_kind"] = f"boxes ({settings.boxes_per_minute} per budget minute)" if by_boxes else "wall time"
        rec["wall_seconds"] = time.perf_counter() - wall
        rec["wall_guard_fired"] = bool(CLOCK.guard_fired)
        out[name] = rec
        log(f"[{spec.name}] verify {name}: {'sound' if rec['sound'] else 'not sound'}, level {rec['level']:.4g}, "
            f"inner {rec.get('inner_level', float('nan')):.3g}, {rec['boxes']} boxes in {rec['seconds']:.0f} s")
    return {name: out[name] for name in settings.candidates}



def landing_time_bound(rec: dict, jacobian: Optional[dict] = None) -> Optional[float]:
    """Seconds from the branch and bound's proved set {V <= c} ∩ D_c into the landing
    tolerances' box: the least of

    - its own ``reach_time_bound`` into {V <= rho} (the level-wise bound on
      V_dot + lambda V, lambda the decay rate it proved). For a quadratic, {V <= rho} is
      an ellipsoid around the target with V > rho on the faces of the tolerances' box T,
      so it lies in T. Another candidate's {V <= rho} may have parts outside T; the search
      proved V_dot <= -lambda V - delta on every box of D_c outside T where V <= c, so a
      trajectory there leaves them within ln((lambda rho + delta) / delta) / lambda
      (rho / delta at lambda 0), which is added;
    - when the Jacobian funnel holds for the same P: within its level c_J its own bound,
      and from c down to c_J (when c > c_J >= rho) the branch and bound's level-wise
      bound, then the Jacobian's.

    None when the set is not proved."""
    from certification.verification.jacobian import time_to_tolerances

    if not rec.get("sound"):
        return None
    own = rec.get("reach_time_bound")
    options = []
    if own is not None and math.isfinite(own):
        convex = rec.get("P") is not None  # a quadratic's {V <= rho} lies in T
        options.append(float(own) if convex else
                       float(own) + simple_reach_time(0.0, rec["inner_level"], rec["delta"], rec.get("decay_rate", 0.0)))
    if (jacobian is not None and jacobian.get("sound") and rec.get("P") is not None
            and np.array_equal(np.asarray(rec["P"]), np.asarray(jacobian["P"]))):
        # (the funnel quadratic's last attempt may differ from the P the Jacobian proved)
        c, c_j = rec["level"], jacobian["level"]
        bins = rec.get("time_bins")
        tail = jacobian.get("time_to_tolerances")
        if c <= c_j:
            t = time_to_tolerances(jacobian, c)
            if t is not None:
                options.append(float(t))
        elif bins is not None and tail is not None and c_j >= rec["inner_level"]:
            options.append(reach_time(c_j, c, np.asarray(bins["edges"]), np.asarray(bins["worst_vdot"]),
                                      rec.get("decay_rate", 0.0)) + tail)
    return min(options) if options else None


def _fmt(x) -> str:
    return "—" if x is None else f"{x:.3g}"


def jacobian_funnel(bounds: ClosedLoopBounds, candidate: QuadraticLyapunov, problem: CandidateProblem,
                    settings: VerificationSettings, progress: bool = False) -> dict:
    """The Jacobian funnel of a quadratic candidate (jacobian.prove_jacobian_funnel) in the
    candidate's domain, with ``settings.jacobian_boxes`` boxes."""
    from certification.verification.jacobian import JacobianSettings, prove_jacobian_funnel
    from controllers.training_loop import progress_bar

    js = JacobianSettings(max_boxes=int(settings.jacobian_boxes), decay_fraction=settings.jacobian_decay_fraction,
                          seed=settings.seed)
    P = candidate.P.detach().to(torch.float64).numpy()
    h = tolerance_half_widths(problem.spec, problem.tolerances)
    with progress_bar(js.max_boxes, f"Jacobian funnel {problem.name}", progress, unit="box") as bar:
        def tick(done):
            bar.update(done - bar.n)

        out = prove_jacobian_funnel(bounds, P, problem.domain_lower, problem.domain_upper, h, js, progress=tick)
    out["P"] = P.tolist()
    return out


_PROGRAMS = {
    "quadratic_funnel": (funnel_quadratic, "P", QuadraticLyapunov, "funnel_sdp", ("ratio", "rounds")),
    "sos_quartic": (sos_quartic, "M", PolynomialLyapunov, "sos_program", ("surrogate", "status", "seconds", "solver")),
}
"""The candidates a convex program makes in their turn: {name: (the program, its matrix's
key, the candidate's class, the record's key for the program, the fields kept there)}."""


def _program_record(name: str, program: dict) -> dict:
    """What a candidate's record keeps of the program that made it."""
    _, _, _, key, fields = _PROGRAMS[name]
    return {key: {k: program[k] for k in fields}}


def _attempt(rec: dict, funnel: dict) -> dict:
    """What the funnel quadratic's record keeps of each of its proof attempts."""
    return {"sound": bool(rec.get("sound")), "level": float(rec.get("level", 0.0)), "ratio": funnel["ratio"],
            "boxes": int(rec.get("boxes", 0)), "counterexample": rec.get("counterexample")}


CHECK_SHARE = 0.1
"""The most of a candidate's share that is kept for the cross-check of its proved set
[-]; a check expected to take longer is not kept for and runs past the budget. Small,
because the time kept is taken from the search: at one torch thread (each lander of
``--lander both``) the quick preset's NNLFs need their whole share, and the point mass's
does not close its first shell in it (docs/verification.md)."""
CHECK_PER_RAY = 20
"""States drawn along each direction by sampled_check."""
CHECK_SCAN_POINTS = 16
"""Radii of sampled_check's geometric scan along a ray, from 10^-4 of D's reach to all of it."""
CHECK_BISECTIONS = 12
"""Bisection steps after the scan: the boundary's radius to 2^-12 of a scan step (a
factor 1.85), so to 0.02 %; a state drawn beyond it has V > level and is left out."""


def sampled_check(bounds: ClosedLoopBounds, problem: CandidateProblem, level: float, rho: float, count: int,
                  seed: int = 11, per_ray: int = CHECK_PER_RAY, chunk: int = 4096, delta: float = 0.0,
                  rate: float = 0.0) -> dict:
    """An independent sampled cross-check of a proved set {rho <= V <= level}: directions
    uniform on the sphere of the branching coordinates, and along each, ``per_ray``
    independent radii R U^(1/n) with R where the ray first leaves {V <= level} (or D);
    ``count`` states in all. Returns how many fell in the set, how many of those have
    V_dot >= 0, and how many break the proved decay V_dot <= -rate V - delta
    (``decay_violations``): a proof admits none of either. ``chunk`` rays are scanned at a time: for
    the NNLF a chunk of 65,536 rays made [2 M, 300] float64 layers that spent the time on
    memory traffic (69 s for 10^6 states against 3.8 s for 10^5)."""
    spec = problem.spec
    n = spec.num_states
    rng = np.random.default_rng(seed)
    T = bounds.T.numpy()
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    inside = violations = decay_violations = 0
    worst = -math.inf
    rays = max(1, count // per_ray)
    for start in range(0, rays, chunk):
        m = min(chunk, rays - start)
        u = rng.normal(size=(m, n))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        step = u @ T.T  # x per unit of z along each ray
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = np.where(step > 0, D_hi / step, np.where(step < 0, D_lo / step, np.inf)).min(1)
        # The first radius where V exceeds the level: a geometric scan, then bisection.
        grid = reach[:, None] * np.geomspace(1e-4, 1.0, CHECK_SCAN_POINTS)[None]
        v = bounds.true_value((step[:, None, :] * grid[..., None]).reshape(-1, n)).reshape(m, -1)
        above = v > level
        k = np.where(above.any(1), above.argmax(1), grid.shape[1] - 1)
        lo = np.where(k > 0, grid[np.arange(m), np.maximum(k - 1, 0)], 0.0)
        hi = np.where(above.any(1), grid[np.arange(m), k], reach)
        for _ in range(CHECK_BISECTIONS):
            mid = 0.5 * (lo + hi)
            up = bounds.true_value(step * mid[:, None]) > level
            lo, hi = np.where(up, lo, mid), np.where(up, mid, hi)
        radius = hi[:, None] * rng.uniform(size=(m, per_ray)) ** (1 / n)
        x = (step[:, None, :] * radius[..., None]).reshape(-1, n)
        v, vd = bounds.true_values(x)
        keep = (v >= rho) & (v <= level) & np.all((x >= D_lo) & (x <= D_hi), 1)
        inside += int(keep.sum())
        violations += int((keep & (vd >= 0)).sum())
        decay_violations += int((keep & (vd + rate * v > -delta)).sum())
        if keep.any():
            worst = max(worst, float(vd[keep].max()))
    return {"samples": int(rays * per_ray), "directions": int(rays), "inside": inside, "violations": violations,
            "decay_violations": decay_violations, "worst_vdot": worst}


def check_seconds(bounds: ClosedLoopBounds, problem: CandidateProblem, count: int,
                  pilot: int = ClosedLoopBounds.SAMPLE_ROWS) -> float:
    """The expected wall time of ``sampled_check(..., count)`` [s], from one timed batch of
    ``pilot`` states: V at (scan points + bisections) radii per ray, then V and V_dot at
    every state drawn."""
    if count <= 0:
        return 0.0
    x = np.random.default_rng(0).uniform(problem.domain_lower, problem.domain_upper, (pilot, problem.spec.num_states))
    bounds.true_value(x[:8]), bounds.true_values(x[:8])  # first calls build what later calls reuse
    t = time.perf_counter()
    bounds.true_value(x)
    per_v = (time.perf_counter() - t) / pilot
    t = time.perf_counter()
    bounds.true_values(x)
    per_vd = (time.perf_counter() - t) / pilot
    rays = max(1, count // CHECK_PER_RAY)
    return rays * (CHECK_SCAN_POINTS + CHECK_BISECTIONS) * per_v + rays * CHECK_PER_RAY * per_vd
