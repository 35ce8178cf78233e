"""The reach certificate: a learned time to go W, proved by branch and bound to bring
states of the initial-condition box into a target around the landing point.

The target (:class:`ReachTarget`) is the verify stage's largest sound quadratic funnel F =
{x^T P x <= c} (a Jacobian funnel, or a branch and bound's proved set with a landing-time
bound), invariant and landing in the tolerances' box G within its own time bound, or G
itself when none was proved. W is a Richards-shaped network (``NeuralLyapunov``: W >=
0 everywhere), fitted to the closed loop's time to enter the target divided by
``ReachSettings.time_scale``. What is proved, with bounds sound in floating point and no
sample, for a level w, a rate epsilon > 0 and a knee k >= 0:

(i)   W_dot = dW/dx f(x, clip(pi(x))) <= -epsilon min(1, W / k) wherever W(x) <= w, x in
      D, x not in the target, and there W >= m > 0 (the least lower bound of W over the
      boxes proved decreasing);
(ii)  W > w on every box of the search that touches the boundary of D;
(iii) every proved sub-box B of the initial-condition box has max_B W <= w.

Then a trajectory of the true closed loop from a state x0 in B keeps W(x(t)) nonincreasing
while it is outside the target, so it cannot leave D (ii), and W falls at least as fast as
y' = -epsilon min(1, y / k): it enters the target within :func:`time_bound` (max_B W) =
(max_B W - k)^+ / epsilon + (k / epsilon) ln(min(max_B W, k) / m) seconds, and G within the
funnel's bound after that. Below the knee the rate asked is proportional to W: near the
target W is quadratic-like and its rate vanishes with it.

The search (:func:`prove_reach`) is best-first on W's lower bound: a box limits the
level while it is neither inside the target nor proved decreasing (or while it touches
D's boundary), and the level proved is the least lower bound of W over those boxes, so
a search stopped by its budget still proves the largest level it reached. Its budget is
a count of boxes, so a run repeats its result on any machine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov
from certification.verification.enclosures import DTYPE, _gamma
from certification.verification.graph import CandidateGraph, ClosedLoopBounds, _evaluate_np
from certification.verification.search import box_from_bounds
from controllers.files import write_json_atomic
from controllers.policy import PolicyNetwork, in_dtype
from controllers.training_loop import progress_bar
from landers.errors import raise_first_bad
from landers.spec import LanderSpec, LandingTolerances
from landers.torch_twin import torch_dynamics


@dataclasses.dataclass
class ReachSettings:
    """The reach certificate (YAML section ``reach``)."""

    enabled: bool = True
    """Whether 'pinpoint run' trains and proves W (the ``reach`` stage)."""
    target: str = "funnel"
    """Where W brings the states: "funnel", the verify stage's sound quadratic funnel
    (:func:`funnel_target`) that holds the largest multiple of the tolerances' box, when it
    holds the whole box (invariant, and into G within its own time bound), else G; "tolerances": G, the
    tolerances' box."""
    layers: tuple = (32, 32)
    """W's tanh layer widths after the 6 states (Richards form, no biases) [-]."""
    time_scale: float = 10.0
    """W is fitted to (time to enter the target) / time_scale [s]: W's unit."""
    horizon: float = 30.0
    """Simulated time for the labels [s]; a state that has not entered the target by
    then is labelled horizon (W is pushed above the level there)."""
    step: float = 0.05
    """RK4 step of the label simulations [s] (torch, float64, the clipped policy)."""
    starts: int = 1024
    """Label trajectories per round, from D and the initial-condition box, half each."""
    offset: float = 1.0
    """Added to the label of every state outside the target [s]: the fit asks W to rise
    by offset / time_scale across the target's boundary, which a Richards-shaped W,
    quadratic-like near the target, follows only in part (the knee covers the rest)."""
    epochs: int = 400
    """Adam steps per round of W's training [-]."""
    knee: float = 0.1
    """W's level below which the decrease proved is proportional, W_dot <= -epsilon W /
    knee, rather than W_dot <= -epsilon [W units]: near the target W is quadratic-like
    and its rate vanishes with it, so a uniform rate cannot hold there. The time bound
    then adds (knee / epsilon) ln(knee / m), m W's proved least value outside the
    target in {W <= w}. 0: the uniform rate everywhere."""
    first_level: float = 1e-5
    """The first level of W the search tries; each next is 1.5 x the last [W units]. W
    is quadratic-like and small near the target, so the ladder starts low."""
    epsilon_fraction: float = 0.25
    """epsilon = epsilon_fraction / time_scale [W per s]: the decrease proved in (i)
    above the knee; W is trained for twice that margin."""
    max_boxes: int = 30000
    """Boxes bounded by each round's search of D (the budget: a count, so a run repeats
    its result on any machine) [-]."""
    ic_boxes: int = 3000
    """Boxes bounded by the search for proved sub-boxes of the initial-condition box [-]."""
    rounds: int = 2
    """Train-verify rounds: after each, the boxes the search could not close (their
    centres and corners) join W's training states (counterexample-guided)."""
    batch_boxes: int = 512
    """Boxes split per step of the search."""
    bound_chunk: int = 128
    """Boxes bounded per call of the enclosures (VerificationSettings.bound_chunk)."""
    processes: int = 0
    """Local processes that bound boxes; 0: one per torch thread."""
    sampled_states: int = 100000
    """Independent uniform draws of the initial-condition box for the sampled share."""
    seed: int = 5

    def validate(self) -> None:
        raise_first_bad("reach", self, [
            ("layers", len(self.layers) >= 1 and all(int(w) >= 6 for w in self.layers)
             and list(self.layers) == sorted(self.layers), "must be non-shrinking widths >= 6, e.g. [32, 32]"),
            ("time_scale", self.time_scale > 0, "must be > 0 [s]"),
            ("horizon", self.horizon > 0, "must be > 0 [s]"),
            ("step", 0 < self.step <= 0.1, "must be in (0, 0.1] [s]"),
            ("starts", self.starts >= 16, "must be >= 16"),
            ("epochs", self.epochs >= 1, "must be >= 1"),
            ("target", self.target in ("funnel", "tolerances"), "must be 'funnel' or 'tolerances'"),
            ("knee", self.knee >= 0, "must be >= 0 [W units] (0: the uniform rate)"),
            ("first_level", self.first_level > 0, "must be > 0 [W units]"),
            ("epsilon_fraction", 0 < self.epsilon_fraction < 1, "must be in (0, 1)"),
            ("max_boxes", self.max_boxes >= 1, "must be >= 1"),
            ("ic_boxes", self.ic_boxes >= 1, "must be >= 1"),
            ("rounds", self.rounds >= 1, "must be >= 1"),
            ("batch_boxes", self.batch_boxes >= 1, "must be >= 1"),
            ("bound_chunk", self.bound_chunk >= 1, "must be >= 1"),
            ("processes", int(self.processes) == self.processes and self.processes >= 0, "must be an integer >= 0"),
            ("sampled_states", self.sampled_states >= 1, "must be >= 1"),
        ])

    @property
    def epsilon(self) -> float:
        return self.epsilon_fraction / self.time_scale


def target_box(spec: LanderSpec, tolerances: LandingTolerances) -> tuple[np.ndarray, np.ndarray]:
    """G: the landing tolerances' inscribed box (every state in it has landed)."""
    lo, hi = tolerances.inscribed_box(spec)
    return np.asarray(lo, float), np.asarray(hi, float)


class ReachTarget:
    """The set the reach certificate brings states into: the landing tolerances' box G,
    or a proved invariant funnel F = {x^T P x <= c} (a sound quadratic funnel of the
    verify stage, :func:`funnel_target`, which brings every state of it into G within
    ``funnel_time`` s and keeps it in F). F is the default: its boundary is crossed inwards only, so the time
    to enter it is continuous, where the time to enter G jumps across G's faces at the
    states whose flow leaves G (benchmarks/reach.py compares the two)."""

    def __init__(self, G: tuple, P: Optional[np.ndarray] = None, level: float = 0.0, funnel_time: float = 0.0,
                 name: str = "the landing tolerances' box"):
        self.G = (np.asarray(G[0], float), np.asarray(G[1], float))
        self.P = None if P is None else np.asarray(P, float)
        self.level, self.funnel_time, self.name = float(level), float(funnel_time), name
        if self.P is not None:
            if not (self.level > 0 and np.all(np.linalg.eigvalsh(self.P) > 0)):
                raise ValueError("ReachTarget: a funnel needs P > 0 and a level > 0")
            self._Pabs = np.abs(self.P)
            n = self.P.shape[0]  # the 2^n vertex pattern of a box, lower (False) or upper (True) per state
            self._corners = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T.astype(bool)

    @classmethod
    def of(cls, target) -> "ReachTarget":
        """A ReachTarget from itself or from a box (lower, upper)."""
        return target if isinstance(target, ReachTarget) else cls(target)

    @property
    def is_funnel(self) -> bool:
        return self.P is not None

    def half_widths(self) -> np.ndarray:
        """The target's size per state [state units]: F's bounding box, or G's (G's
        unbounded sides read as 1)."""
        if self.is_funnel:
            return np.sqrt(self.level * np.diag(np.linalg.inv(self.P)))
        h = np.minimum(np.abs(self.G[0]), np.abs(self.G[1]))
        return np.where(np.isfinite(h) & (h < 1e300), h, 1.0)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """Whether each state x [B, n] lies in the target (sampled labels only)."""
        if self.is_funnel:
            P = torch.as_tensor(self.P, dtype=x.dtype)
            return ((x @ P) * x).sum(-1) <= self.level
        lo, hi = (torch.as_tensor(a, dtype=x.dtype) for a in self.G)
        return torch.all((x >= lo) & (x <= hi), -1)

    def boxes_inside(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Whether each box [lo, hi] [B, n] lies in the target, soundly: G's test is
        exact; F's takes x^T P x at the box's 2^n vertices (a convex function's maximum
        over a box is at one of them) plus a bound of its float64 rounding."""
        if not self.is_funnel:
            return np.all((lo >= self.G[0]) & (hi <= self.G[1]), 1)
        n = lo.shape[1]
        corners = self._corners  # [2^n, n]
        out = np.ones(len(lo), bool)
        for start in range(0, len(lo), 4096):
            l, h = lo[start:start + 4096], hi[start:start + 4096]
            X = np.where(corners[None], h[:, None, :], l[:, None, :])  # [b, 2^n, n]
            v = np.einsum("bki,ij,bkj->bk", X, self.P, X)
            err = 4.0 * _gamma(n) * np.einsum("bki,ij,bkj->bk", np.abs(X), self._Pabs, np.abs(X))
            v_hi = np.max(v + err, 1)
            out[start:start + 4096] = np.isfinite(v_hi) & (v_hi <= self.level)
        return out

    def describe(self) -> dict:
        d = {"name": self.name, "tolerances_box": {"lower": self.G[0].tolist(), "upper": [float(v) for v in self.G[1]]}}
        if self.is_funnel:
            d.update({"P": self.P.tolist(), "level": self.level, "funnel_time": self.funnel_time})
        return d


def funnel_target(G: tuple, verification: Optional[dict], containing: bool = True) -> ReachTarget:
    """The reach target from a verify stage's record: of the sound quadratic funnels
    {x^T P x <= c} with a time bound into G, the one that contains the largest multiple of
    the tolerances' box, else G itself. Two kinds qualify, per quadratic candidate:

    - its Jacobian funnel (``rec["jacobian"]``: invariant, into G within
      ``time_to_tolerances``);
    - the branch and bound's proved set, with ``rec["landing_time_bound"]`` (its own
      bound into {V <= rho}, inside G by (c), or through the Jacobian funnel proved for
      the same P: lander.landing_time_bound). By (a), V > c on the
      boundary of D_c, and the ellipsoid {V <= c} is convex and holds the target, so it
      lies whole inside D_c: (b) then makes it invariant, and its states enter G within
      that bound.

    With ``containing`` the funnel must hold the tolerances' whole box: a funnel inside G
    is reached later than G is (a landing enters G first), and one far inside G may not be
    entered within the labels' horizon at all."""
    options = []  # (tolerance box multiple, P, level, time into G, name)
    for name, rec in (verification or {}).items():
        if not isinstance(rec, dict):
            continue
        j = rec.get("jacobian") or {}
        if j.get("sound") and j.get("level", 0) > 0 and j.get("time_to_tolerances") is not None:
            options.append((j.get("tolerance_box_multiple", 0), j["P"], j["level"], j["time_to_tolerances"],
                            f"the Jacobian funnel of {name}"))
        if (rec.get("sound") and rec.get("P") is not None and rec.get("level", 0) > 0
                and rec.get("landing_time_bound") is not None):
            options.append((rec.get("tolerance_box_multiple", 0), rec["P"], rec["level"], rec["landing_time_bound"],
                            f"the proved set of {name}"))
    if containing:
        options = [o for o in options if o[0] >= 1]
    if not options:
        return ReachTarget(G)
    _, P, level, time_in, name = max(options, key=lambda o: o[0])
    return ReachTarget(G, np.asarray(P, float), float(level), float(time_in), name=name)


def time_to_target(policy: PolicyNetwork, X0: np.ndarray, target, horizon: float, step: float,
                   record_every: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the clipped policy's closed loop (torch, float64, RK4) from X0 [N, n_x]
    and label the states passed every ``record_every`` s with their time to enter the
    target [s] (a ReachTarget, or a box (lower, upper)); ``horizon`` where the trajectory
    had not entered it by the horizon. Returns (states [M, n_x], labels [M])."""
    spec = policy.spec
    p64 = in_dtype(policy, DTYPE)
    target = ReachTarget.of(target)
    x = torch.as_tensor(X0, dtype=DTYPE)
    n_steps = int(round(horizon / step))
    every = max(1, int(round(record_every / step)))
    entered = torch.full((len(x),), float(horizon), dtype=DTYPE)

    def f(s):
        return torch_dynamics(spec, s, p64.clipped(s))

    states, times = [], []
    with torch.no_grad():
        for k in range(n_steps + 1):
            t = k * step
            inside = target.contains(x) & (entered >= horizon)
            entered[inside] = t
            if k % every == 0:
                states.append(x.clone())
                times.append(t)
            if k == n_steps:
                break
            k1 = f(x)
            k2 = f(x + 0.5 * step * k1)
            k3 = f(x + 0.5 * step * k2)
            k4 = f(x + step * k3)
            x = x + step / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            x = torch.where(torch.isfinite(x), x, torch.zeros_like(x) + 1e6)
    S = torch.stack(states)  # [T, N, n]
    t = torch.as_tensor(times, dtype=DTYPE)[:, None]
    label = torch.where(entered[None] >= horizon, torch.full_like(t.expand_as(S[..., 0]), horizon),
                        torch.clamp(entered[None] - t, min=0.0))
    keep = (t <= entered[None]) | (entered[None] >= horizon)  # up to the entry
    return S[keep].numpy(), label[keep].numpy()


def input_scale(domain: tuple) -> np.ndarray:
    """W's input scale per state: 1 / D's half-width, so that W's first layer resolves
    the whole of D (scaled to the target's size, the states far out saturated it and W
    could not follow the time to go there). Near the target W is then quadratic-like
    and small, which the knee's proportional rate allows for."""
    return 1.0 / np.maximum(np.abs(domain[0]), np.abs(domain[1]))


def train_time_to_go(policy: PolicyNetwork, settings: ReachSettings, X: np.ndarray, labels: np.ndarray,
                     target, domain: tuple, init: Optional[NeuralLyapunov] = None) -> tuple[NeuralLyapunov, dict]:
    """Fit W to labels / time_scale (squared error) with a hinge on the decrease (i)
    asks, W_dot <= -2 required_rate(W), relative to that rate, at the states outside the
    target (a ReachTarget or a box) whose label is below the horizon."""
    spec = policy.spec
    target = ReachTarget.of(target)
    if init is None:
        W = NeuralLyapunov(spec.num_states, tuple(settings.layers), input_scale=input_scale(domain),
                           seed=settings.seed)
    else:
        W = init
    W = W.double()
    p64 = in_dtype(policy, DTYPE)
    gen = torch.Generator().manual_seed(settings.seed)
    x = torch.as_tensor(X, dtype=DTYPE)
    outside = ~target.contains(x)
    y = (torch.as_tensor(labels, dtype=DTYPE) + settings.offset * outside) / settings.time_scale
    lands = torch.as_tensor(labels < settings.horizon)
    near = torch.as_tensor(labels < 1.0).to(DTYPE)
    with torch.no_grad():
        xdot = torch_dynamics(spec, x, p64.clipped(x))
    opt = torch.optim.Adam(W.parameters(), lr=3e-3)
    batch = min(len(x), 8192)
    log = []
    for epoch in range(settings.epochs):
        idx = torch.randint(len(x), (batch,), generator=gen)
        v, vd = W.value_and_derivative(x[idx], xdot[idx])
        fit = ((v - y[idx]) ** 2).mean()
        # The states within a second of the target weigh ten times more: there W must rise
        # across its boundary, and they are few among the long trajectories' states.
        hinge_mask = (outside[idx] & lands[idx]).to(DTYPE) * (1.0 + 9.0 * near[idx])
        # The hinge is relative to the rate asked: below the knee that rate shrinks with W,
        # and the states near the target would otherwise weigh nothing.
        req = required_rate(v, settings.epsilon, settings.knee).clamp(min=1e-12)
        hinge = (torch.relu(vd / req + 2.0) * hinge_mask).sum() / hinge_mask.sum().clamp(min=1)
        loss = fit + hinge
        opt.zero_grad()
        loss.backward()
        opt.step()
        if epoch % 50 == 0 or epoch == settings.epochs - 1:
            log.append({"epoch": epoch, "fit": fit.item(), "hinge": hinge.item()})
    with torch.no_grad():
        v, vd = W.value_and_derivative(x, xdot)
        m = outside & lands
        # Over the states that land within the horizon: those that do not are labelled
        # the horizon (W is only pushed up there), and would rule the figure.
        info = {"states": int(len(x)), "fit_rmse_s": (float(((v - y)[lands] ** 2).mean().sqrt()) * settings.time_scale
                                                      if lands.any() else float("nan")),
                "landing_share": float(lands.double().mean()),
                "decrease_share": float((vd[m] <= -required_rate(v[m], settings.epsilon, settings.knee)).double().mean())
                if m.any() else float("nan"),
                "log": log}
    return W.float(), info


def required_rate(w, epsilon: float, knee: float):
    """The decrease (i) asks of W at value w [W/s]: epsilon, or epsilon w / knee below
    the knee (numpy arrays or torch tensors)."""
    if knee <= 0:
        return torch.full_like(w, epsilon) if isinstance(w, torch.Tensor) else np.full_like(np.asarray(w, float), epsilon)
    return epsilon * (w / knee).clip(max=1.0)


def time_bound(w0: float, epsilon: float, knee: float, floor: float) -> Optional[float]:
    """[s] from W = w0 into the target, when W_dot <= -required_rate(W) outside it and
    W >= floor there: the time of y' = -required_rate(y) from w0 down to floor, rounded
    up (None when no positive floor is proved below the knee)."""
    if knee <= 0:
        return w0 / epsilon * (1 + 1e-12)
    if w0 <= floor:
        return 0.0
    if not floor > 0:
        return None
    above = max(w0 - knee, 0.0) / epsilon
    return (above + knee / epsilon * math.log(min(w0, knee) / floor)) * (1 + 1e-12)


def prove_reach(bounds: ClosedLoopBounds, domain: tuple, target, epsilon: float, max_boxes: int,
                batch: int = 512, chunk: int = 128, progress: bool = True, first_level: float = 0.01,
                growth: float = 1.5, knee: float = 0.0) -> dict:
    """(i) and (ii) by branch and bound over D for a ladder of levels w = first_level,
    first_level * growth, ...: a level is proved when every box of the cover lies inside
    the target (a ReachTarget, or a box (lower, upper)), or has W's lower bound above w,
    or is proved decreasing (W_dot <= -required_rate(W's upper bound), W's lower bound
    > 0 when ``knee`` > 0) and does not touch D's boundary. Boxes
    undecided at the level are halved along their widest side (relative to D); the boxes
    set aside by W > w come back at the next level. Stops after ``max_boxes`` boxes.
    Returns {"level" (the largest proved, 0.0 if none), "floor" (the least W lower
    bound of the boxes proved decreasing: W >= floor on {W <= level} outside the
    target), "boxes", "open", "open_lower", "open_upper" (the boxes undecided at the
    level tried last), "seconds"}."""
    D_lo, D_hi = (np.asarray(a, float) for a in domain)
    target = ReachTarget.of(target)
    width = D_hi - D_lo
    start = time.perf_counter()
    n = len(D_lo)
    bar = progress_bar(total=max_boxes, desc="reach: boxes of D", enabled=progress, unit="box")
    floor = [np.inf]

    def bound(lo_, hi_, level_):
        """(limits: the box constrains some level, its W lower bound). W's lower bound
        comes first, alone (cheap); W_dot's bound only where W may be <= the level."""
        c, r = box_from_bounds(lo_, hi_)
        out = _evaluate_np(bounds, c, r, "V_lo", chunk, in_state_coordinates=True)
        w_lo = np.where(np.isfinite(out["V_lo"]), out["V_lo"], -np.inf)  # NaN: fail closed
        inside_g = target.boxes_inside(lo_, hi_)
        on_edge = np.any((lo_ <= D_lo) | (hi_ >= D_hi), 1)
        decreasing = np.zeros(len(lo_), bool)
        ask = ~inside_g & ~on_edge & (w_lo <= level_)
        if ask.any():
            full = _evaluate_np(bounds, c[ask], r[ask], True, chunk, 0.0, epsilon, in_state_coordinates=True)
            w_lo[ask] = np.maximum(w_lo[ask], np.where(np.isfinite(full["V_lo"]), full["V_lo"], -np.inf))
            w_hi = np.where(np.isfinite(full["V_hi"]), full["V_hi"], np.inf)
            # For every x of the box, W(x) <= w_hi, so -required_rate(w_hi) <= -required_rate(W(x)).
            ok = full["Vd_hi"] <= -required_rate(w_hi, epsilon, knee)  # False for NaN
            if knee > 0:
                ok &= w_lo[ask] > 0
            decreasing[ask] = ok
            if ok.any():
                floor[0] = min(floor[0], float(w_lo[ask][ok].min()))
        # A box not asked about (W > level on all of it) is kept as limiting: it is
        # asked again if a later level reaches its bound.
        return ~inside_g & ~decreasing, w_lo

    limits, w_lo = bound(D_lo[None], D_hi[None], first_level)
    used = 1
    lo, hi, keys = D_lo[None][limits], D_hi[None][limits], w_lo[limits]  # the boxes that limit some level
    proved, level = 0.0, first_level
    while used < max_boxes:
        undecided = keys <= level
        if not undecided.any():
            proved = level
            level *= growth
            bar.set_postfix(proved=f"{proved:.3g}", limiting=len(keys))
            if not len(keys) or level > 1e6:
                break
            continue
        idx = np.flatnonzero(undecided)
        if len(idx) > batch:  # the widest first
            vol = np.sum(np.log((hi[idx] - lo[idx]) / width), 1)
            idx = idx[np.argpartition(-vol, batch - 1)[:batch]]
        k = min(len(idx), max(1, (max_boxes - used) // 2))
        idx = idx[:k]
        rest = np.ones(len(keys), bool)
        rest[idx] = False
        plo, phi = lo[idx], hi[idx]
        dims = np.argmax((phi - plo) / width, 1)
        j = np.arange(k)
        mid = 0.5 * (plo[j, dims] + phi[j, dims])
        lo1, hi1, lo2, hi2 = plo.copy(), phi.copy(), plo.copy(), phi.copy()
        hi1[j, dims] = mid
        lo2[j, dims] = mid
        clo, chi = np.concatenate([lo1, lo2]), np.concatenate([hi1, hi2])
        lim, w = bound(clo, chi, level)
        used += len(clo)
        bar.update(len(clo))
        lo = np.concatenate([lo[rest], clo[lim]])
        hi = np.concatenate([hi[rest], chi[lim]])
        keys = np.concatenate([keys[rest], w[lim]])
    bar.close()
    # The level proved is one whose every limiting box has W > level on all of it: every
    # state of D with W <= level lies in the target or in a box proved decreasing, off
    # D's boundary, where W >= floor.
    open_ = keys <= level
    return {"level": float(proved), "floor": float(floor[0]), "boxes": int(used), "open": int(open_.sum()), "open_lower": lo[open_].reshape(-1, n),
            "open_upper": hi[open_].reshape(-1, n), "seconds": time.perf_counter() - start, "level_tried": float(level)}


def prove_initial_boxes(bounds: ClosedLoopBounds, box: tuple, level: float, max_boxes: int, chunk: int = 128,
                        batch: int = 512) -> dict:
    """(iii): sub-boxes of the initial-condition box with max W <= level, by branch and
    bound on W's upper bound (a box whose lower bound exceeds the level is given up)."""
    b_lo, b_hi = (np.asarray(a, float) for a in box)
    width = b_hi - b_lo
    proved_lo, proved_hi, proved_w = [], [], []
    lo, hi = b_lo[None].copy(), b_hi[None].copy()
    used = 0
    if not level > 0:
        return {"lower": np.zeros((0, len(b_lo))), "upper": np.zeros((0, len(b_lo))), "w_upper": np.zeros(0),
                "boxes": 0}
    while len(lo) and used < max_boxes:
        c, r = box_from_bounds(lo, hi)
        out = _evaluate_np(bounds, c, r, False, chunk, in_state_coordinates=True)
        used += len(lo)
        w_hi = np.where(np.isfinite(out["V_hi"]), out["V_hi"], np.inf)
        w_lo = np.where(np.isfinite(out["V_lo"]), out["V_lo"], -np.inf)
        done = w_hi <= level
        proved_lo.append(lo[done])
        proved_hi.append(hi[done])
        proved_w.append(w_hi[done])
        undecided = ~done & ~(w_lo > level)
        lo, hi = lo[undecided], hi[undecided]
        if not len(lo):
            break
        # Split the boxes nearest proof first (smallest upper bound).
        order = np.argsort(w_hi[undecided])[:batch]
        lo, hi = lo[order], hi[order]
        dims = np.argmax((hi - lo) / width, 1)
        idx = np.arange(len(lo))
        mid = 0.5 * (lo[idx, dims] + hi[idx, dims])
        lo1, hi1, lo2, hi2 = lo.copy(), hi.copy(), lo.copy(), hi.copy()
        hi1[idx, dims] = mid
        lo2[idx, dims] = mid
        lo, hi = np.concatenate([lo1, lo2]), np.concatenate([hi1, hi2])
    n = len(b_lo)
    return {"lower": np.concatenate(proved_lo) if proved_lo else np.zeros((0, n)),
            "upper": np.concatenate(proved_hi) if proved_hi else np.zeros((0, n)),
            "w_upper": np.concatenate(proved_w) if proved_w else np.zeros(0), "boxes": int(used)}


def certify_reach(policy: PolicyNetwork, settings: ReachSettings, tolerances: LandingTolerances,
                  folder: Optional[Path] = None, progress: bool = True, log: Callable[[str], None] = print,
                  scheduler: Optional[str] = None, target: Optional[ReachTarget] = None) -> dict:
    """Train W and prove (i)-(iii) for ``settings.rounds`` counterexample-guided rounds,
    into ``target`` (default: the tolerances' box G; :func:`funnel_target` picks a proved
    funnel). With a funnel, the landing-time bound adds the funnel's own bound into G.

    Writes W to ``folder``/reach_W.pt and the proved sub-boxes of the initial-condition
    box to ``folder``/reach_boxes.json ({"lower": [[...]], "upper": [[...]]}). Returns the
    report's ``reach`` record."""
    settings.validate()
    spec = policy.spec
    start = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    domain = (np.asarray(spec.domain_lower, float), np.asarray(spec.domain_upper, float))
    ic = (np.asarray(spec.box_lower, float), np.asarray(spec.box_upper, float))
    G = target_box(spec, tolerances)
    target = ReachTarget(G) if target is None else target
    if np.any(ic[0] < domain[0]) or np.any(ic[1] > domain[1]):
        raise ValueError(f"{spec.name}: the initial-condition box must lie in D (the reach proof covers D only)")
    # A third each from D, the initial-condition box and the shell around the target (4 x
    # its box, cut to D's), where (i) is hardest.
    third = settings.starts // 3
    h = np.minimum(target.half_widths(), domain[1])
    shell = (np.maximum(-4 * h, domain[0]), np.minimum(4 * h, domain[1]))
    X0 = np.concatenate([rng.uniform(*domain, (settings.starts - 2 * third, spec.num_states)),
                         rng.uniform(*ic, (third, spec.num_states)), rng.uniform(*shell, (third, spec.num_states))])
    X, y = time_to_target(policy, X0, target, settings.horizon, settings.step)
    W, rounds = None, []
    result = None
    for r in range(settings.rounds):
        W, info = train_time_to_go(policy, settings, X, y, target, domain, init=W)
        graph = CandidateGraph(W)
        bounds = ClosedLoopBounds(graph, policy, spec, torch.eye(spec.num_states, dtype=DTYPE))
        processes = settings.processes or torch.get_num_threads()
        bounds.start_pool(processes, scheduler)
        try:
            result = prove_reach(bounds, domain, target, settings.epsilon, settings.max_boxes, settings.batch_boxes,
                                 settings.bound_chunk, progress, first_level=settings.first_level, knee=settings.knee)
        finally:
            bounds.close_pool()
        rounds.append({"round": r, "level": result["level"], "boxes": result["boxes"], "open": result["open"],
                       "seconds": result["seconds"], "training": {k: v for k, v in info.items() if k != "log"}})
        log(f"[{spec.name}] reach round {r}: W level {result['level']:.4g} proved, {result['open']} boxes open "
            f"after {result['boxes']} ({result['seconds']:.0f} s); W fits the time to go to "
            f"{info['fit_rmse_s']:.2f} s RMS on the {100 * info['landing_share']:.0f} % of its states that land")
        if r + 1 < settings.rounds and result["open"]:
            # Counterexample-guided: the open boxes' centres (and a random state of each)
            # join the training states, labelled by simulation.
            olo, ohi = result["open_lower"], result["open_upper"]
            take = rng.choice(len(olo), min(len(olo), settings.starts), replace=False)
            extra = np.concatenate([0.5 * (olo[take] + ohi[take]), rng.uniform(olo[take], ohi[take])])
            Xe, ye = time_to_target(policy, extra, target, settings.horizon, settings.step)
            X, y = np.concatenate([X, Xe]), np.concatenate([y, ye])
    level = result["level"]
    bounds = ClosedLoopBounds(CandidateGraph(W), policy, spec, torch.eye(spec.num_states, dtype=DTYPE))
    ic_proof = prove_initial_boxes(bounds, ic, level, settings.ic_boxes, settings.bound_chunk, settings.batch_boxes)
    vol = np.prod(ic_proof["upper"] - ic_proof["lower"], 1).sum() / np.prod(ic[1] - ic[0])
    draws = rng.uniform(*ic, (settings.sampled_states, spec.num_states))
    sampled = float(np.mean(bounds.true_value(draws) <= level)) if level > 0 else 0.0
    # Whether the level says anything beyond the target: draws of the shell around it
    # (4 x its box, outside it) that lie in {W <= w}. 0 means the proved set outside the
    # target is, as far as these draws see, empty.
    shell_draws = rng.uniform(*shell, (settings.sampled_states, spec.num_states))
    shell_draws = shell_draws[~target.contains(torch.as_tensor(shell_draws)).numpy()]
    shell_share = (float(np.mean(bounds.true_value(shell_draws) <= level)) if level > 0 and len(shell_draws)
                   else 0.0)
    eps = settings.epsilon
    # From a proved sub-box, the target within time_bound(max W); G within the funnel's
    # own bound after that (0 when the target is G).
    floor = result["floor"]
    reach_time = (time_bound(float(ic_proof["w_upper"].max()), eps, settings.knee, floor)
                  if len(ic_proof["w_upper"]) else None)
    landing_bound = None if reach_time is None else reach_time + target.funnel_time
    rec = {"sound": bool(level > 0), "level": float(level), "epsilon": eps, "time_scale": settings.time_scale,
           "time_bound": landing_bound, "time_to_target": reach_time, "knee": settings.knee,
           "floor": floor if math.isfinite(floor) else None,  # None: no box needed the decrease
           "target": target.describe(),
           "proved_boxes": int(len(ic_proof["lower"])),
           "proved_volume_fraction": float(vol), "sampled_fraction": sampled,
           "sampled_states": int(settings.sampled_states), "ic_boxes_bounded": ic_proof["boxes"],
           "shell_fraction": shell_share, "shell_states": int(len(shell_draws)),
           "target_box": {"lower": G[0].tolist(), "upper": [float(v) for v in G[1]]},
           "rounds": rounds, "seconds": time.perf_counter() - start, "boxes_file": None}
    if folder is not None:
        folder = Path(folder)
        W.save(folder / "reach_W.pt", {"time_scale": settings.time_scale, "level": level, "epsilon": eps})
        write_json_atomic(folder / "reach_boxes.json", {"num_states": spec.num_states, "lower": ic_proof["lower"].tolist(),
                                                        "upper": ic_proof["upper"].tolist(),
                                                        "w_upper": ic_proof["w_upper"].tolist()})
        rec["boxes_file"] = "reach_boxes.json"
    return rec


def read_boxes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [K, n_x] of a reach_boxes.json (K may be 0)."""
    d = json.loads(Path(path).read_text())
    n = int(d.get("num_states", len(d["lower"][0]) if d["lower"] else 0))
    return np.asarray(d["lower"], float).reshape(-1, n), np.asarray(d["upper"], float).reshape(-1, n)
