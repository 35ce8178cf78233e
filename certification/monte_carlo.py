"""Closed-loop Monte Carlo landings in Drake's Simulator (paper section 4.4).

Diagram per landing: lander (Drake LeafSystem) <- NeuralPolicyController (C++
MultilayerPerceptron + Saturation), with VectorLogSinks on "state" and "thrust".
All initial states come from one seeded generator. A landing counts as *landed* when,
at the end of the horizon, |position| < position_tolerance, |velocity| <
velocity_tolerance and (rigid body) |phi| < tilt_tolerance, and |phi| never exceeded
the 50 deg limit. The time to land is the first logged time after which the state
stays inside those tolerances; fuel is the integral of |u| up to that time.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np

from certification.certificates import clopper_pearson_interval, phase_plot, sampled_certificate
from certification.lyapunov import NeuralLyapunov, batched_vdot
from certification.settings import MonteCarloSettings
from controllers.campaign import single_thread_process_pool, write_json_atomic
from controllers.drake_policy import NeuralPolicyController
from controllers.policy import PolicyNetwork
from landers.systems import make_lander

LOG_PERIOD = 0.02  # s, logging period of the state and thrust


def build_closed_loop(policy: PolicyNetwork):
    """(diagram, lander, controller, state_logger, thrust_logger) for one lander + policy."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    builder = DiagramBuilder()
    lander = builder.AddNamedSystem("lander", make_lander(policy.lander))
    controller = builder.AddNamedSystem("policy", NeuralPolicyController(policy))
    builder.Connect(lander.GetOutputPort("state"), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("thrust"), lander.GetInputPort("thrust"))
    state_log = LogVectorOutput(lander.GetOutputPort("state"), builder, LOG_PERIOD)
    thrust_log = LogVectorOutput(controller.GetOutputPort("thrust"), builder, LOG_PERIOD)
    state_log.set_name("state_logger")
    thrust_log.set_name("thrust_logger")
    diagram = builder.Build()
    return diagram, lander, controller, state_log, thrust_log


class ClosedLoopSimulator:
    """Reuses one Diagram and Simulator for many landings."""

    def __init__(self, policy: PolicyNetwork):
        from pydrake.systems.analysis import Simulator

        self.spec = policy.spec
        self.diagram, self.lander, self.controller, self.state_log, self.thrust_log = build_closed_loop(policy)
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.controller.set_weights(self.context)

    def simulate(self, x0: np.ndarray, horizon: float):
        ctx = self.context
        ctx.SetTime(0.0)
        self.lander.GetMyMutableContextFromRoot(ctx).SetContinuousState(x0)
        self.state_log.FindMutableLog(ctx).Clear()
        self.thrust_log.FindMutableLog(ctx).Clear()
        self.simulator.Initialize()
        self.simulator.AdvanceTo(horizon)
        slog = self.state_log.FindLog(ctx)
        ulog = self.thrust_log.FindLog(ctx)
        return slog.sample_times().copy(), slog.data().T.copy(), ulog.data().T.copy()


def evaluate_landing(spec, s: MonteCarloSettings, t, X, U) -> dict:
    n_pos = 3 if spec.name == "point-mass" else 2
    pos = np.linalg.norm(X[:, :n_pos], axis=1)
    vel = np.linalg.norm(X[:, 3:3 + n_pos], axis=1)
    inside = (pos < s.position_tolerance) & (vel < s.velocity_tolerance)
    max_tilt = 0.0
    if spec.tilt_index is not None:
        tilt = np.abs(X[:, spec.tilt_index])
        inside &= tilt < s.tilt_tolerance
        max_tilt = float(tilt.max())
    landed = bool(inside[-1]) and (spec.tilt_index is None or max_tilt <= spec.tilt_limit)
    if landed:
        outside = np.nonzero(~inside)[0]
        k = int(outside[-1]) + 1 if len(outside) else 0
        t_land = float(t[k])
    else:
        k, t_land = len(t) - 1, float("nan")
    thrust = np.linalg.norm(U, axis=1)
    fuel = float(np.trapezoid(thrust[:k + 1], t[:k + 1])) if k > 0 else 0.0
    return {"landed": landed, "time_to_land": t_land, "fuel": fuel, "max_tilt": max_tilt,
            "final_position_error": float(pos[-1]), "final_velocity_error": float(vel[-1])}


_WORKER = {}


def _simulate_chunk(task):
    policy_path, x0s, horizons, s_dict = task
    key = policy_path
    if key not in _WORKER:
        _WORKER[key] = ClosedLoopSimulator(PolicyNetwork.load(policy_path))
    sim = _WORKER[key]
    s = MonteCarloSettings(**s_dict)
    out = []
    for x0, h in zip(x0s, horizons):
        t, X, U = sim.simulate(x0, h)
        out.append((evaluate_landing(sim.spec, s, t, X, U), t, X, U))
    return out


EXPERT_FUEL_CACHE = "expert_fuel_cache.json"
"""Per-run cache of the expert's fuel and t_f from each Monte Carlo initial state, so that
rerunning the landings after a training change does not solve the same problems again."""


def _fuel_key(lander: str, expert_settings, x0: np.ndarray) -> str:
    blob = json.dumps([lander, dataclasses.asdict(expert_settings)], sort_keys=True).encode()
    return hashlib.sha256(blob + np.ascontiguousarray(x0, dtype=np.float64).tobytes()).hexdigest()[:32]


def _read_fuel_cache(path: Optional[Path]) -> dict:
    """{key: (fuel [N s], t_f [s])}, NaN for a failed solve; {} when absent or unreadable."""
    if path is None or not path.exists():
        return {}
    try:
        nan = float("nan")
        return {k: (nan if v[0] is None else float(v[0]), nan if v[1] is None else float(v[1]))
                for k, v in json.loads(path.read_text()).items()}
    except (ValueError, TypeError, IndexError, AttributeError):
        return {}  # a damaged cache only costs the solves again


def _write_fuel_cache(path: Path, cache: dict) -> None:
    write_json_atomic(path, {k: [v[0] if np.isfinite(v[0]) else None, v[1] if np.isfinite(v[1]) else None]
                             for k, v in cache.items()})


def median_interval(values: np.ndarray, confidence: float = 0.95) -> list:
    """Distribution-free two-sided interval for the median: order statistics
    (x_(k), x_(n+1-k)) with the largest k such that P(Bin(n, 1/2) < k) <= (1 - confidence)/2.
    [nan, nan] when n is too small for the requested confidence."""
    from scipy.stats import binom

    x = np.sort(np.asarray(values, float))
    n = len(x)
    alpha = (1 - confidence) / 2
    k = 0
    while k + 1 <= n and binom.cdf(k, n, 0.5) <= alpha:
        k += 1
    if k == 0:
        return [float("nan"), float("nan")]
    return [float(x[k - 1]), float(x[n - k])]


def run_monte_carlo(policy_path: Path, nnlf_path: Path, s: MonteCarloSettings, workers: int = 1,
                    expert_settings=None, out_dir: Optional[Path] = None, progress: bool = True) -> dict:
    """Simulates ``s.landings`` closed-loop landings; returns the aggregate and per-landing rows."""
    policy = PolicyNetwork.load(policy_path)
    spec = policy.spec
    rng = np.random.default_rng(s.seed)
    x0s = spec.sample_initial_states(rng, s.landings)
    expert_fuel = np.full(s.landings, np.nan)
    expert_tf = np.full(s.landings, np.nan)
    n_expert = min(s.expert_fuel_landings, s.landings)
    if n_expert:
        from controllers.campaign import LocalProcessExecutor, SerialExecutor, solve_task

        cache_path = Path(out_dir) / EXPERT_FUEL_CACHE if out_dir is not None else None
        cache = _read_fuel_cache(cache_path)
        keys = [_fuel_key(spec.name, expert_settings, x0) for x0 in x0s[:n_expert]]
        for i, k in enumerate(keys):
            if k in cache:
                expert_fuel[i], expert_tf[i] = cache[k]
        ex = LocalProcessExecutor(workers) if workers > 1 else SerialExecutor()
        tasks = [(spec.name, dataclasses.asdict(expert_settings), i, x0s[i]) for i in range(n_expert) if keys[i] not in cache]
        bar = _bar(progress, len(tasks), "expert fuel (same x0)") if tasks else None
        for i, sol in ex.map_unordered(solve_task, tasks):
            if sol.success:
                expert_fuel[i] = float(np.trapezoid(np.linalg.norm(sol.controls, axis=1), sol.times))
                expert_tf[i] = sol.t_final
            cache[keys[i]] = (float(expert_fuel[i]), float(expert_tf[i]))
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        if tasks and cache_path is not None:
            _write_fuel_cache(cache_path, cache)
    horizons = np.where(np.isfinite(expert_tf), np.maximum(s.horizon_factor * expert_tf, s.min_horizon), 3 * s.min_horizon)
    start = time.perf_counter()
    chunks = np.array_split(np.arange(s.landings), max(1, workers * 4))
    tasks = [(str(policy_path), x0s[c], horizons[c], dataclasses.asdict(s)) for c in chunks if len(c)]
    results = []
    bar = _bar(progress, s.landings, "closed-loop landings")
    if workers > 1:
        with single_thread_process_pool(workers) as pool:
            for chunk in pool.map(_simulate_chunk, tasks):
                results.extend(chunk)
                if bar is not None:
                    bar.update(len(chunk))
    else:
        for task in tasks:
            chunk = _simulate_chunk(task)
            results.extend(chunk)
            if bar is not None:
                bar.update(len(chunk))
    if bar is not None:
        bar.close()
    sim_seconds = time.perf_counter() - start
    rows = [r[0] for r in results]
    for i, row in enumerate(rows):
        row["x0"] = x0s[i].tolist()
        row["expert_fuel"] = float(expert_fuel[i])
        row["expert_t_final"] = float(expert_tf[i])
        row["fuel_gap_pct"] = float(100 * (row["fuel"] - expert_fuel[i]) / expert_fuel[i]) if row["landed"] and np.isfinite(expert_fuel[i]) else float("nan")
    landed = sum(r["landed"] for r in rows)
    lo, hi = clopper_pearson_interval(landed, s.landings)
    gaps = np.array([r["fuel_gap_pct"] for r in rows if np.isfinite(r["fuel_gap_pct"])])
    # V_dot of the NNLF along the simulated states (the paper's closed-loop certificate).
    V = NeuralLyapunov.load(nnlf_path)
    Xall = np.concatenate([r[2] for r in results])
    vd = batched_vdot(V, spec, Xall, policy=policy)
    cert = sampled_certificate(vd, f"states logged every {LOG_PERIOD} s along {s.landings} closed-loop landings "
                               f"from the initial-condition box", 0.999)
    summary = {
        "landings": s.landings, "landed": int(landed), "landed_fraction": landed / s.landings,
        "landed_lower_95": lo, "landed_upper_95": hi,
        "fuel_gap_median_pct": float(np.median(gaps)) if len(gaps) else float("nan"),
        "fuel_gap_p95_pct": float(np.percentile(gaps, 95)) if len(gaps) else float("nan"),
        "fuel_gap_median_ci95": median_interval(gaps),
        "fuel_gap_samples": int(len(gaps)),
        "expert_fuel_landings": int(n_expert),
        "time_to_land_median": float(np.nanmedian([r["time_to_land"] for r in rows])) if landed else float("nan"),
        "max_tilt": float(max(r["max_tilt"] for r in rows)),
        "simulation_seconds": sim_seconds,
        "thresholds": {"position": s.position_tolerance, "velocity": s.velocity_tolerance,
                       "tilt": s.tilt_tolerance if spec.tilt_index is not None else None},
    }
    if out_dir is not None:
        figs = Path(out_dir) / "figures"
        figs.mkdir(parents=True, exist_ok=True)
        _history_figure(figs / "monte_carlo_histories.png", spec, results)
        phase_plot(figs / "vdot_nnlf_closed_loop.png", spec, Xall, vd, "NNLF on simulated closed-loop states")
    return {"summary": summary, "certificate": cert, "rows": rows}


def _history_figure(path, spec, results, max_lines=200):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
    for row, t, X, _ in results[:max_lines]:
        color = "tab:blue" if row["landed"] else "tab:red"
        for j in range(6):
            axes.flat[j].plot(t, X[:, j], color=color, lw=0.5, alpha=0.4)
    for j, ax in enumerate(axes.flat):
        ax.set_title(f"{spec.state_names[j]} [{spec.state_units[j]}]", fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Closed-loop Monte Carlo (Drake Simulator, MultilayerPerceptron policy); red: not landed", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _bar(progress, total, desc):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc)


def torch_rollout(policy: PolicyNetwork, x0s: np.ndarray, horizon: float, dt: float = 0.002) -> np.ndarray:
    """Batched RK4 rollout in torch (the comparison in benchmarks/monte_carlo.py)."""
    import torch

    from landers.torch_twin import torch_dynamics

    spec = policy.spec
    p = copy.deepcopy(policy).to(torch.float64)
    x = torch.as_tensor(x0s, dtype=torch.float64)
    with torch.no_grad():
        for _ in range(int(round(horizon / dt))):
            f = lambda z: torch_dynamics(spec, z, p.clipped(z))
            k1 = f(x)
            k2 = f(x + 0.5 * dt * k1)
            k3 = f(x + 0.5 * dt * k2)
            k4 = f(x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x.numpy()
