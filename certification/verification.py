"""Sound stability certificates of the true closed loop by branch and bound.

For a Lyapunov candidate V (positive definite, V(0) = 0), the policy pi and the lander
f, over a domain box D, the verifier proves

  (a) V > c on the boundary of D, so {x in D : V(x) <= c} is closed and inside D;
  (b) V_dot(x) = grad V(x) . f(x, clip(pi(x))) <= -delta < 0 for every x in D with
      rho <= V(x) <= c;
  (c) {x in D : V(x) <= rho} lies inside the landing tolerances.

Then every trajectory that starts in {V <= c} stays in it, reaches {V <= rho} within
(c - rho) / delta seconds (and within the sharper ``reach_time_bound``, which integrates
the proved bound on V_dot level by level), and never leaves it again. Nothing here is a
sample: every number called proved comes from the sound bounds of
:mod:`certification.enclosures` over boxes that cover the set. Samples are used only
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
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov, QuadraticLyapunov, closed_loop_jacobian, growth_rates
from certification.enclosures import (DTYPE, AffineForm, EnclosureMath, QuadraticForm, TaylorForm, sum_of_products,
                                      tighten_many)
from controllers.files import atomic_torch_save, safe_torch_load
from controllers.policy import PolicyNetwork, in_dtype
from controllers.training_loop import compute_device, progress_bar, retain_freed_memory
from landers.errors import InputError, raise_first_bad
from landers.spec import LanderSpec, LandingTolerances
from landers.torch_twin import torch_dynamics

CANDIDATES = ("nnlf", "quadratic_lyapunov", "quadratic_sdp", "quadratic_half")
CHECKPOINT_FORMAT = "pinpoint-verification-checkpoint-v2"  # v2: floors and the boxes set aside


@dataclasses.dataclass
class VerificationSettings:
    """The sound verification stage (YAML section ``verification``)."""

    budget_minutes: float = 3.0
    """Wall-clock budget per lander [min], shared by the candidates, the cross-checks of
    their proved sets included (see verify_lander)."""
    candidates: tuple = CANDIDATES
    """Which candidates to verify: nnlf, quadratic_lyapunov (A^T P + P A = -I at hover),
    quadratic_sdp (the SOS stage's best P on expert pairs), quadratic_half (V = x^T x / 2)."""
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
    checkpoint_seconds: float = 30.0
    """How often the branch-and-bound queue is written to disk [s]."""
    sample_states: int = 100000
    """States sampled to report a verified set's size (box_fraction, xmc_mass) [-]."""
    check_samples: int = 1000000
    """States drawn to cross-check every proved set by sampling (a proof admits no state
    with V_dot >= 0 there) [-]."""
    seed: int = 7

    def validate(self) -> None:
        bad = [c for c in self.candidates if c not in CANDIDATES]
        raise_first_bad("verification", self, [
            ("budget_minutes", self.budget_minutes > 0, "must be > 0 (the --budget-minutes of 'pinpoint verify')"),
            ("candidates", len(self.candidates) >= 1 and not bad, f"must be some of {', '.join(CANDIDATES)}"),
            ("batch_boxes", self.batch_boxes >= 1, "must be >= 1"),
            ("bound_chunk", self.bound_chunk >= 1, "must be >= 1"),
            ("processes", int(self.processes) == self.processes and self.processes >= 0,
             "must be an integer >= 0 (0: one per torch thread)"),
            ("delta_fraction", 0 < self.delta_fraction < 1, "must be in (0, 1)"),
            ("inner_search_share", 0 < self.inner_search_share < 1, "must be in (0, 1)"),
            ("inner_level_fraction", 0 < self.inner_level_fraction <= 1, "must be in (0, 1]"),
            ("quadratic_inner_level_fraction", 0 < self.quadratic_inner_level_fraction <= 1, "must be in (0, 1]"),
            ("face_search_share", 0 < self.face_search_share < 0.2, "must be in (0, 0.2)"),
            ("boundary_search_share", 0 < self.boundary_search_share < 1 - self.inner_search_share,
             "must be in (0, 1 - inner_search_share)"),
            ("checkpoint_seconds", self.checkpoint_seconds > 0, "must be > 0"),
            ("sample_states", self.sample_states >= 1, "must be >= 1"),
            ("check_samples", self.check_samples >= 0, "must be >= 0"),
        ])


# ----------------------------------------------------------------------------- the graph
class CandidateGraph:
    """A Lyapunov candidate as enclosure code: V and its derivative along f."""

    def __init__(self, candidate):
        if isinstance(candidate, NeuralLyapunov):
            v64 = in_dtype(candidate, DTYPE)
            with torch.no_grad():
                self.weights = [W.detach().clone() for W in v64.weights()]
                self.scale = v64.input_scale.detach().clone()
                self.Q = v64.local_quadratic(DTYPE).detach()
            self.kind = "nnlf"
        elif isinstance(candidate, QuadraticLyapunov):
            P = candidate.P.detach().to(DTYPE)
            self.Lt = torch.linalg.cholesky(P).T.contiguous()  # V = |L^T x|^2
            self.Q = P
            self.kind = "quadratic"
        else:
            raise TypeError(f"no bound graph for {type(candidate).__name__}")
        self.module = in_dtype(candidate, DTYPE)

    def value(self, x: AffineForm) -> QuadraticForm:
        if self.kind == "quadratic":
            w = x.matmul(self.Lt)
            return sum_of_products(w, w)
        h = x.scale(self.scale)
        for W in self.weights:
            h = h.matmul(W).tanh()
        return sum_of_products(h, h)

    def value_and_derivative(self, x: AffineForm, f: AffineForm) -> tuple[QuadraticForm, QuadraticForm]:
        """V = v^T v and V_dot = 2 v^T (dv/dx f), v's tangent carried forward with h."""
        if self.kind == "quadratic":
            w = x.matmul(self.Lt)
            return sum_of_products(w, w), sum_of_products(w, f.matmul(self.Lt)).scale(2.0)
        h, dh = x.scale(self.scale), f.scale(self.scale)
        for W in self.weights:
            h, slope = h.matmul(W).tanh_and_slope()  # slope = 1 - tanh^2
            dh = slope * dh.matmul(W)
        return sum_of_products(h, h), sum_of_products(h, dh).scale(2.0)


class ClosedLoopBounds:
    """Sound bounds of V and V_dot over boxes of the coordinates z, x = T z."""

    def __init__(self, graph: CandidateGraph, policy: PolicyNetwork, spec: LanderSpec, T: torch.Tensor,
                 intervals_only: bool = False, order: int = 2, sample_device=None):
        """``order``: 2 for second-order enclosures (TaylorForm), 1 for affine forms;
        ``intervals_only``: plain interval arithmetic (the same operations with no box
        coordinates), the baseline benchmarks/verification.py compares against;
        ``sample_device``: where the sampled values (:meth:`true_value`,
        :meth:`true_values`: refutation and the cross-check) are computed ("cpu", the
        default, or "cuda"); the bounds are always computed on the CPU."""
        self.graph, self.spec, self.intervals_only, self.order = graph, spec, intervals_only, order
        self.T = T.to(DTYPE)
        self.layers = [(torch.as_tensor(W, dtype=DTYPE), torch.as_tensor(b, dtype=DTYPE))
                       for W, b in policy.affine_layers()]
        self.u_lo = torch.as_tensor(spec.control_lower, dtype=DTYPE)
        self.u_hi = torch.as_tensor(spec.control_upper, dtype=DTYPE)
        self.policy64 = in_dtype(policy, DTYPE)
        self.boxes_bounded = 0
        self._processes, self._scheduler, self._pool, self._threads = 1, None, None, None
        self.sample_device = compute_device(sample_device)
        self._sample_modules = None  # (V, policy) on sample_device, made at first use

    def __getstate__(self):
        state = self.__dict__.copy()  # what a worker gets: the graph, not the pool
        state.update({"_processes": 1, "_scheduler": None, "_pool": None, "_threads": None,
                      "sample_device": torch.device("cpu"), "_sample_modules": None})
        return state

    def _sampling(self):
        """(V, policy64, device) for the sampled values."""
        if self.sample_device.type == "cpu":
            return self.graph.module, self.policy64, self.sample_device
        if self._sample_modules is None:
            self._sample_modules = (copy.deepcopy(self.graph.module).to(self.sample_device),
                                    copy.deepcopy(self.policy64).to(self.sample_device))
        return (*self._sample_modules, self.sample_device)

    def start_pool(self, processes: int, scheduler: Optional[str] = None) -> None:
        """Bound the chunks of each call on ``processes`` local processes, this one
        included (1: here only), or, with ``scheduler`` (a Dask scheduler's address), on
        this process and every worker thread of that cluster. The workers start at the
        first call with more than one chunk, each with a copy of this object and one
        torch thread, and this process then runs one thread too; :meth:`close_pool` ends
        them (a Dask cluster keeps running)."""
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        self._processes, self._scheduler = int(processes), scheduler

    def close_pool(self) -> None:
        if self._pool is not None:
            self._pool.close()
            torch.set_num_threads(self._threads)
        self._pool, self._threads, self._processes, self._scheduler = None, None, 1, None

    def _workers(self):
        """The workers (started on first use), or None when bounding runs here only."""
        if self._processes <= 1 and self._scheduler is None:
            return None
        if self._pool is None:
            threads = torch.get_num_threads()
            self._pool = (_DaskWorkers(self, self._scheduler) if self._scheduler is not None
                          else _LocalWorkers(self, self._processes))
            self._threads = threads
            torch.set_num_threads(1)
        return self._pool

    def _state(self, zc: torch.Tensor, zr: torch.Tensor, T: torch.Tensor, order: int):
        xc = zc @ T.T
        xm = T[None] * zr[:, None, :]
        rad = xm.abs().sum(-1)
        err = 1e-15 * (xc.abs() + rad)
        if self.intervals_only:
            return AffineForm.constant(xc, 0, rad + err), xc - rad - err, xc + rad + err
        form = TaylorForm if order == 2 else AffineForm
        return form.affine_input(xc, xm), xc - rad - err, xc + rad + err

    def thrust(self, x: AffineForm) -> AffineForm:
        h = x
        for W, b in self.layers[:-1]:
            h = h.matmul(W, b).tanh()
        W, b = self.layers[-1]
        # The policy's relaxation errors become symbols of their own, so that V's layers
        # carry them with their signs (a layer would otherwise multiply them by |W|).
        return h.matmul(W, b).clip(self.u_lo, self.u_hi).with_fresh_symbols()

    def evaluate(self, zc: torch.Tensor, zr: torch.Tensor, with_vdot=True, rho: float = 0.0,
                 delta: Optional[float] = 0.0, in_state_coordinates: bool = False, chunk: Optional[int] = None) -> dict:
        """Bounds for boxes zc +- zr [B, d]: x_lo, x_hi [B, n_x]; V_lo, V_hi [B]; and with
        ``with_vdot`` Vd_hi [B] and a per-dimension split score [B, d]. ``with_vdot``
        "V_lo" or "V_hi" asks for V alone with only that bound dual-tightened (the other
        is its interval bound: sound, and all a search on that side reads).

        The enclosures are computed ``chunk`` boxes at a time (all at once when None: see
        VerificationSettings.bound_chunk); their quadratic outputs are then tightened
        together. The dual bounds, the costly part, tighten only what can change a
        decision: V_dot's upper bound where the interval bound misses -delta (its search
        stopping once -delta is met or out of reach), V's upper bound where it might fall
        below rho, and V's lower bound of the boxes left open; ``delta`` None tightens
        V_dot's and V's bounds in full on every box (to measure them). With
        ``in_state_coordinates`` the boxes are in x itself (T = I)."""
        T = torch.eye(self.T.shape[0], dtype=DTYPE) if in_state_coordinates else self.T
        step = int(chunk) if chunk else max(len(zc), 1)
        parts = [self._forms(zc[i:i + step], zr[i:i + step], T, with_vdot) for i in range(0, max(len(zc), 1), step)]
        out = {k: torch.cat([p[0][k] for p in parts]) for k in ("x_lo", "x_hi")}
        V = QuadraticForm.cat([p[1] for p in parts])
        v_lo, v_hi = V.interval_bounds()
        self.boxes_bounded += len(zc)
        if with_vdot is not True:
            if with_vdot is False:
                out["V_lo"], out["V_hi"] = V.bounds()
            elif with_vdot == "V_lo":
                out["V_lo"], out["V_hi"] = V.tightened_lower(v_lo), v_hi
            else:
                out["V_lo"], out["V_hi"] = v_lo, V.tightened_upper(v_hi)
            return out
        Vd = QuadraticForm.cat([p[2] for p in parts])
        _, vd_hi = Vd.interval_bounds()
        every = delta is None  # no decision to take: V_dot's and V's bounds tightened in full, on every box
        vd_hi, v_hi = tighten_many([(Vd, vd_hi, None if every else vd_hi > -delta, None if every else -delta, "upper"),
                                    (V, v_hi, (v_hi >= rho) & (v_lo < rho), rho, "upper")])  # V_hi: read against rho
        v_lo, = tighten_many([(V, v_lo, None if every else vd_hi > -delta, None, "lower")])
        out["V_lo"], out["V_hi"], out["Vd_hi"] = v_lo, v_hi, vd_hi
        out["score"] = Vd.sensitivity()[:, :zc.shape[1]]  # split where V_dot's enclosure varies most
        return out

    def _forms(self, zc: torch.Tensor, zr: torch.Tensor, T: torch.Tensor, with_vdot):
        """({x_lo, x_hi}, V's quadratic form, V_dot's or None) for one chunk of boxes."""
        # V alone has no tangent chain for second-order terms to help: affine forms suffice.
        x, x_lo, x_hi = self._state(zc, zr, T, self.order if with_vdot is True else 1)
        box = {"x_lo": x_lo, "x_hi": x_hi}
        if with_vdot is not True:
            return box, self.graph.value(x), None
        u = self.thrust(x)
        xs = [x.column(i) for i in range(self.spec.num_states)]
        us = [u.column(j) for j in range(self.spec.num_controls)]
        f = type(x).stack(self.spec.derivatives(xs, us, self.spec.parameters, EnclosureMath))
        V, Vd = self.graph.value_and_derivative(x, f)
        return box, V, Vd

    SAMPLE_ROWS = 8192
    """States per torch call of true_value(s): larger batches of the NNLF's 300-wide float64
    layers cost more per state (memory traffic; up to 2x at 65,536 rows)."""

    def true_value(self, x: np.ndarray) -> np.ndarray:
        """V at states x [B, n_x] (float64, the torch path, on ``sample_device``)."""
        V, _, dev = self._sampling()
        out = []
        with torch.no_grad():
            for i in range(0, len(x), self.SAMPLE_ROWS):
                out.append(V(torch.as_tensor(x[i:i + self.SAMPLE_ROWS], dtype=DTYPE, device=dev)).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def true_values(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """V and V_dot at states x [B, n_x], by the torch path (float64, on
        ``sample_device``), for refutation."""
        V, policy64, dev = self._sampling()
        vs, vds = [], []
        with torch.no_grad():
            for i in range(0, len(x), self.SAMPLE_ROWS):
                xt = torch.as_tensor(x[i:i + self.SAMPLE_ROWS], dtype=DTYPE, device=dev)
                v, vd = V.value_and_derivative(xt, torch_dynamics(self.spec, xt, policy64.clipped(xt)))
                vs.append(v.cpu().numpy())
                vds.append(vd.cpu().numpy())
        if not vs:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(vs), np.concatenate(vds)


# ----------------------------------------------------------------------------- searches
def _split(zc: np.ndarray, zr: np.ndarray, dims: np.ndarray):
    """Each box halved along its dimension ``dims``: children (2B, d)."""
    idx = np.arange(len(zc))
    r = zr.copy()
    r[idx, dims] *= 0.5
    c1, c2 = zc.copy(), zc.copy()
    c1[idx, dims] -= r[idx, dims]
    c2[idx, dims] += r[idx, dims]
    return np.concatenate([c1, c2]), np.concatenate([r, r])


def _evaluate_np(bounds: ClosedLoopBounds, zc: np.ndarray, zr: np.ndarray, with_vdot: bool, chunk: int,
                 rho: float = 0.0, delta: float = 0.0, in_state_coordinates: bool = False) -> dict:
    """``bounds.evaluate`` over numpy boxes, ``chunk`` boxes per call. With a pool
    (ClosedLoopBounds.start_pool) and more than one chunk, the boxes are cut into
    contiguous parts, one per process: this one bounds the first while the workers bound
    the others. Each box's bounds are its own, so the result is the serial one up to
    float64 rounding."""
    pool = bounds._workers() if len(zc) > chunk else None
    if pool is None:
        return _evaluate_here(bounds, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates)
    count = min(pool.parts, -(-len(zc) // chunk))  # no part smaller than a chunk's worth
    cuts = np.linspace(0, len(zc), count + 1).astype(int)
    futures = [pool.submit(zc[a:b], zr[a:b], with_vdot, chunk, rho, delta, in_state_coordinates)
               for a, b in zip(cuts[1:-1], cuts[2:])]
    parts = [_evaluate_here(bounds, zc[:cuts[1]], zr[:cuts[1]], with_vdot, chunk, rho, delta, in_state_coordinates)]
    parts += [f.result() for f in futures]
    bounds.boxes_bounded += len(zc) - cuts[1]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _evaluate_here(bounds, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates) -> dict:
    with torch.no_grad():
        out = bounds.evaluate(torch.as_tensor(zc), torch.as_tensor(zr), with_vdot, rho, delta, in_state_coordinates,
                              chunk=chunk)
    return {k: v.numpy() for k, v in out.items()}


class _LocalWorkers:
    """``processes - 1`` spawned worker processes beside this one."""

    def __init__(self, bounds: ClosedLoopBounds, processes: int):
        import multiprocessing
        import os
        import pickle
        from concurrent.futures import ProcessPoolExecutor

        self.parts = processes
        self._executor = ProcessPoolExecutor(processes - 1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_start, initargs=(pickle.dumps(bounds), os.getpid()))

    def submit(self, *args):
        return self._executor.submit(_worker_evaluate, *args)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


class _DaskWorkers:
    """Every worker thread of a Dask cluster beside this process. The bounds travel once
    (scattered to every worker) and are unpickled once per worker; a worker lost
    mid-call loses only its part, which the scheduler runs again elsewhere."""

    def __init__(self, bounds: ClosedLoopBounds, scheduler: str):
        import pickle

        from controllers.parallel import DaskExecutor

        self._dask = DaskExecutor(scheduler)
        self.parts = 1 + self._dask.workers
        payload = pickle.dumps(bounds)
        self._key = hashlib.sha256(payload).hexdigest()[:16]
        self._payload = self._dask.client.scatter(payload, broadcast=True, hash=False)

    def submit(self, *args):
        return self._dask.client.submit(_dask_evaluate, self._payload, self._key, *args, pure=False)

    def close(self) -> None:
        self._dask.close()


_WORKER_BOUNDS: dict = {}


def _worker_start(payload: bytes, parent: int) -> None:
    """A bounding worker's start: one torch thread, its copy of the bounds, and an exit
    when the parent dies."""
    import pickle

    from controllers.parallel import die_with_parent

    die_with_parent(parent)
    torch.set_num_threads(1)
    retain_freed_memory()
    _WORKER_BOUNDS["local"] = pickle.loads(payload)


def _worker_evaluate(zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates) -> dict:
    return _evaluate_here(_WORKER_BOUNDS["local"], zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates)


def _dask_evaluate(payload: bytes, key: str, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates) -> dict:
    """Dask task: one part of a call, on one worker thread, with the bounds of ``key``
    (unpickled at the worker's first task for them; earlier candidates' are dropped)."""
    import pickle

    if key not in _WORKER_BOUNDS:
        _WORKER_BOUNDS.clear()
        retain_freed_memory()
        _WORKER_BOUNDS[key] = pickle.loads(payload)
    torch.set_num_threads(1)
    return _evaluate_here(_WORKER_BOUNDS[key], zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates)


def minimum_of_v(bounds: ClosedLoopBounds, lower: np.ndarray, upper: np.ndarray, seconds: float,
                 relative_gap: float = 1e-3, chunk: int = 1024, stop_above: float = math.inf) -> dict:
    """A sound lower bound of min V over the union of the state boxes [lower_i, upper_i]
    (best-first branch and bound on V's lower bound, in state coordinates; a split halves
    the side that is longest in whitened units). It stops at the time limit, when the
    bound is within ``relative_gap`` of the least V seen, or once the bound exceeds
    ``stop_above`` (all a caller needing V > stop_above asks). Returns {"lower": the bound,
    "upper_sample": the least V seen at a box centre, "boxes", "seconds", "converged"}."""
    scale = np.abs(torch.linalg.inv(bounds.T).numpy()).sum(0)  # whitened length per state unit
    c_q, r_q = 0.5 * (lower + upper), 0.5 * (upper - lower)
    lo_q = _evaluate_np(bounds, c_q, r_q, "V_lo", chunk, in_state_coordinates=True)["V_lo"]
    best = float(bounds.true_value(c_q).min())
    start, boxes = time.perf_counter(), len(c_q)
    while (len(lo_q) and time.perf_counter() - start < seconds and best - lo_q.min() > relative_gap * abs(best)
           and lo_q.min() <= stop_above):
        k = min(chunk // 2, len(lo_q))
        sel = np.argpartition(lo_q, k - 1)[:k]
        keep = np.ones(len(lo_q), bool)
        keep[sel] = False
        cc, cr = _split(c_q[sel], r_q[sel], np.argmax(r_q[sel] * scale, axis=1))
        lo_c = _evaluate_np(bounds, cc, cr, "V_lo", chunk, in_state_coordinates=True)["V_lo"]
        boxes += len(cc)
        best = min(best, float(bounds.true_value(cc).min()))
        lo_q, c_q, r_q = np.concatenate([lo_q[keep], lo_c]), np.concatenate([c_q[keep], cc]), np.concatenate([r_q[keep], cr])
        live = lo_q <= best  # a box whose lower bound exceeds a value seen cannot hold the minimum
        lo_q, c_q, r_q = lo_q[live], c_q[live], r_q[live]
    lower_bound = min(float(lo_q.min()), best) if len(lo_q) else best
    return {"lower": lower_bound, "upper_sample": best, "boxes": boxes, "seconds": time.perf_counter() - start,
            "converged": bool(best - lower_bound <= relative_gap * abs(best) or lower_bound > stop_above)}


def v_at_most(bounds: ClosedLoopBounds, lower: np.ndarray, upper: np.ndarray, level: float, seconds: float,
              chunk: int = 1024) -> Optional[bool]:
    """Whether V <= level on the whole state box [lower, upper]: True proved by bounds,
    False refuted by a state, None undecided within ``seconds``."""
    scale = np.abs(torch.linalg.inv(bounds.T).numpy()).sum(0)
    c_q, r_q = (0.5 * (lower + upper))[None], (0.5 * (upper - lower))[None]
    start = time.perf_counter()
    while len(c_q):
        if time.perf_counter() - start > seconds:
            return None
        take = min(len(c_q), chunk // 2)
        cc, cr, c_q, r_q = c_q[:take], r_q[:take], c_q[take:], r_q[take:]
        if bounds.true_value(cc).max() > level:
            return False
        open_ = _evaluate_np(bounds, cc, cr, "V_hi", chunk, in_state_coordinates=True)["V_hi"] > level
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
    return v_lo if prior is None else np.where(inside, np.maximum(v_lo, prior["level"]), v_lo)


def _beyond(zc: np.ndarray, zr: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The parts of the boxes zc +- zr that lie outside the box [-half, half], as boxes
    (centres, half-widths): a box inside it is dropped, one outside it kept, and one
    across its faces cut, one dimension at a time, into the slabs beyond each face
    (at most two per dimension), which together with its part inside cover it."""
    lo, hi = zc - zr, zc + zr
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
    return 0.5 * (p_lo + p_hi), 0.5 * (p_hi - p_lo)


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


def reach_time(rho: float, c: float, edges: np.ndarray, worst: np.ndarray) -> float:
    """Seconds to go from level c to rho when V_dot <= worst[k] < 0 on each level bin."""
    total = 0.0
    for k in range(len(worst)):
        a, b = max(edges[k], rho), min(edges[k + 1], c)
        if b <= a:
            continue
        if not worst[k] < 0:
            return math.inf
        total += (b - a) / -worst[k]
    return total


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
    if graph.kind == "quadratic":
        return torch.linalg.inv(L.T) @ R, float(rates[-1])
    return torch.diag(1.0 / torch.sqrt(torch.diagonal(graph.Q))), float(rates[-1])


# ----------------------------------------------------------------------------- one candidate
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
                   settings.inner_level_fraction, settings.quadratic_inner_level_fraction)).encode())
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
    spec, pol = problem.spec, problem.policy
    start = time.perf_counter()
    retain_freed_memory()
    graph = CandidateGraph(problem.candidate)
    T, gamma = _branching_map(graph, pol, spec)
    bounds = ClosedLoopBounds(graph, pol, spec, T, sample_device=device)
    bounds.start_pool(settings.processes or torch.get_num_threads(), scheduler)
    try:
        D_lo, D_hi = problem.domain_lower.astype(float), problem.domain_upper.astype(float)
        record = {"candidate": problem.name, "sound": False, "level": 0.0, "full_domain_lower": D_lo.tolist(),
                  "full_domain_upper": D_hi.tolist(), "domain_lower": D_lo.tolist(), "domain_upper": D_hi.tolist(),
                  "budget_seconds": float(budget_seconds), "growth_rate": gamma,
                  "tolerances": dataclasses.asdict(problem.tolerances)}
        key = _key(problem, settings)
        state = _load_checkpoint(checkpoint, key)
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
                     "round": 0, "best": None, "search": None, "scale": None, "target": None, "boxes": 0,
                     "seconds": time.perf_counter() - start}
        rho, delta = state["rho"], state["delta"]
        record.update({"inner_level": float(rho), "delta": float(delta), "inner_search": state["inner"]})
        if not (rho > 0 and delta > 0):
            why = ("the candidate grows near the target (local growth rate >= 0), so no margin delta > 0 exists there"
                   if gamma >= 0 else "no positive inner level inside the landing tolerances")
            record.update({"reason": why, "boxes": int(state["inner"]["boxes"]), "seconds": time.perf_counter() - start,
                           "inner_within_tolerance": bool(rho > 0)})
            return record
        base = state["seconds"]
        clock = time.perf_counter()

        def left() -> float:
            return budget_seconds - base - (time.perf_counter() - clock)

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
                ev = _evaluate_np(bounds, zc, zr, True, settings.bound_chunk, rho, delta)
                search.floor = _floors(ev["V_lo"], _in_prior(ev, prior), prior)
                search.dims = np.argmax(ev["score"], 1)
                search.boxes = len(zc)
                state.update({"search": search, "scale": scale, "target": min(target, c_sample), "c_sample": c_sample})
            sub = _scaled(problem, state["scale"])
            search = state["search"]
            edges = _time_bins(rho, state["target"])
            _branch_and_bound(bounds, search, sub, settings, rho, delta, edges, left() - reserve, checkpoint, key,
                              state, progress)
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
                    "reach_time_simple": float((c - rho) / delta),
                    "reach_time_bound": float(reach_time(rho, c, edges, search.bins)), "round": int(state["round"]),
                    "converged": done}
            if search.counterexample is not None:
                state["counterexample"] = search.counterexample
            log(f"{problem.name}: round {state['round']} aimed at {state['target']:.3g} in {state['scale']:.3g} D, "
                f"{'covered' if done else 'not covered'} ({search.boxes} boxes), (a) holds to {boundary['lower']:.3g}; "
                f"{base + time.perf_counter() - clock:.0f} s so far")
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
        state["seconds"] = base + (time.perf_counter() - clock)
        if checkpoint is not None and state["search"] is not None:
            _save_checkpoint(checkpoint, key, state["search"], state)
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
        centres.append(0.5 * (lo + hi))
        radii.append(0.5 * (hi - lo))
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
                      seconds: float, checkpoint: Optional[Path], key: str, fixed: dict, progress: bool) -> None:
    """Best-first on V's lower bound until the queue holds nothing below the level cap or
    the time is up; updates ``s`` in place."""
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    T_lo, T_hi = _tolerance_box(problem)
    # D's image in the branching coordinates lies in this box: a box beyond it misses D,
    # which the state-space interval of a rotated box cannot always tell.
    z_reach = _image_half_widths(bounds.T, D_lo, D_hi)
    start = time.perf_counter()
    base_seconds = s.seconds
    last_save = start
    K = settings.batch_boxes
    prior = fixed.get("prior")
    with progress_bar(max(int(seconds), 1), f"verify {problem.name}", progress, unit="s") as bar:
        while len(s.floor) and time.perf_counter() - start < seconds:
            if s.floor.min() >= s.level_cap:
                break
            k = min(K, len(s.floor))
            sel = np.argpartition(s.floor, k - 1)[:k] if k < len(s.floor) else np.arange(len(s.floor))
            keep = np.ones(len(s.floor), bool)
            keep[sel] = False
            cc, cr = _split(s.zc[sel], s.zr[sel], s.dims[sel])
            ev = _evaluate_np(bounds, cc, cr, True, settings.bound_chunk, rho, delta)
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
                bad = in_d & (v >= rho) & (v <= s.level_cap) & (vd > -delta)
                if bad.any():
                    i = int(np.argmin(np.where(bad, v, np.inf)))
                    s.level_cap = float(v[i])
                    s.counterexample = {"state": xc[i].tolist(), "V": float(v[i]), "V_dot": float(vd[i])}
            s.zc = np.concatenate([s.zc[keep], cc[open_]])
            s.zr = np.concatenate([s.zr[keep], cr[open_]])
            s.floor = np.concatenate([s.floor[keep], _floors(ev["V_lo"], in_prior, prior)[open_]])
            s.dims = np.concatenate([s.dims[keep], np.argmax(ev["score"][open_], 1)])
            below = s.floor < s.level_cap
            s.aside_zc = np.concatenate([s.aside_zc, cc[aside], s.zc[~below]])
            s.aside_zr = np.concatenate([s.aside_zr, cr[aside], s.zr[~below]])
            s.zc, s.zr, s.floor, s.dims = s.zc[below], s.zr[below], s.floor[below], s.dims[below]
            now = time.perf_counter()
            s.seconds = base_seconds + (now - start)
            level = min(s.level_cap, float(s.floor.min()) if len(s.floor) else s.level_cap)
            if int(now - start) > bar.n:  # one refresh a second
                bar.update(min(int(now - start), bar.total) - bar.n)
                bar.set_postfix(level=f"{level:.4g}", queue=len(s.floor), boxes=s.boxes)
            if checkpoint is not None and now - last_save > settings.checkpoint_seconds:
                _save_checkpoint(checkpoint, key, s, fixed)
                last_save = now
    s.seconds = base_seconds + (time.perf_counter() - start)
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


# ----------------------------------------------------------------------------- the set's size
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
    deadline = time.perf_counter() + seconds
    for f in (1.0, 0.95, 0.9, 0.8, 0.65, 0.5, 0.35, 0.2, 0.1, 0.05):
        t = f * lo
        if t <= 0:
            break
        left = deadline - time.perf_counter()
        if left <= 0:
            break
        # A third of what is left: an undecided large box must not take the time of the
        # smaller ones after it, which are easier to prove.
        if v_at_most(bounds, -t * w, t * w, level, left / 3) is True:
            out["inner_box_half_widths"], out["inner_box_proved"] = (t * w).tolist(), True
            break
    return out


# ----------------------------------------------------------------------------- a lander
def lyapunov_equation_P(policy: PolicyNetwork) -> Optional[np.ndarray]:
    """P with A^T P + P A = -I for the closed loop's Jacobian A at hover, or None when A
    is not Hurwitz."""
    from scipy.linalg import solve_continuous_lyapunov

    A = closed_loop_jacobian(policy, policy.spec).numpy()
    if np.linalg.eigvals(A).real.max() >= 0:
        return None
    P = solve_continuous_lyapunov(A.T, -np.eye(A.shape[0]))
    return 0.5 * (P + P.T)


def verify_lander(policy: PolicyNetwork, nnlf: NeuralLyapunov, settings: VerificationSettings,
                  tolerances: LandingTolerances, domain_lower: np.ndarray, domain_upper: np.ndarray,
                  sdp_P: Optional[np.ndarray] = None, checkpoint_dir: Optional[Path] = None,
                  progress: bool = True, log: Callable[[str], None] = print,
                  scheduler: Optional[str] = None, device=None) -> dict:
    """{candidate: record} for the candidates in ``settings.candidates``.

    The candidates share ``settings.budget_minutes``: each, in the order quadratic_half,
    quadratic_sdp, quadratic_lyapunov, nnlf (cheapest first), gets an equal share of the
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
        checkpoint_dir: where each candidate's queue is checkpointed (None: nowhere).
        scheduler: a Dask scheduler's address to bound boxes on (None: local processes).
        device: where the sampled values run ("cpu", the default, or "cuda"): the
            search's refutation samples and the cross-check of each proved set; the
            bounds are computed on the CPU.
    """
    settings.validate()
    spec = policy.spec
    total = 60.0 * settings.budget_minutes
    clock = time.perf_counter()
    P_lyap = lyapunov_equation_P(policy)
    made = {
        "nnlf": (nnlf, None),
        "quadratic_half": (QuadraticLyapunov(num_states=spec.num_states), None),
        "quadratic_lyapunov": (QuadraticLyapunov(P_lyap, spec.num_states) if P_lyap is not None else None,
                               "the closed loop's linearisation at hover is not Hurwitz"),
        "quadratic_sdp": (_sdp_candidate(sdp_P, spec), "the SOS stage found no best quadratic (its SDP failed "
                                                       "or the stage did not run)"),
    }
    out = {}
    order = [c for c in ("quadratic_half", "quadratic_sdp", "quadratic_lyapunov", "nnlf") if c in settings.candidates]
    for i, name in enumerate(order):
        per = max(total - (time.perf_counter() - clock), 0.0) / (len(order) - i)
        candidate, why_not = made[name]
        if candidate is None:
            out[name] = {"candidate": name, "sound": False, "level": 0.0, "reason": why_not, "boxes": 0,
                         "seconds": 0.0, "budget_seconds": per, "domain_lower": list(map(float, domain_lower)),
                         "domain_upper": list(map(float, domain_upper))}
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
        reserve = expected if expected <= CHECK_SHARE * per else 0.0
        rec = verify_candidate(problem, settings, per * (1 - size_share) - reserve, ck, progress, log, scheduler,
                               device)
        if rec["sound"]:
            proved_in = _scaled(problem, rec["scale"])  # the box the set was proved in
            rec.update(describe_verified_set(bounds, proved_in, rec["level"], settings, per * size_share))
            t = time.perf_counter()
            rec["sampled_check"] = sampled_check(bounds, proved_in, rec["level"], rec["inner_level"],
                                                 settings.check_samples, settings.seed + 1)
            rec["sampled_check"].update({"seconds": time.perf_counter() - t, "seconds_expected": expected,
                                         "seconds_reserved": reserve})
        else:
            rec.update({"box_fraction": 0.0, "xmc_mass": 0.0, "inner_box_half_widths": None, "inner_box_proved": False})
        if isinstance(candidate, QuadraticLyapunov):
            rec["P"] = candidate.P.numpy().tolist()
        rec["budget_seconds"] = per
        out[name] = rec
        log(f"[{spec.name}] verify {name}: {'sound' if rec['sound'] else 'not sound'}, level {rec['level']:.4g}, "
            f"inner {rec.get('inner_level', float('nan')):.3g}, {rec['boxes']} boxes in {rec['seconds']:.0f} s")
    return {name: out[name] for name in settings.candidates}


def _sdp_candidate(P, spec) -> Optional[QuadraticLyapunov]:
    if P is None:
        return None
    P = np.asarray(P, float)
    P = 0.5 * (P + P.T)
    if P.shape != (spec.num_states, spec.num_states) or np.linalg.eigvalsh(P).min() <= 0:
        return None
    return QuadraticLyapunov(P, spec.num_states)


CHECK_SHARE = 0.1
"""The most of a candidate's share that is kept for the cross-check of its proved set
[-]; a check expected to take longer is not kept for and runs past the budget. Small,
because the time kept is taken from the search: at one torch thread (each lander of
``--lander both``) the quick preset's NNLFs need their whole share, and the point mass's
does not close its first shell in it (README, "`--lander both` on two cores")."""
CHECK_PER_RAY = 20
"""States drawn along each direction by sampled_check."""
CHECK_SCAN_POINTS = 16
"""Radii of sampled_check's geometric scan along a ray, from 10^-4 of D's reach to all of it."""
CHECK_BISECTIONS = 12
"""Bisection steps after the scan: the boundary's radius to 2^-12 of a scan step (a
factor 1.85), so to 0.02 %; a state drawn beyond it has V > level and is left out."""


def sampled_check(bounds: ClosedLoopBounds, problem: CandidateProblem, level: float, rho: float, count: int,
                  seed: int = 11, per_ray: int = CHECK_PER_RAY, chunk: int = 4096) -> dict:
    """An independent sampled cross-check of a proved set {rho <= V <= level}: directions
    uniform on the sphere of the branching coordinates, and along each, ``per_ray``
    independent radii R U^(1/n) with R where the ray first leaves {V <= level} (or D);
    ``count`` states in all. Returns how many fell in the set and how many of those have
    V_dot >= 0, which a proof admits none of. ``chunk`` rays are scanned at a time: for
    the NNLF a chunk of 65,536 rays made [2 M, 300] float64 layers that spent the time on
    memory traffic (69 s for 10^6 states against 3.8 s for 10^5)."""
    spec = problem.spec
    n = spec.num_states
    rng = np.random.default_rng(seed)
    T = bounds.T.numpy()
    D_lo, D_hi = problem.domain_lower, problem.domain_upper
    inside = violations = 0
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
        if keep.any():
            worst = max(worst, float(vd[keep].max()))
    return {"samples": int(rays * per_ray), "directions": int(rays), "inside": inside, "violations": violations,
            "worst_vdot": worst}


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
