"""Closed-loop Monte Carlo landings in Drake's Simulator (paper section 4.4).

Diagram per landing: lander (Drake LeafSystem) <- NeuralPolicyController (C++
MultilayerPerceptron + Saturation), with VectorLogSinks on "state" and "thrust".
The initial states are independent uniform draws from the initial-condition box:
the first ones can be the initial states of expert trajectories already solved (the
campaign's held-out test split, an :class:`ExpertReference`), whose fuel then serves for
the fuel gap; the rest come from one seeded generator. A landing counts as *landed* when,
at the end of the horizon, the state is inside the landing tolerances
(:class:`landers.spec.LandingTolerances`) and |phi| never exceeded the tilt limit. The
time to land is the first logged time after which the state stays inside those
tolerances; fuel is the integral of |u| up to that time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np

from certification.certificates import clopper_pearson_interval, sampled_certificate
from certification.lyapunov import NeuralLyapunov, batched_vdot
from controllers.drake_policy import NeuralPolicyController
from controllers.expert import trajectory_cost
from controllers.files import write_json_atomic
from controllers.parallel import Executor, SerialExecutor, local_executor
from controllers.policy import PolicyNetwork, in_dtype
from controllers.training_loop import module_device, progress_bar
from landers.errors import raise_first_bad
from landers.spec import LandingTolerances, get_spec
from landers.systems import make_lander

LOG_PERIOD = 0.02  # s, logging period of the state and thrust


@dataclasses.dataclass
class MonteCarloSettings:
    """Closed-loop landings from the initial-condition box (YAML section ``monte_carlo``)."""

    landings: int = 200
    """Closed-loop landings from the initial-condition box (paper: 1,000)."""
    seed: int = 2024
    horizon_factor: float = 3.0
    """Simulate a reference landing up to horizon_factor x its expert's t_f (at least
    min_horizon), a drawn one for 3 x min_horizon (see reference_landings) [-]."""
    min_horizon: float = 10.0
    """Shortest simulated horizon [s]."""
    position_tolerance: float = 0.1
    """Landed: final |position| below this [m] ..."""
    velocity_tolerance: float = 0.1
    """... and final |velocity| below this [m/s] ..."""
    tilt_tolerance: float = 0.0873
    """... and (rigid body) final |phi| below this [rad] (5 deg), never beyond the 50 deg limit."""
    expert_fuel_landings: int = 1000
    """Solve the expert from the initial states of the first this-many landings for the
    fuel gap (0: none). The rest still count for the landed fraction and the closed-loop
    certificate; the report gives the gap's sample size and a 95 % interval on its median."""
    reference_landings: int = 1000
    """At most this many of the first landings start from an expert reference's initial
    states (the campaign's held-out test split) and take its fuel and t_f; the others are
    the seeded draws, whose expert is solved for the fuel gap when they are among the
    first ``expert_fuel_landings``. A landing's horizon is horizon_factor x the
    reference's t_f (at least min_horizon) for a reference landing, and 3 x min_horizon
    for a drawn one whether or not its expert is solved, so that how many fuel gaps are
    taken does not change what is simulated and logged."""

    def validate(self) -> None:
        raise_first_bad("monte_carlo", self, [
            ("landings", self.landings >= 1, "must be >= 1"),
            ("horizon_factor", self.horizon_factor > 0, "must be > 0"),
            ("min_horizon", self.min_horizon > 0, "must be > 0 s"),
            ("position_tolerance", self.position_tolerance > 0, "must be > 0 m"),
            ("velocity_tolerance", self.velocity_tolerance > 0, "must be > 0 m/s"),
            ("tilt_tolerance", self.tilt_tolerance > 0, "must be > 0 rad"),
            ("expert_fuel_landings", self.expert_fuel_landings >= 0, "must be >= 0 (0 skips the fuel gap)"),
            ("reference_landings", self.reference_landings >= 0, "must be >= 0 (0: every landing a seeded draw)"),
        ])

    def tolerances(self) -> LandingTolerances:
        """The landing tolerances these settings judge a landing by."""
        return LandingTolerances(self.position_tolerance, self.velocity_tolerance, self.tilt_tolerance)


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
    diagram.set_name("closed_loop")
    return diagram, lander, controller, state_log, thrust_log


class ClosedLoopSimulator:
    """Reuses one Diagram and Simulator for many landings, each from a fresh integrator.

    The Simulator's error-controlled integrator (Drake's default, RK3) carries its step
    size from one AdvanceTo to the next, so a landing simulated after another would differ
    in its last digits from the same landing simulated first, and a Monte Carlo's numbers
    would depend on which worker ran which landings in which order. Each landing therefore
    starts from a new integrator with the default's settings."""

    def __init__(self, policy: PolicyNetwork):
        from pydrake.systems.analysis import Simulator

        self.spec = policy.spec
        self.diagram, self.lander, self.controller, self.state_log, self.thrust_log = build_closed_loop(policy)
        self.simulator = Simulator(self.diagram)
        integrator = self.simulator.get_integrator()
        self._max_step, self._accuracy = integrator.get_maximum_step_size(), integrator.get_target_accuracy()
        self._initial_step = integrator.get_initial_step_size_target()
        self.context = self.simulator.get_mutable_context()
        self.controller.set_weights(self.context)

    def simulate(self, x0: np.ndarray, horizon: float):
        """(times [T] s, states [T, n_x], thrust [T, n_u] N) of one landing from x0."""
        from pydrake.systems.analysis import ResetIntegratorFromFlags

        ctx = self.context
        ctx.SetTime(0.0)
        self.lander.GetMyMutableContextFromRoot(ctx).SetContinuousState(x0)
        self.state_log.FindMutableLog(ctx).Clear()
        self.thrust_log.FindMutableLog(ctx).Clear()
        integrator = ResetIntegratorFromFlags(self.simulator, "runge_kutta3", self._max_step)
        integrator.set_target_accuracy(self._accuracy)
        integrator.request_initial_step_size_target(self._initial_step)
        self.simulator.Initialize()
        self.simulator.AdvanceTo(horizon)
        slog = self.state_log.FindLog(ctx)
        ulog = self.thrust_log.FindLog(ctx)
        return slog.sample_times().copy(), slog.data().T.copy(), ulog.data().T.copy()


def evaluate_landing(spec, tolerances: LandingTolerances, t, X, U) -> dict:
    """Landed, time to land [s], fuel to land [N s] and the final errors of one logged landing."""
    pos = np.linalg.norm(X[:, list(spec.position_indices)], axis=1)
    vel = np.linalg.norm(X[:, list(spec.velocity_indices)], axis=1)
    inside = tolerances.inside(spec, X)
    max_tilt = 0.0
    if spec.tilt_index is not None:
        max_tilt = float(np.abs(X[:, spec.tilt_index]).max())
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



def funnel_landings(policy: PolicyNetwork, P: np.ndarray, level: float, tolerances: LandingTolerances,
                    count: int, horizon: float, seed: int = 0, inner_level: Optional[float] = None) -> dict:
    """A Drake cross-check of a proved funnel {x^T P x <= level}: ``count`` landings in
    Drake's Simulator from independent uniform draws of its boundary x^T P x = level (the
    states farthest out in V, the slowest to land by the proof's own argument), each run
    ``horizon`` s. Returns the draws' count, how many landed (evaluate_landing), the
    slowest time to land [s] and the largest V / level met along the logged landings
    (above 1: a landing left the set, which the proof excludes). With ``inner_level`` rho,
    also the slowest first time [s] a logged state has x^T P x <= rho (None where one
    never did), which a proof's time bound into {V <= rho} must exceed. Samples, not a
    proof: they can refute a funnel or its time bound, never prove them."""
    P = np.asarray(P, float)
    L = np.linalg.cholesky(P)  # P = L L^T: x = sqrt(level) L^-T u with |u| = 1 gives x^T P x = level
    u = np.random.default_rng(seed).standard_normal((int(count), P.shape[0]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    X0 = np.sqrt(level) * np.linalg.solve(L.T, u.T).T
    sim = ClosedLoopSimulator(policy)
    times, inner_times, landed, v_max = [], [], 0, 0.0
    for x0 in X0:
        t, X, U = sim.simulate(x0, horizon)
        ev = evaluate_landing(sim.spec, tolerances, t, X, U)
        landed += ev["landed"]
        times.append(ev["time_to_land"])
        v = np.einsum("ti,ij,tj->t", X, P, X)
        v_max = max(v_max, float(np.max(v)) / level)
        if inner_level is not None:
            hit = np.nonzero(v <= inner_level)[0]
            inner_times.append(float(t[hit[0]]) if len(hit) else np.inf)
    times = np.asarray(times, float)
    out = {"states": int(count), "landed": int(landed), "horizon": float(horizon),
           "slowest_time_to_land": float(np.nanmax(times)) if np.isfinite(times).any() else None,
           "max_v_over_level": v_max, "sampling": "uniform directions u, x = sqrt(level) L^-T u, P = L L^T"}
    if inner_level is not None:
        out.update({"inner_level": float(inner_level), "reached_inner": int(np.isfinite(inner_times).sum()),
                    "slowest_time_to_inner": float(max(inner_times)) if np.isfinite(inner_times).all() else None})
    return out

_WORKER = {}


def _simulate_chunk(task):
    """Worker entry point: (chunk index, policy file bytes, x0s, horizons, tolerances dict)
    -> (chunk index, [(row, t, X, U), ...]). The policy travels as bytes, so a cluster
    worker needs no shared file system; each worker builds its Diagram once per policy."""
    index, policy_bytes, x0s, horizons, tol = task
    key = hashlib.sha256(policy_bytes).hexdigest()
    if key not in _WORKER:
        _WORKER.clear()
        _WORKER[key] = ClosedLoopSimulator(PolicyNetwork.load(policy_bytes))
    sim = _WORKER[key]
    tolerances = LandingTolerances(**tol)
    out = []
    for x0, h in zip(x0s, horizons):
        t, X, U = sim.simulate(x0, h)
        out.append((evaluate_landing(sim.spec, tolerances, t, X, U), t, X, U))
    return index, out


EXPERT_FUEL_CACHE = "expert_fuel_cache.json"
"""Per-run cache of the expert's fuel and t_f from each Monte Carlo initial state, so that
rerunning the landings after a training change does not solve the same problems again."""


def _fuel_key(lander: str, expert_settings, x0: np.ndarray) -> str:
    blob = json.dumps([lander, dataclasses.asdict(expert_settings)], sort_keys=True).encode()
    return hashlib.sha256(blob + np.ascontiguousarray(x0, dtype=np.float64).tobytes()).hexdigest()[:32]


def read_fuel_cache(path: Optional[Path]) -> tuple[dict, str]:
    """({key: (fuel [N s], t_f [s])}, status). NaN stands for a failed solve. The status
    is "none", "read", or, for a damaged file, what was done with it: it is moved to
    ``<name>.damaged`` and the solves are made again."""
    if path is None or not path.exists():
        return {}, "none"
    try:
        return _load_fuel_cache(path), "read"
    except (ValueError, TypeError, IndexError, AttributeError, KeyError) as err:
        damaged = path.with_name(path.name + ".damaged")
        os.replace(path, damaged)
        return {}, f"damaged ({type(err).__name__}); moved to {damaged.name}, the expert solves were made again"


def _load_fuel_cache(path: Path) -> dict:
    """The cache file's entries; raises ValueError (and the like) for a damaged file."""
    nan = float("nan")
    return {k: (nan if v[0] is None else float(v[0]), nan if v[1] is None else float(v[1]))
            for k, v in json.loads(path.read_text()).items()}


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


@dataclasses.dataclass
class MonteCarloResult:
    """What :func:`run_monte_carlo` returns (the first three are written to JSON)."""

    summary: dict
    certificate: dict
    """NNLF V_dot <= 0 on the logged states; the sampling unit is the landing."""
    rows: list
    """One dict per landing, in the order of the initial states."""
    histories: list
    """(times, states, thrust) per landing, for figures."""
    states: np.ndarray
    """All logged states [S, n_x] and ..."""
    vdot: np.ndarray
    """... the NNLF's V_dot at each of them."""


@dataclasses.dataclass
class ExpertReference:
    """Expert solutions already at hand (a campaign's held-out test split): the Monte
    Carlo's first landings start from their initial states, and their fuel gap uses their
    fuel, so that the expert is not solved again from the same states."""

    lander: str
    """The lander's canonical name."""
    initial_states: np.ndarray
    """[k, n_x] initial states, in the campaign's trajectory-id order."""
    fuel: np.ndarray
    """[k] the expert's fuel, the trapezoidal integral of |u| over its nodes [N s] (NaN: the
    expert found no validated solution from that state)."""
    t_final: np.ndarray
    """[k] the expert's final time [s] (NaN where it failed)."""
    source: str
    """Where they come from, for the report."""

    def __len__(self) -> int:
        return len(self.fuel)


def reference_mismatch(root: Path, lander: str, expert_settings) -> Optional[str]:
    """Why the campaign folder ``root`` cannot serve as the Monte Carlo's expert
    reference for ``lander`` with ``expert_settings`` (None: it can): another lander, other
    lander parameters, another expert, or initial positions not drawn from the full box."""
    from controllers.campaign import CampaignSettings, TrajectoryDataset

    spec = get_spec(lander)
    ident = TrajectoryDataset(root).identity
    expected = json.loads(json.dumps(CampaignSettings(lander=spec.name, expert=expert_settings).identity()))
    for field in ("lander", "parameters", "expert"):
        if ident.get(field) != expected[field]:
            return f"its {field} ({ident.get(field)}) is not the Monte Carlo's ({expected[field]})"
    if ident.get("position_scale", 1.0) != 1.0:
        return f"its initial positions are scaled by {ident['position_scale']}, not drawn from the whole box"
    return None


def expert_reference_from_dataset(root: Path, lander: str, expert_settings, split: str = "test") -> ExpertReference:
    """The expert solutions of a campaign folder's ``split`` (default: the held-out test
    split) as an ExpertReference. Their initial states are independent draws from the
    initial-condition box, like the Monte Carlo's own. Raises ValueError when the folder
    cannot serve (:func:`reference_mismatch`: its fuel would not be the same expert's),
    and DatasetError (bad input) when a trajectory of the split is missing or damaged."""
    from controllers.campaign import DatasetError, TrajectoryDataset

    why = reference_mismatch(root, lander, expert_settings)
    if why is not None:
        raise ValueError(f"{root} cannot be the Monte Carlo's expert reference: {why}")
    ds = TrajectoryDataset(root)
    spec = get_spec(lander)
    x0, fuel, tf = [], [], []
    for i in ds.splits[split]:
        rec = ds.trajectory(i)
        if rec is None:
            raise DatasetError(f"{root}: trajectory {i} of the {split} split has no file; rerun 'pinpoint generate' "
                               "with the same settings to solve it")
        x0.append(np.asarray(rec["x0"], float))
        ok = bool(rec["success"])
        fuel.append(trajectory_cost(spec, rec["times"], rec["controls"], 0.0) if ok else np.nan)
        tf.append(float(rec["t_final"]) if ok else np.nan)
    return ExpertReference(spec.name, np.asarray(x0, float).reshape(-1, spec.num_states), np.asarray(fuel, float),
                           np.asarray(tf, float), f"the {split} split of {root} ({len(fuel)} expert trajectories)")


def _expert_fuel(spec, x0s: np.ndarray, count: int, expert_settings, executor: Executor, cache_path: Optional[Path],
                 progress: bool, start: int = 0):
    """(fuel [N s], t_f [s], cache status): the expert solved from initial states
    ``start`` to ``count - 1`` (NaN elsewhere and for failed solves), through the run's
    cache."""
    from controllers.campaign import solve_task

    fuel = np.full(len(x0s), np.nan)
    t_final = np.full(len(x0s), np.nan)
    if count <= start:
        return fuel, t_final, "unused"
    cache, status = read_fuel_cache(cache_path)
    keys = {i: _fuel_key(spec.name, expert_settings, x0s[i]) for i in range(start, count)}
    for i, k in keys.items():
        if k in cache:
            fuel[i], t_final[i] = cache[k]
    tasks = [(spec.name, dataclasses.asdict(expert_settings), i, x0s[i]) for i in range(start, count)
             if keys[i] not in cache]
    with progress_bar(len(tasks), "expert fuel (same x0)", progress and bool(tasks)) as bar:
        for i, sol in executor.map_unordered(solve_task, tasks):
            if sol.success:
                fuel[i] = trajectory_cost(spec, sol.times, sol.controls, 0.0)
                t_final[i] = sol.t_final
            cache[keys[i]] = (float(fuel[i]), float(t_final[i]))
            bar.update(1)
    if tasks and cache_path is not None:
        _write_fuel_cache(cache_path, cache)
    return fuel, t_final, status


def reference_count(s: MonteCarloSettings, reference: Optional[ExpertReference]) -> int:
    """How many of the Monte Carlo's first landings take their initial state and expert
    fuel from ``reference``: as many as it holds, up to ``s.expert_fuel_landings`` and
    ``s.reference_landings``."""
    return 0 if reference is None else min(len(reference), s.expert_fuel_landings, s.reference_landings, s.landings)


def landing_initial_states(spec, s: MonteCarloSettings, reference: Optional[ExpertReference] = None) -> np.ndarray:
    """The ``s.landings`` initial states of the Monte Carlo [landings, n_x]: the first
    :func:`reference_count` from ``reference``, the rest drawn from the box by a generator
    seeded with ``s.seed`` (each landing's draw is the same with or without a reference).
    The first ``s.expert_fuel_landings`` get the expert's fuel: from the reference, or
    solved."""
    x0s = spec.sample_initial_states(np.random.default_rng(s.seed), s.landings)
    k = reference_count(s, reference)
    if k:
        x0s[:k] = reference.initial_states[:k]
    return x0s


def expert_fuel_missing(lander: str, s: MonteCarloSettings, expert_settings, cache_dir: Path,
                        reference: Optional[ExpertReference] = None) -> Optional[int]:
    """How many of the Monte Carlo's expert solves (those the reference does not hold)
    RUN's fuel cache (in ``cache_dir``) lacks; None when the cache file is damaged (it is
    left as it is, for run_monte_carlo to move aside and report)."""
    spec = get_spec(lander)
    n = min(s.expert_fuel_landings, s.landings)
    k = reference_count(s, reference)
    path = Path(cache_dir) / EXPERT_FUEL_CACHE
    try:
        cache = _load_fuel_cache(path) if path.exists() else {}
    except (ValueError, TypeError, IndexError, AttributeError, KeyError):
        return None
    return sum(_fuel_key(spec.name, expert_settings, x0) not in cache
               for x0 in landing_initial_states(spec, s, reference)[k:n])


def prefetch_expert_fuel(lander: str, s: MonteCarloSettings, expert_settings, cache_dir: Path,
                         reference: Optional[ExpertReference] = None) -> int:
    """Solves the expert from those of the Monte Carlo's first ``s.expert_fuel_landings``
    initial states that the reference does not hold and RUN's fuel cache lacks, here, one
    after the other, and writes the cache;
    returns how many it solved. The expert does not depend on the policy, so this can run
    while the policy trains (pinpoint's pipeline runs it in a background process); a
    later run_monte_carlo with the same settings then finds every solve in the cache. A
    damaged cache is left alone (0 solved): run_monte_carlo moves it aside and says so."""
    spec = get_spec(lander)
    missing = expert_fuel_missing(lander, s, expert_settings, cache_dir, reference)
    if missing:
        _expert_fuel(spec, landing_initial_states(spec, s, reference), min(s.expert_fuel_landings, s.landings),
                     expert_settings, SerialExecutor(), Path(cache_dir) / EXPERT_FUEL_CACHE, False,
                     start=reference_count(s, reference))
    return missing or 0


def run_monte_carlo(policy_path: Path, nnlf_path: Path, s: MonteCarloSettings, workers: int = 1,
                    expert_settings=None, cache_dir: Optional[Path] = None, progress: bool = True,
                    executor: Optional[Executor] = None, device=None,
                    reference: Optional[ExpertReference] = None) -> MonteCarloResult:
    """Simulates ``s.landings`` closed-loop landings.

    Args:
        policy_path, nnlf_path: the model files.
        s: MonteCarloSettings.
        workers: processes for the landings and the expert solves (when no executor).
        executor: where the landings and the expert solves run (default: a local pool of
            ``workers``); the rows are the same whichever runs them.
        expert_settings: the expert's ExpertSettings, for the fuel gap.
        cache_dir: folder of the expert fuel cache (None: no cache).
        device: where the NNLF's V_dot on the simulated states is computed ("cpu", the
            default, or "cuda"); the landings run in Drake's Simulator on the CPU.
        reference: expert solutions at hand (e.g. the campaign's test split,
            :func:`expert_reference_from_dataset`): the first landings start from their
            initial states and take their fuel, and only the rest of the
            ``s.expert_fuel_landings`` are solved.
    """
    s.validate()
    policy = PolicyNetwork.load(policy_path)
    spec = policy.spec
    if reference is not None and reference.lander != spec.name:
        raise ValueError(f"the expert reference is of the {reference.lander}, the policy of the {spec.name}")
    x0s = landing_initial_states(spec, s, reference)
    n_expert = min(s.expert_fuel_landings, s.landings)
    n_reference = reference_count(s, reference)
    cache_path = Path(cache_dir) / EXPERT_FUEL_CACHE if cache_dir is not None else None
    executor = executor or local_executor(workers)
    parallelism = int(getattr(executor, "workers", workers))
    expert_fuel, expert_tf, cache_status = _expert_fuel(spec, x0s, n_expert, expert_settings, executor, cache_path,
                                                        progress, start=n_reference)
    if n_reference:
        expert_fuel[:n_reference] = reference.fuel[:n_reference]
        expert_tf[:n_reference] = reference.t_final[:n_reference]
    # The reference's t_f sets its landings' horizons; a drawn landing's does not depend on
    # whether its expert was solved (MonteCarloSettings.reference_landings).
    reference_tf = np.where(np.arange(s.landings) < n_reference, expert_tf, np.nan)
    horizons = np.where(np.isfinite(reference_tf), np.maximum(s.horizon_factor * reference_tf, s.min_horizon),
                        3 * s.min_horizon)
    start = time.perf_counter()
    chunks = [c for c in np.array_split(np.arange(s.landings), max(1, parallelism * 4)) if len(c)]
    tol = dataclasses.asdict(s.tolerances())
    policy_bytes = Path(policy_path).read_bytes()
    tasks = [(k, policy_bytes, x0s[c], horizons[c], tol) for k, c in enumerate(chunks)]
    by_chunk = {}
    with progress_bar(s.landings, "closed-loop landings", progress) as bar:
        for k, chunk in executor.map_unordered(_simulate_chunk, tasks):
            by_chunk[k] = chunk
            bar.update(len(chunk))
    results = [r for k in range(len(chunks)) for r in by_chunk[k]]  # in the order of x0s
    sim_seconds = time.perf_counter() - start
    rows = [r[0] for r in results]
    for i, row in enumerate(rows):
        row["x0"] = x0s[i].tolist()
        row["expert_fuel"] = float(expert_fuel[i])
        row["expert_t_final"] = float(expert_tf[i])
        row["horizon"] = float(horizons[i])
        row["fuel_gap_pct"] = float(100 * (row["fuel"] - expert_fuel[i]) / expert_fuel[i]) if row["landed"] and np.isfinite(expert_fuel[i]) else float("nan")
    landed = sum(r["landed"] for r in rows)
    lo, hi = clopper_pearson_interval(landed, s.landings)
    gaps = np.array([r["fuel_gap_pct"] for r in rows if np.isfinite(r["fuel_gap_pct"])])
    # V_dot of the NNLF along the simulated states (the paper's closed-loop certificate);
    # the landings are the independent draws.
    V = NeuralLyapunov.load(nnlf_path)
    Xall = np.concatenate([r[2] for r in results])
    landing_of_state = np.concatenate([np.full(len(r[2]), i) for i, r in enumerate(results)])
    vd = batched_vdot(V, spec, Xall, policy=policy, device=device)
    cert = sampled_certificate(vd, f"states logged every {LOG_PERIOD} s along {s.landings} closed-loop landings "
                               f"from the initial-condition box", 0.999, trajectory_ids=landing_of_state)
    summary = {
        "landings": s.landings, "landed": int(landed), "landed_fraction": landed / s.landings,
        "landed_lower_95": lo, "landed_upper_95": hi,
        "fuel_gap_median_pct": float(np.median(gaps)) if len(gaps) else float("nan"),
        "fuel_gap_p95_pct": float(np.percentile(gaps, 95)) if len(gaps) else float("nan"),
        "fuel_gap_median_ci95": median_interval(gaps),
        "fuel_gap_samples": int(len(gaps)),
        "expert_fuel_landings": int(n_expert),
        "expert_fuel_failed": int(np.sum(~np.isfinite(expert_fuel[:n_expert]))),
        "expert_fuel_cache": cache_status,
        "expert_fuel_from_reference": int(n_reference),
        "expert_fuel_reference": reference.source if n_reference else None,
        "expert_fuel_solved": int(n_expert - n_reference),
        "time_to_land_median": float(np.nanmedian([r["time_to_land"] for r in rows])) if landed else float("nan"),
        "max_tilt": float(max(r["max_tilt"] for r in rows)),
        "simulation_seconds": sim_seconds,
        "thresholds": {"position": s.position_tolerance, "velocity": s.velocity_tolerance,
                       "tilt": s.tilt_tolerance if spec.tilt_index is not None else None},
    }
    return MonteCarloResult(summary, cert, rows, [(r[1], r[2], r[3]) for r in results], Xall, vd)


def torch_rollout(policy: PolicyNetwork, x0s: np.ndarray, horizon: float, dt: float = 0.002,
                  record_every: int = 0):
    """Batched RK4 rollouts of the saturated closed loop in torch, float64, no gradients.

    Returns the final states [B, n_x], or with ``record_every`` > 0 also the states every
    that many steps [T, B, n_x] (x0 first). The Monte Carlo's figures of merit come from
    Drake's Simulator; this is its fast twin for training data and benchmarks."""
    import torch

    from landers.torch_twin import torch_dynamics

    spec = policy.spec
    p = in_dtype(policy, torch.float64)  # on the policy's device
    x = torch.as_tensor(x0s, dtype=torch.float64, device=module_device(policy))
    lo = torch.as_tensor(spec.control_lower, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(spec.control_upper, dtype=x.dtype, device=x.device)
    record = [x.clone()] if record_every else None
    with torch.no_grad():
        pi = p.repeated(x)  # p.clipped's values, bit for bit, with the hover pin's offset computed once
        f = lambda z: torch_dynamics(spec, z, torch.clamp(pi(z), lo, hi))
        for k in range(int(round(horizon / dt))):
            k1 = f(x)
            k2 = f(x + 0.5 * dt * k1)
            k3 = f(x + 0.5 * dt * k2)
            k4 = f(x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            if record_every and (k + 1) % record_every == 0:
                record.append(x.clone())
    if record_every:
        return x.cpu().numpy(), torch.stack(record).cpu().numpy()
    return x.cpu().numpy()
