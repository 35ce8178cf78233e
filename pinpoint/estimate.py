"""A study's time estimate, from rates measured on this machine kind (2 cores), scaled by
the settings' sizes (printed before `pinpoint run` starts)."""

from __future__ import annotations

from landers.spec import get_spec
from pinpoint.settings import StudySettings

# Median seconds per expert solve at IPOPT tol 1e-8 (benchmarks/expert.py); tol 1e-5 halves them.
SECONDS_PER_SOLVE = {"point-mass": 1.5, "rigid-body": 4.5}
SECONDS_PER_CLONING_STEP = 7e-4  # cloning: per Adam step ...
SECONDS_PER_CLONING_PAIR = 1.4e-6  # ... plus per pair in it
SAMPLES_PER_SECOND = 100000.0  # V_dot with gradients (NNLF steps, co-training, local decay)
ROLLOUTS_PER_SECOND = 1150.0  # with gradients at 0.04 s RK4 steps, one torch thread


def estimate_seconds(s: StudySettings, lander: str, workers: int) -> dict:
    """{stage: seconds} for ``lander`` with ``workers`` processes for the campaigns."""
    per_solve = SECONDS_PER_SOLVE[get_spec(lander).name]
    if s.data.expert.tolerance >= 1e-5:
        per_solve *= 0.5
    data = (s.data.trajectories_for(lander) + s.data.terminal_trajectories) * per_solve / max(workers, 1)
    pairs = s.data.trajectories_for(lander) * s.data.expert.nodes * 4 / 9
    aug = (1 + len(get_spec(lander).symmetries)) if s.imitation.symmetry_augmentation else 1
    steps_per_epoch = -(-pairs * aug // s.imitation.batch_size)
    bc = s.imitation.max_epochs * (steps_per_epoch * SECONDS_PER_CLONING_STEP + pairs * aug * SECONDS_PER_CLONING_PAIR)
    nnlf = (s.nnlf.expert_steps + s.nnlf.policy_steps) * s.nnlf.batch_size / SAMPLES_PER_SECOND
    con = s.constrained.max_episodes * s.constrained.samples_per_episode * 2 / SAMPLES_PER_SECOND
    rollouts_per_second = ROLLOUTS_PER_SECOND * s.refinement.time_step / 0.04
    refine = s.refinement.steps * s.refinement.batch_size / rollouts_per_second
    if s.constrained.rollout_weight > 0:
        steps = s.constrained.max_episodes * -(-s.constrained.samples_per_episode // s.constrained.batch_size)
        con += steps * s.constrained.rollout_batch_size / rollouts_per_second
    decay = s.local_decay.steps * s.local_decay.batch_size / SAMPLES_PER_SECOND + (10 if s.local_decay.steps else 0)
    cert = s.certificates.xmc_test_samples / 400000.0 + 5
    # The Monte Carlo's first fuel landings take the expert's fuel from the dataset's test
    # split; only those beyond its count are solved.
    from controllers.campaign import CampaignSettings, split_assignment

    test = len(split_assignment(s.data.trajectories_for(lander), s.data.seed, CampaignSettings().split)["test"])
    solves = max(0, min(s.monte_carlo.expert_fuel_landings, s.monte_carlo.landings) - test)
    mc = s.monte_carlo.landings * 0.1 / max(workers, 1) + solves * per_solve / max(workers, 1)
    return {"data": data, "train.imitation": min(bc, 60 * s.imitation.max_minutes),
            "train.refinement": min(refine, 60 * s.refinement.max_minutes), "train.nnlf": nnlf,
            "train.constrained": min(con, 60 * s.constrained.max_minutes), "train.local_decay": decay,
            "certify": cert, "simulate": mc, "sos": 5, "verify": 60 * s.verification.budget_minutes}
