"""The reach certificate: a learned time to go W, proved by branch and bound to bring
states of the initial-condition box into the landing tolerances.

W is a Richards-shaped network (``NeuralLyapunov``: W >= 0 everywhere), fitted to the
closed loop's time to enter the target box G (the landing tolerances' inscribed box)
divided by ``ReachSettings.time_scale``. What is proved, with bounds sound in floating
point and no sample, for a level w and a rate epsilon > 0:

(i)   W_dot = dW/dx f(x, clip(pi(x))) <= -epsilon wherever W(x) <= w, x in D, x not in G;
(ii)  W > w on every box of the search that touches the boundary of D;
(iii) every proved sub-box B of the initial-condition box has max_B W <= w.

Then a trajectory of the true closed loop from a state x0 in B keeps W(x(t)) <=
W(x0) - epsilon t while it is outside G, so it cannot leave D (ii) and, since W >= 0,
it enters G, inside the landing tolerances, within max_B W / epsilon <= w / epsilon
seconds. Staying there afterwards is the funnel's claim (the V candidates), not this one.

The search (:func:`prove_reach`) is best-first on W's lower bound: a box limits the
level while it is neither inside G nor proved decreasing (or while it touches D's
boundary), and the level proved is the least lower bound of W over those boxes, so a
search stopped by its budget still proves the largest level it reached. Its budget is a
count of boxes, so a run repeats its result on any machine.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov
from certification.verification.enclosures import DTYPE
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
    layers: tuple = (32, 32)
    """W's tanh layer widths after the 6 states (Richards form, no biases) [-]."""
    time_scale: float = 10.0
    """W is fitted to (time to enter G) / time_scale [s]: W's unit."""
    horizon: float = 30.0
    """Simulated time for the labels [s]; a state that has not entered G by then is
    labelled horizon (W is pushed above the level there)."""
    step: float = 0.05
    """RK4 step of the label simulations [s] (torch, float64, the clipped policy)."""
    starts: int = 1024
    """Label trajectories per round, from D and the initial-condition box, half each."""
    offset: float = 1.0
    """Added to the label of every state outside G [s]: W then rises by offset /
    time_scale across G's faces, where a Richards-shaped W would otherwise be flat
    (W ~ x^T Q x near the target) and decrease too slowly for (i)."""
    epochs: int = 400
    """Adam steps per round of W's training [-]."""
    epsilon_fraction: float = 0.25
    """epsilon = epsilon_fraction / time_scale [W per s]: the decrease proved in (i); W
    is trained for twice that margin. The time bound is then at most
    time_scale / epsilon_fraction times W's level, in seconds."""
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


def time_to_target(policy: PolicyNetwork, X0: np.ndarray, G: tuple, horizon: float, step: float,
                   record_every: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the clipped policy's closed loop (torch, float64, RK4) from X0 [N, n_x]
    and label the states passed every ``record_every`` s with their time to enter G [s]
    (``horizon`` where the trajectory had not entered it by the horizon). Returns (states
    [M, n_x], labels [M])."""
    spec = policy.spec
    p64 = in_dtype(policy, DTYPE)
    g_lo, g_hi = (torch.as_tensor(a, dtype=DTYPE) for a in G)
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
            inside = torch.all((x >= g_lo) & (x <= g_hi), 1) & (entered >= horizon)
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


def input_scale(domain: tuple, G: tuple) -> np.ndarray:
    """W's input scale per state: 1 / sqrt(G's half-width x D's), so that G's faces sit
    at about 0.1 and D's at about 10 in W's first layer (with 1 / D's half-width, G's
    faces sat at 0.01, where a tanh network is flat and W decreased too slowly there).
    Where G is unbounded (the tilt rate) or wider than D, 1 / D's half-width."""
    d = np.maximum(np.abs(domain[0]), np.abs(domain[1]))
    g = np.minimum(np.minimum(np.abs(G[0]), np.abs(G[1])), d)  # G's unbounded sides (±DBL_MAX) read as D's
    return 1.0 / np.sqrt(g * d)


def train_time_to_go(policy: PolicyNetwork, settings: ReachSettings, X: np.ndarray, labels: np.ndarray,
                     G: tuple, domain: tuple, init: Optional[NeuralLyapunov] = None) -> tuple[NeuralLyapunov, dict]:
    """Fit W to labels / time_scale (squared error) with a hinge on the decrease
    W_dot <= -2 epsilon at the states outside G whose label is below the horizon."""
    spec = policy.spec
    if init is None:
        W = NeuralLyapunov(spec.num_states, tuple(settings.layers), input_scale=input_scale(domain, G),
                           seed=settings.seed)
    else:
        W = init
    W = W.double()
    p64 = in_dtype(policy, DTYPE)
    gen = torch.Generator().manual_seed(settings.seed)
    x = torch.as_tensor(X, dtype=DTYPE)
    g_lo, g_hi = (torch.as_tensor(a, dtype=DTYPE) for a in G)
    outside = ~torch.all((x >= g_lo) & (x <= g_hi), 1)
    y = (torch.as_tensor(labels, dtype=DTYPE) + settings.offset * outside) / settings.time_scale
    lands = torch.as_tensor(labels < settings.horizon)
    near = torch.as_tensor(labels < 1.0).to(DTYPE)
    with torch.no_grad():
        xdot = torch_dynamics(spec, x, p64.clipped(x))
    margin = 2.0 * settings.epsilon
    opt = torch.optim.Adam(W.parameters(), lr=3e-3)
    batch = min(len(x), 8192)
    log = []
    for epoch in range(settings.epochs):
        idx = torch.randint(len(x), (batch,), generator=gen)
        v, vd = W.value_and_derivative(x[idx], xdot[idx])
        fit = ((v - y[idx]) ** 2).mean()
        # The states within a second of G weigh ten times more: there W must rise across
        # G's faces, and they are few among the long trajectories' states.
        hinge_mask = (outside[idx] & lands[idx]).to(DTYPE) * (1.0 + 9.0 * near[idx])
        hinge = (torch.relu(vd + margin) * hinge_mask).sum() / hinge_mask.sum().clamp(min=1) * settings.time_scale
        loss = fit + hinge
        opt.zero_grad()
        loss.backward()
        opt.step()
        if epoch % 50 == 0 or epoch == settings.epochs - 1:
            log.append({"epoch": epoch, "fit": fit.item(), "hinge": hinge.item()})
    with torch.no_grad():
        v, vd = W.value_and_derivative(x, xdot)
        m = outside & lands
        info = {"states": int(len(x)), "fit_rmse_s": float(((v - y) ** 2).mean().sqrt()) * settings.time_scale,
                "decrease_share": float((vd[m] <= -settings.epsilon).double().mean()) if m.any() else float("nan"),
                "log": log}
    return W.float(), info


def prove_reach(bounds: ClosedLoopBounds, domain: tuple, G: tuple, epsilon: float, max_boxes: int,
                batch: int = 512, chunk: int = 128, progress: bool = True, first_level: float = 0.01,
                growth: float = 1.5) -> dict:
    """(i) and (ii) by branch and bound over D for a ladder of levels w = first_level,
    first_level * growth, ...: a level is proved when every box of the cover lies inside
    G, or has W's lower bound above w, or is proved decreasing (W_dot <= -epsilon) and
    does not touch D's boundary. Boxes undecided at the level are halved along their
    widest side (relative to D); the boxes set aside by W > w come back at the next
    level. Stops after ``max_boxes`` boxes. Returns {"level" (the largest proved, 0.0 if
    none), "boxes", "open", "open_lower", "open_upper" (the boxes undecided at the level
    tried last), "seconds"}."""
    D_lo, D_hi = (np.asarray(a, float) for a in domain)
    g_lo, g_hi = (np.asarray(a, float) for a in G)
    width = D_hi - D_lo
    start = time.perf_counter()
    n = len(D_lo)
    bar = progress_bar(total=max_boxes, desc="reach: boxes of D", enabled=progress, unit="box")

    def bound(lo_, hi_, level_):
        """(limits: the box constrains some level, its W lower bound). W's lower bound
        comes first, alone (cheap); W_dot's bound only where W may be <= the level."""
        c, r = box_from_bounds(lo_, hi_)
        out = _evaluate_np(bounds, c, r, "V_lo", chunk, in_state_coordinates=True)
        w_lo = np.where(np.isfinite(out["V_lo"]), out["V_lo"], -np.inf)  # NaN: fail closed
        inside_g = np.all((lo_ >= g_lo) & (hi_ <= g_hi), 1)
        on_edge = np.any((lo_ <= D_lo) | (hi_ >= D_hi), 1)
        decreasing = np.zeros(len(lo_), bool)
        ask = ~inside_g & ~on_edge & (w_lo <= level_)
        if ask.any():
            full = _evaluate_np(bounds, c[ask], r[ask], True, chunk, 0.0, epsilon, in_state_coordinates=True)
            decreasing[ask] = full["Vd_hi"] <= -epsilon  # False for NaN
            w_lo[ask] = np.maximum(w_lo[ask], np.where(np.isfinite(full["V_lo"]), full["V_lo"], -np.inf))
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
    # state of D with W <= level lies in G or in a box proved decreasing, off D's boundary.
    open_ = keys <= level
    return {"level": float(proved), "boxes": int(used), "open": int(open_.sum()), "open_lower": lo[open_].reshape(-1, n),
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
                  scheduler: Optional[str] = None) -> dict:
    """Train W and prove (i)-(iii) for ``settings.rounds`` counterexample-guided rounds.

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
    if np.any(ic[0] < domain[0]) or np.any(ic[1] > domain[1]):
        raise ValueError(f"{spec.name}: the initial-condition box must lie in D (the reach proof covers D only)")
    # A third each from D, the initial-condition box and the shell around G (4 x G's box,
    # the tilt rate, which G leaves free, over D's), where (i) is hardest.
    third = settings.starts // 3
    g_lo, g_hi = np.maximum(G[0], domain[0]), np.minimum(G[1], domain[1])  # G's unbounded sides cut to D
    shell = (np.maximum(4 * g_lo, domain[0]), np.minimum(4 * g_hi, domain[1]))
    X0 = np.concatenate([rng.uniform(*domain, (settings.starts - 2 * third, spec.num_states)),
                         rng.uniform(*ic, (third, spec.num_states)), rng.uniform(*shell, (third, spec.num_states))])
    X, y = time_to_target(policy, X0, G, settings.horizon, settings.step)
    W, rounds = None, []
    result = None
    for r in range(settings.rounds):
        W, info = train_time_to_go(policy, settings, X, y, G, domain, init=W)
        graph = CandidateGraph(W)
        bounds = ClosedLoopBounds(graph, policy, spec, torch.eye(spec.num_states, dtype=DTYPE))
        processes = settings.processes or torch.get_num_threads()
        bounds.start_pool(processes, scheduler)
        try:
            result = prove_reach(bounds, domain, G, settings.epsilon, settings.max_boxes, settings.batch_boxes,
                                 settings.bound_chunk, progress)
        finally:
            bounds.close_pool()
        rounds.append({"round": r, "level": result["level"], "boxes": result["boxes"], "open": result["open"],
                       "seconds": result["seconds"], "training": {k: v for k, v in info.items() if k != "log"}})
        log(f"[{spec.name}] reach round {r}: W level {result['level']:.4g} proved, {result['open']} boxes open "
            f"after {result['boxes']} ({result['seconds']:.0f} s); W fits the time to go to "
            f"{info['fit_rmse_s']:.2f} s RMS")
        if r + 1 < settings.rounds and result["open"]:
            # Counterexample-guided: the open boxes' centres (and a random state of each)
            # join the training states, labelled by simulation.
            olo, ohi = result["open_lower"], result["open_upper"]
            take = rng.choice(len(olo), min(len(olo), settings.starts), replace=False)
            extra = np.concatenate([0.5 * (olo[take] + ohi[take]), rng.uniform(olo[take], ohi[take])])
            Xe, ye = time_to_target(policy, extra, G, settings.horizon, settings.step)
            X, y = np.concatenate([X, Xe]), np.concatenate([y, ye])
    level = result["level"]
    bounds = ClosedLoopBounds(CandidateGraph(W), policy, spec, torch.eye(spec.num_states, dtype=DTYPE))
    ic_proof = prove_initial_boxes(bounds, ic, level, settings.ic_boxes, settings.bound_chunk, settings.batch_boxes)
    vol = np.prod(ic_proof["upper"] - ic_proof["lower"], 1).sum() / np.prod(ic[1] - ic[0])
    draws = rng.uniform(*ic, (settings.sampled_states, spec.num_states))
    sampled = float(np.mean(bounds.true_value(draws) <= level)) if level > 0 else 0.0
    eps = settings.epsilon
    time_bound = float(ic_proof["w_upper"].max() / eps) if len(ic_proof["w_upper"]) else None
    rec = {"sound": bool(level > 0), "level": float(level), "epsilon": eps, "time_scale": settings.time_scale,
           "time_bound": time_bound, "proved_boxes": int(len(ic_proof["lower"])),
           "proved_volume_fraction": float(vol), "sampled_fraction": sampled,
           "sampled_states": int(settings.sampled_states), "ic_boxes_bounded": ic_proof["boxes"],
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
