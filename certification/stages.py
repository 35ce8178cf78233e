"""CLI subcommands for the study stages: train, certify, simulate, sos, run, report."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from certification.errors import PinpointError


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _settings_for(run_dir: Path, preset: str = "quick", config=None):
    from certification.settings import apply_overrides, load_settings, preset as make_preset
    from certification.study import read_json

    meta = read_json(run_dir / "settings.json")
    if meta and config is None:
        s = make_preset(meta["settings"].get("preset", preset))
        data = dict(meta["settings"])
        data.pop("preset", None)
        apply_overrides(s, data)
        return s
    return load_settings(preset, config)


def _data_dir(run, lander):
    rec = run.stages(lander).get("data")
    d = Path(rec["data_dir"]) if rec and rec.get("data_dir") else run.lander_dir(lander) / "data"
    if not (d / "manifest.json").exists():
        raise PinpointError(f"no dataset for {lander} in {run.root}; run 'pinpoint train --data DIR --out {run.root}' first")
    return d


def _landers_of(run, lander_arg=None):
    from landers.spec import canonical_lander_name

    if lander_arg:
        return [canonical_lander_name(lander_arg)]
    landers = run.landers()
    if not landers:
        raise PinpointError(f"{run.root} is not a Pinpoint run folder (no stages.json found); run 'pinpoint run' or 'pinpoint train' first")
    return landers


def cmd_train(args) -> int:
    from certification.study import Run, record_run_metadata, stage_terminal_data, stage_train
    from controllers.campaign import TrajectoryDataset, DatasetError

    data = Path(args.data)
    try:
        ds = TrajectoryDataset(data)
    except DatasetError as err:
        raise PinpointError(str(err)) from err
    run = Run(Path(args.out))
    s = _settings_for(run.root, args.preset, args.config)
    lander = ds.spec.name
    record_run_metadata(run, s, [lander], sys.argv)
    run.stage(lander, "data", {"external": str(data.resolve())}, [], lambda: {"data_dir": str(data.resolve())}, _log)
    terminal = None
    if args.terminal_data:
        terminal = Path(args.terminal_data)
        run.stage(lander, "data.terminal", {"external": str(terminal.resolve())}, [],
                  lambda: {"data_dir": str(terminal.resolve())}, _log)
    elif s.data.terminal_trajectories:
        terminal = stage_terminal_data(run, lander, s, args.workers, _log)
    stage_train(run, lander, s, data, _log, terminal=terminal)
    return 0


def _per_lander_stage(args, stage_name: str) -> int:
    """certify / sos: the named stage for each lander of RUN, then the report."""
    from certification import study
    from certification.report import write_report

    run = study.Run(Path(args.run))
    s = _settings_for(run.root)
    stage = getattr(study, f"stage_{stage_name}")
    for lander in _landers_of(run, getattr(args, "lander", None)):
        stage(run, lander, s, _data_dir(run, lander), _log)
    write_report(run.root)
    return 0


def cmd_certify(args) -> int:
    return _per_lander_stage(args, "certify")


def cmd_simulate(args) -> int:
    from certification.report import write_report
    from certification.study import Run, stage_simulate

    run = Run(Path(args.run))
    s = _settings_for(run.root)
    if args.landings is not None and args.landings < 1:
        raise PinpointError(f"--landings must be >= 1, got {args.landings}")
    for lander in _landers_of(run, getattr(args, "lander", None)):
        stage_simulate(run, lander, s, args.workers, _log, landings=args.landings)
    write_report(run.root)
    return 0


def cmd_sos(args) -> int:
    return _per_lander_stage(args, "sos")


def cmd_report(args) -> int:
    from certification.report import write_report

    run_dir = Path(args.run)
    if not (run_dir / "report.json").exists():
        raise PinpointError(f"{run_dir} has no report.json; run 'pinpoint run' first")
    print(write_report(run_dir))
    return 0


def estimate_seconds(s, lander: str, workers: int) -> dict:
    """Time estimate from measured rates on this machine kind (2 cores), scaled by size."""
    from landers.spec import get_spec

    per_solve = {"point-mass": 1.5, "rigid-body": 4.5}[lander]  # s, median measured (benchmarks/expert.py)
    if s.data.expert.tolerance >= 1e-5:
        per_solve *= 0.5  # measured: rigid body 5.6 -> 2.8 s median at tol 1e-8 -> 1e-5
    data = (s.data.trajectories_for(lander) + s.data.terminal_trajectories) * per_solve / max(workers, 1)
    pairs = s.data.trajectories_for(lander) * s.data.expert.nodes * 4 / 9
    aug = (1 + len(get_spec(lander).symmetries)) if s.imitation.symmetry_augmentation else 1
    bc = s.imitation.max_epochs * pairs * aug / 40000.0  # ~40k pair-steps per second at batch 100
    nnlf = (s.nnlf.expert_steps + s.nnlf.policy_steps) * s.nnlf.batch_size / 100000.0  # ~1e5 samples/s with gradients
    con = s.constrained.max_episodes * s.constrained.samples_per_episode * 2 / 100000.0
    # Rollouts with gradients: ~850 per second on 2 cores at 0.04 s RK4 steps (fresh-clone
    # refinement stages: 720/s rigid body, 950/s point mass, imitation batches included).
    rollouts_per_second = 850.0 * s.closed_loop.time_step / 0.04
    refine = s.closed_loop.steps * s.closed_loop.batch_size / rollouts_per_second
    if s.constrained.rollout_weight > 0:
        steps = s.constrained.max_episodes * -(-s.constrained.samples_per_episode // s.constrained.batch_size)
        con += steps * s.constrained.rollout_batch_size / rollouts_per_second
    cert = s.certificates.xmc_test_samples / 400000.0 + 20
    mc = s.monte_carlo.landings * 0.02 + min(s.monte_carlo.expert_fuel_landings, s.monte_carlo.landings) * per_solve / max(workers, 1)
    return {"data": data, "train.imitation": min(bc, 60 * s.imitation.max_minutes),
            "train.closed_loop": min(refine, 60 * s.closed_loop.max_minutes), "train.nnlf": nnlf,
            "train.constrained": min(con, 60 * s.constrained.max_minutes), "certify": cert, "simulate": mc, "sos": 30}


def cmd_run(args) -> int:
    from certification.report import write_report
    from certification.study import (Run, record_run_metadata, stage_certify, stage_data, stage_simulate, stage_sos,
                                     stage_terminal_data, stage_train)
    from certification.settings import load_settings
    from landers.spec import canonical_lander_name

    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [canonical_lander_name(args.lander)]
    if args.workers < 1:
        raise PinpointError(f"--workers must be >= 1, got {args.workers}")
    if args.device not in ("cpu", "cuda"):
        raise PinpointError(f"--device must be cpu or cuda, got {args.device}")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise PinpointError("--device cuda: no CUDA device is visible to torch; use --device cpu")
        _log("note: training runs on the CPU in this version; --device cuda is accepted but not yet used")
    s = load_settings(args.preset, args.config)
    run = Run(Path(args.out))
    record_run_metadata(run, s, landers, sys.argv)
    for lander in landers:
        est = estimate_seconds(s, lander, args.workers)
        _log(f"[{lander}] estimated time from measured rates (2 cores): {sum(est.values()) / 60:.1f} min "
             + ", ".join(f"{k} {v / 60:.1f}" for k, v in est.items()))
    start = time.perf_counter()
    for lander in landers:
        data = stage_data(run, lander, s, args.workers, _log)
        terminal = stage_terminal_data(run, lander, s, args.workers, _log)
        stage_train(run, lander, s, data, _log, terminal=terminal)
        stage_certify(run, lander, s, data, _log)
        stage_simulate(run, lander, s, args.workers, _log)
        stage_sos(run, lander, s, data, _log)
        write_report(run.root)
    out = write_report(run.root)
    _log(f"done in {(time.perf_counter() - start) / 60:.1f} min; report: {out}")
    print(out)
    return 0


def add_subcommands(sub) -> None:
    t = sub.add_parser("train", help="imitation learning, NNLF pretraining and constrained training")
    t.add_argument("--data", required=True, help="dataset folder made by 'pinpoint generate'")
    t.add_argument("--out", required=True, help="run folder")
    t.add_argument("--preset", default="quick", choices=["quick", "paper"])
    t.add_argument("--config", help="YAML file overriding preset settings")
    t.add_argument("--terminal-data", help="terminal-phase dataset folder (default: solve data.terminal_trajectories "
                                           "into RUN/<lander>/data_terminal; 0 of them: none)")
    t.add_argument("--workers", type=int, default=1, help="processes for the terminal-phase campaign")
    t.set_defaults(func=cmd_train)

    for name, func, helptext in (("certify", cmd_certify, "sampled certificates and V_dot phase plots"),
                                 ("sos", cmd_sos, "quadratic SDP/SOS baselines and the comparison")):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("run")
        c.add_argument("--lander")
        c.set_defaults(func=func)

    m = sub.add_parser("simulate", help="closed-loop Monte Carlo landings in Drake's Simulator")
    m.add_argument("run")
    m.add_argument("--landings", type=int)
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--lander")
    m.set_defaults(func=cmd_simulate)

    r = sub.add_parser("run", help="the whole study: data, training, certificates, Monte Carlo, SOS, report")
    r.add_argument("--lander", required=True, help="point-mass, rigid-body or both")
    r.add_argument("--preset", default="quick", choices=["quick", "paper"])
    r.add_argument("--out", default="runs/quick")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--device", default="cpu")
    r.add_argument("--config")
    r.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="rebuild RUN/report.md from the stored results")
    p.add_argument("run")
    p.set_defaults(func=cmd_report)
