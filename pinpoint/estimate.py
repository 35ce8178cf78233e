"""A study's time estimate, from rates measured on this machine kind (2 cores), scaled by
the settings' sizes (printed before `pinpoint run` starts)."""

from __future__ import annotations

from certification.nnlf_training import POLISH_VALIDATION_PERIOD, POOL_TIME_STEP
from landers.spec import get_spec
from pinpoint.settings import StudySettings

# Rates on this machine kind (2 cores), from the fresh clone of README command 1 of 0955d60
# (point mass, idle) and, for the rigid body's solves, the ratio of the two landers' median
# solve times in one `--lander both` run. The machine has slow phases in which every stage
# takes up to twice as long; `benchmarks/main_job.py RUN` prints a run's stage times
# beside this estimate.
SECONDS_PER_SOLVE = {"point-mass": 1.6, "rigid-body": 5.3}
"""Wall seconds per expert solve and worker at IPOPT tol 1e-8 with ``expert.backend:
drake``; tol 1e-5 halves them."""
# The exact backend, from the data stages of fresh clones at 2 workers and tol 1e-5: the
# point mass's 1,080 solves of command 1 (c5696a0), the rigid body's 360 of `--lander
# both` (4ad60b8).
SECONDS_PER_SOLVE_EXACT = {"point-mass": 0.16, "rigid-body": 0.3}
"""The same with ``expert.backend: exact``."""
SECONDS_PER_CLONING_STEP = 1.4e-3  # cloning: per Adam step ...
SECONDS_PER_CLONING_PAIR = 2.8e-6  # ... plus per pair in it
SAMPLES_PER_SECOND = 90000.0  # V_dot with gradients (NNLF steps, local decay)
ONE_THREAD_SLOWDOWN = 2.2  # the same on one torch thread: NNLF step 1 beside the refinement
CLONING_ONE_THREAD_SLOWDOWN = 1.15  # the cloning on one torch thread against two (its 8 epochs on
# command 1's 422,400 pairs: 15.3 s against 13.3 s), when NNLF step 1 runs beside it
CO_TRAINING_SAMPLES_PER_SECOND = 66000.0  # V_dot, the imitation term and both networks' gradients
EVALUATIONS_PER_SECOND = 270000.0  # V_dot without gradients (local decay's validation and mining)
ROLLOUTS_PER_SECOND = 1190.0  # with gradients at 0.04 s RK4 steps, one torch thread (shrinking batches;
# this and ONE_THREAD_SLOWDOWN from the fresh clone of command 1 after the rollouts' speed-up)
# One torch thread, as each lander of `--lander both` has, against two: from the stage
# times of that command's fresh clone of aedefe2 against the estimate at two threads.
ONE_THREAD_BATCH_SLOWDOWN = 1.9  # NNLF step 2, the local decay, the certificate: large V_dot batches
# (1.8-2.0 for both landers)
ONE_THREAD_CO_TRAINING_SLOWDOWN = 1.2  # the co-training (the point mass: 1.21)
TRAINING_COST = {"point-mass": 1.0, "rigid-body": 1.25}
"""The co-training's and the local decay's cost per sample against the point mass's [-]
(the rigid body's trigonometric dynamics: 1.28 on one thread, 1.26 for its local decay
on two)."""
SECONDS_PER_LANDING = 0.25  # a Drake closed-loop landing and its certificate, per worker
FREE_ROLLOUT_STEPS_PER_SECOND = 55000.0  # rollout x RK4 steps, float64 without gradients (polish)
POLISH_MEASURED_SHARE = 0.38  # the polish's measured seconds over the model below (its 400 steps on
# two threads: 59.5 s for the point mass on command 1's fresh clone of 664e9d3, 70.3 s for the
# rigid body in the `--lander both` fresh clone of f5ed551, against 169 s modelled for each)


PIPELINE_STAGES = ("data", "train.imitation", "train.refinement", "train.nnlf_expert", "train.nnlf",
                   "train.constrained", "train.local_decay", "train.polish", "certify", "simulate", "sos", "verify",
                   "reach")
"""The stages of one lander's study, in the order pinpoint.stages.lander_pipeline runs them."""

def estimate_seconds(s: StudySettings, lander: str, workers: int, threads: int = 2,
                     all_cores_from: str | None = None, all_workers: int | None = None) -> dict:
    """{stage: seconds on the critical path} for ``lander`` with ``workers`` processes for
    the campaigns and ``threads`` torch threads in the lander's process (1 for each
    lander of `--lander both`). NNLF step 1 (``train.nnlf_expert``) counts only what it
    adds beside the cloning or the refinement when it runs there, on the core they leave
    it (pinpoint.stages.stage_train). ``all_cores_from``: the stage from which the lander
    runs on two threads and ``all_workers`` workers (its side-by-side schedule,
    :func:`side_by_side_schedule`)."""
    est = _estimate_seconds(s, lander, workers, threads)
    if all_cores_from is None:
        return est
    full = _estimate_seconds(s, lander, all_workers or workers, 2)
    start = PIPELINE_STAGES.index(all_cores_from)
    return {k: (full[k] if PIPELINE_STAGES.index(k) >= start else v) for k, v in est.items()}


def _estimate_seconds(s: StudySettings, lander: str, workers: int, threads: int) -> dict:
    rates = SECONDS_PER_SOLVE_EXACT if s.data.expert.backend == "exact" else SECONDS_PER_SOLVE
    per_solve = rates[get_spec(lander).name]
    if s.data.expert.tolerance >= 1e-5:
        per_solve *= 0.5
    data = (s.data.trajectories_for(lander) + s.data.terminal_trajectories) * per_solve / max(workers, 1)
    pairs = s.data.trajectories_for(lander) * s.data.expert.nodes * 4 / 9
    aug = (1 + len(get_spec(lander).symmetries)) if s.imitation.symmetry_augmentation else 1
    steps_per_epoch = -(-pairs * aug // s.imitation.batch_size)
    bc = s.imitation.max_epochs * (steps_per_epoch * SECONDS_PER_CLONING_STEP + pairs * aug * SECONDS_PER_CLONING_PAIR)
    step1 = s.nnlf.expert_steps * s.nnlf.batch_size / SAMPLES_PER_SECOND
    nnlf = s.nnlf.policy_steps * s.nnlf.batch_size / SAMPLES_PER_SECOND
    con = s.constrained.max_episodes * s.constrained.samples_per_episode * 2 / CO_TRAINING_SAMPLES_PER_SECOND
    rollouts_per_second = ROLLOUTS_PER_SECOND * s.refinement.time_step / 0.04
    refine = min(s.refinement.steps * s.refinement.batch_size / rollouts_per_second, 60 * s.refinement.max_minutes)
    beside_cloning = s.nnlf_step1_beside_cloning(threads)
    beside = not beside_cloning and s.nnlf_step1_beside_refinement(threads)
    if beside or beside_cloning or threads == 1:
        step1 *= ONE_THREAD_SLOWDOWN
    if beside_cloning:
        bc *= CLONING_ONE_THREAD_SLOWDOWN
        step1 = max(0.0, step1 - min(bc, 60 * s.imitation.max_minutes))
    if beside:
        step1 = max(0.0, step1 - refine)
    if s.constrained.rollout_weight > 0:
        steps = s.constrained.max_episodes * -(-s.constrained.samples_per_episode // s.constrained.batch_size)
        con += steps * s.constrained.rollout_batch_size / rollouts_per_second
    ld = s.local_decay
    decay = 0.0
    if ld.steps:
        # Each validation scores the rollout pool's size again and 20,000 X_MC states; with
        # hard states it also scores the pool and the X_MC draw to mine them (about 100
        # states a rollout are kept).
        pool = ld.rollouts * 100
        scored = pool + 20000 + ((pool + ld.hard_xmc_states) if ld.hard_share > 0 else 0)
        decay = (ld.steps * ld.batch_size / SAMPLES_PER_SECOND
                 + -(-ld.steps // ld.validation_every) * scored / EVALUATIONS_PER_SECOND + 10)
    po = s.polish
    polish = 0.0
    if po.steps:
        # Pools of `rollouts` at each draw, validations of half as many at each draw and
        # at the end, all at 0.02 s steps.
        draws = -(-po.steps // po.redraw_every)
        rollout_steps = (draws * po.rollouts + (draws + 1) * (po.rollouts // 2)) * po.rollout_horizon / POOL_TIME_STEP
        # Mining scores every pool state, a validation its rollouts' states and 20k X_MC.
        scored = (-(-po.steps // po.mining_every) * po.rollouts * po.rollout_horizon / po.pool_period
                  + (draws + 1) * ((po.rollouts // 2) * po.rollout_horizon / POLISH_VALIDATION_PERIOD + 20000))
        polish = POLISH_MEASURED_SHARE * (po.steps * (po.hard_batch + po.xmc_batch + po.rollout_batch)
                                          / CO_TRAINING_SAMPLES_PER_SECOND
                                          + rollout_steps / FREE_ROLLOUT_STEPS_PER_SECOND
                                          + scored / EVALUATIONS_PER_SECOND)
    cert = s.certificates.xmc_test_samples / 25000.0 + 5
    cost = TRAINING_COST[get_spec(lander).name]
    con *= cost
    decay *= cost
    if threads == 1:
        nnlf, decay, cert = (x * ONE_THREAD_BATCH_SLOWDOWN for x in (nnlf, decay, cert))
        con *= ONE_THREAD_CO_TRAINING_SLOWDOWN
    # The Monte Carlo's first fuel landings take the expert's fuel from the dataset's test
    # split; only those beyond its count are solved.
    from controllers.campaign import CampaignSettings, split_assignment

    test = len(split_assignment(s.data.trajectories_for(lander), s.data.seed, CampaignSettings().split)["test"])
    mc_ = s.monte_carlo
    solves = max(0, min(mc_.expert_fuel_landings, mc_.landings) - min(test, mc_.reference_landings))
    mc = s.monte_carlo.landings * SECONDS_PER_LANDING / max(workers, 1) + solves * per_solve / max(workers, 1)
    return {"data": data, "train.imitation": min(bc, 60 * s.imitation.max_minutes),
            "train.refinement": refine, "train.nnlf_expert": step1, "train.nnlf": nnlf,
            "train.constrained": min(con, 60 * s.constrained.max_minutes), "train.local_decay": decay,
            "train.polish": polish,
            "certify": cert, "simulate": mc, "sos": 5, "verify": 60 * s.verification.budget_minutes}


def estimate_line(s: StudySettings, lander: str, workers: int, threads: int = 2, all_cores_from: str | None = None,
                  all_workers: int | None = None) -> str:
    """The one-line estimate `pinpoint run` prints for ``lander`` (its by_lander overrides
    applied), in minutes, the total and each stage."""
    est = estimate_seconds(s.for_lander(lander), lander, workers, threads, all_cores_from, all_workers)
    return (f"estimated time from measured rates (2-core machine; campaigns and landings on {workers} "
            f"worker{'s' if workers > 1 else ''}): {sum(est.values()) / 60:.1f} min "
            + ", ".join(f"{k} {v / 60:.1f}" for k, v in est.items()))



def side_by_side_schedule(s: StudySettings, landers: list, workers: int) -> dict:
    """{lander: the stage from which it runs on every core and worker} for landers run
    side by side on equal shares of ``workers`` (pinpoint.threads.CoreShare): only the
    lander with the longest estimated study, from its first stage that starts, by the
    estimates, after every other lander's study has ended; empty when no stage does.
    Its campaigns run first on every worker, so both clocks start after them."""
    if len(landers) < 2:
        return {}
    share = max(1, workers // len(landers))
    est = {ld: estimate_seconds(s.for_lander(ld), ld, share, 1) for ld in landers}
    critical = max(landers, key=lambda ld: sum(est[ld].values()))
    others = max(sum(est[ld].values()) for ld in landers if ld != critical)
    elapsed = 0.0
    for stage, seconds in est[critical].items():
        if stage != "data":
            if elapsed >= others:
                return {critical: stage}
            elapsed += seconds
    return {critical: "reach"} if elapsed >= others else {}
