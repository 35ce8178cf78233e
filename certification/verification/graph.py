"""The closed loop as enclosure code, and the pool that bounds boxes.

The graph bounded is the one the Drake controller runs: the policy's float64 layers
with its normalisation and hover pin folded in (``PolicyNetwork.affine_layers``), the
saturation, the lander's own equations (``LanderSpec.derivatives``, called with
enclosures, sin and cos included) and the candidate's forward-mode derivative.
"""

from __future__ import annotations

import copy
import hashlib
from typing import Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov, PolynomialLyapunov, QuadraticLyapunov
from certification.verification.enclosures import (DTYPE, AffineForm, _gamma, EnclosureMath, QuadraticForm, TaylorForm,
                                                   sum_of_products, tighten_many)
from controllers.policy import PolicyNetwork, in_dtype
from controllers.training_loop import compute_device, retain_freed_memory
from landers.spec import LanderSpec
from landers.torch_twin import torch_dynamics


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
        elif isinstance(candidate, PolynomialLyapunov):
            M = candidate.M.detach().to(DTYPE)
            self.Lt = torch.linalg.cholesky(M).T.contiguous()  # V = |L^T y(x)|^2
            self.I, self.J = candidate.I.clone(), candidate.J.clone()
            self.Q = candidate.P.detach().to(DTYPE)
            self.kind = "polynomial"
        else:
            raise TypeError(f"no bound graph for {type(candidate).__name__}")
        self.module = in_dtype(candidate, DTYPE)

    def _lift(self, x: AffineForm) -> AffineForm:
        """y = [x; x_i x_j] as enclosures (the products: AffineForm.product)."""
        return type(x).stack([x, x.columns(self.I).product(x.columns(self.J))])

    def value(self, x: AffineForm) -> QuadraticForm:
        if self.kind == "quadratic":
            w = x.matmul(self.Lt)
            return sum_of_products(w, w)
        if self.kind == "polynomial":
            w = self._lift(x).matmul(self.Lt)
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
        if self.kind == "polynomial":
            xi, xj, fi, fj = x.columns(self.I), x.columns(self.J), f.columns(self.I), f.columns(self.J)
            y = type(x).stack([x, xi.product(xj)])
            ydot = type(x).stack([f, fi.product(xj) + xi.product(fj)])
            w = y.matmul(self.Lt)
            return sum_of_products(w, w), sum_of_products(w, ydot.matmul(self.Lt)).scale(2.0)
        h, dh = x.scale(self.scale), f.scale(self.scale)
        for W in self.weights:
            h, slope = h.matmul(W).tanh_and_slope()  # slope = 1 - tanh^2
            dh = slope * dh.matmul(W)
        return sum_of_products(h, h), sum_of_products(h, dh).scale(2.0)


ERROR_SHARE_KINDS = ("quadratic", "polynomial")
"""The candidates whose split score (ClosedLoopBounds.split_score) shares V_dot's
relaxation error among the box's coordinates under split_error_share "quadratics" (the
default): those branched in whitened coordinates (search._branching_map), where a side's
width means the same in every coordinate. benchmarks/split_rule.py measures the rule; on
the NNLF, branched in rescaled states ("all"), it proved the same levels there."""


class ClosedLoopBounds:
    """Sound bounds of V and V_dot over boxes of the coordinates z, x = T z."""

    def __init__(self, graph: CandidateGraph, policy: PolicyNetwork, spec: LanderSpec, T: torch.Tensor,
                 intervals_only: bool = False, order: int = 2, sample_device=None, split_error_share: str = "quadratics"):
        """``order``: 2 for second-order enclosures (TaylorForm), 1 for affine forms;
        ``intervals_only``: plain interval arithmetic (the same operations with no box
        coordinates), the baseline benchmarks/verification.py compares against;
        ``sample_device``: where the sampled values (:meth:`true_value`,
        :meth:`true_values`: refutation and the cross-check) are computed ("cpu", the
        default, or "cuda"); the bounds are always computed on the CPU;
        ``split_error_share``: which kinds :meth:`split_score` shares the error for,
        "quadratics" (ERROR_SHARE_KINDS), "all" or "none"
        (VerificationSettings.split_error_share)."""
        self.graph, self.spec, self.intervals_only, self.order = graph, spec, intervals_only, order
        if split_error_share not in ("quadratics", "all", "none"):
            raise ValueError(f"split_error_share must be 'quadratics', 'all' or 'none', got {split_error_share!r}")
        self.error_share = split_error_share == "all" or (split_error_share == "quadratics"
                                                           and graph.kind in ERROR_SHARE_KINDS)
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
        """(the form of x = T z over the boxes zc +- zr, x's lower and upper bounds). The
        rounding of T zc and of T's columns times zr, at most gamma_d (|T| |zc| + rad),
        goes into the form's radius, so that it holds the exact image of each box."""
        xc = zc @ T.T
        xm = T[None] * zr[:, None, :]
        rad = xm.abs().sum(-1)
        err = _gamma(T.shape[1]) * (zc.abs() @ T.abs().T + rad) + 1e-300
        if self.intervals_only:
            return AffineForm.constant(xc, 0, rad + err), xc - rad - err, xc + rad + err
        form = TaylorForm if order == 2 else AffineForm
        return form.affine_input(xc, xm, err), xc - rad - err, xc + rad + err

    def thrust(self, x: AffineForm) -> AffineForm:
        h = x
        for W, b in self.layers[:-1]:
            h = h.matmul(W, b).tanh()
        W, b = self.layers[-1]
        # The policy's relaxation errors become symbols of their own, so that V's layers
        # carry them with their signs (a layer would otherwise multiply them by |W|).
        return h.matmul(W, b).clip(self.u_lo, self.u_hi).with_fresh_symbols()

    def evaluate(self, zc: torch.Tensor, zr: torch.Tensor, with_vdot=True, rho: float = 0.0,
                 delta: Optional[float] = 0.0, in_state_coordinates: bool = False, chunk: Optional[int] = None,
                 rate: float = 0.0) -> dict:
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
        ``in_state_coordinates`` the boxes are in x itself (T = I). With ``rate`` lambda > 0,
        Vd_hi bounds V_dot + lambda V, from one form over the box's symbols (the decay rate
        a search asks for: VerificationSettings.rate_fraction), tighter than V_dot's bound
        plus lambda times V's, and the split score is that form's."""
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
        if rate:
            Vd = Vd.plus_scaled(V, float(rate))
        _, vd_hi = Vd.interval_bounds()
        every = delta is None  # no decision to take: V_dot's and V's bounds tightened in full, on every box
        vd_hi, v_hi = tighten_many([(Vd, vd_hi, None if every else vd_hi > -delta, None if every else -delta, "upper"),
                                    (V, v_hi, (v_hi >= rho) & (v_lo < rho), rho, "upper")])  # V_hi: read against rho
        v_lo, = tighten_many([(V, v_lo, None if every else vd_hi > -delta, None, "lower")])
        out["V_lo"], out["V_hi"], out["Vd_hi"] = v_lo, v_hi, vd_hi
        out["score"] = self.split_score(Vd, zr)
        return out

    def split_score(self, Vd: QuadraticForm, zr: torch.Tensor) -> torch.Tensor:
        """Per box [B] and coordinate [d], how much splitting there should lower V_dot's
        bound: V_dot's sensitivity to the box's own coordinates and, where
        ``split_error_share`` asks for it (by default for ERROR_SHARE_KINDS), a share of
        its relaxation error (the fresh symbols' |g| and the remainder r, which the
        sensitivity does not read) in proportion to each side's squared half-width (a
        second-order enclosure's error grows with the square of the widths it relaxes).
        Far from the target that error can be most of V_dot's bound, and the sensitivity
        alone then splits the narrow sides of a box (docs/verification.md). Where a box is
        split never bears on soundness."""
        d = zr.shape[1]
        score = Vd.sensitivity()[:, :d]
        if self.error_share:
            error = Vd.g[:, d:].abs().sum(-1) + Vd.r
            w2 = zr.to(score.dtype) ** 2
            share = w2 / w2.sum(-1, keepdim=True).clamp(min=torch.finfo(score.dtype).tiny)
            score = score + torch.nan_to_num(error, nan=0.0, posinf=0.0)[:, None] * share
        return score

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



BOXES_BOUNDED = [0]
"""Every box bounded through _evaluate_np in this process, its pool's parts included:
the work a box budget (search.BudgetClock) counts."""


def _evaluate_np(bounds: ClosedLoopBounds, zc: np.ndarray, zr: np.ndarray, with_vdot: bool, chunk: int,
                 rho: float = 0.0, delta: float = 0.0, in_state_coordinates: bool = False, rate: float = 0.0) -> dict:
    """``bounds.evaluate`` over numpy boxes, ``chunk`` boxes per call. With a pool
    (ClosedLoopBounds.start_pool) and more than one chunk, the boxes are cut into
    contiguous parts, one per process: this one bounds the first while the workers bound
    the others. Each box's bounds are its own, so the result is the serial one up to
    float64 rounding."""
    BOXES_BOUNDED[0] += len(zc)
    pool = bounds._workers() if len(zc) > chunk else None
    if pool is None:
        return _evaluate_here(bounds, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates, rate)
    count = min(pool.parts, -(-len(zc) // chunk))  # no part smaller than a chunk's worth
    cuts = np.linspace(0, len(zc), count + 1).astype(int)
    futures = [pool.submit(zc[a:b], zr[a:b], with_vdot, chunk, rho, delta, in_state_coordinates, rate)
               for a, b in zip(cuts[1:-1], cuts[2:])]
    parts = [_evaluate_here(bounds, zc[:cuts[1]], zr[:cuts[1]], with_vdot, chunk, rho, delta, in_state_coordinates,
                            rate)]
    parts += [f.result() for f in futures]
    bounds.boxes_bounded += len(zc) - cuts[1]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _evaluate_here(bounds, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates, rate=0.0) -> dict:
    with torch.no_grad():
        out = bounds.evaluate(torch.as_tensor(zc), torch.as_tensor(zr), with_vdot, rho, delta, in_state_coordinates,
                              chunk=chunk, rate=rate)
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


def _worker_evaluate(zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates, rate) -> dict:
    return _evaluate_here(_WORKER_BOUNDS["local"], zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates, rate)


def _dask_evaluate(payload: bytes, key: str, zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates,
                   rate) -> dict:
    """Dask task: one part of a call, on one worker thread, with the bounds of ``key``
    (unpickled at the worker's first task for them; earlier candidates' are dropped)."""
    import pickle

    if key not in _WORKER_BOUNDS:
        _WORKER_BOUNDS.clear()
        retain_freed_memory()
        _WORKER_BOUNDS[key] = pickle.loads(payload)
    torch.set_num_threads(1)
    return _evaluate_here(_WORKER_BOUNDS[key], zc, zr, with_vdot, chunk, rho, delta, in_state_coordinates, rate)


