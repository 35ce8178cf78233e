"""The ``pinpoint`` command line: it parses arguments and wires stages together.

Bad input (an InputError) prints one line naming the field and the fix, and exits 2;
nothing already written is touched. Any other exception is a bug: its traceback shows
and the exit status is 1.
"""

from __future__ import annotations

import sys

# Before anything imports torch or NumPy: their thread pools read this once (pinpoint/threads.py).
from pinpoint.threads import RECORD, fix_thread_environment, requested_threads

fix_thread_environment(requested_threads(sys.argv[1:]))

import argparse  # noqa: E402
import dataclasses
import json
import math
import time
from pathlib import Path

from landers.errors import InputError


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _parse_x0(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"--x0 must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"--x0 must be finite numbers (no NaN/inf), got {text!r}")
    return values


def _positive(name: str, value: int) -> int:
    if value < 1:
        raise InputError(f"{name} must be >= 1, got {value}")
    return value


# ----------------------------------------------------------------------------- domain commands
def cmd_expert(args) -> int:
    import numpy as np

    from controllers.expert import ExpertSettings, FuelOptimalExpert
    from landers.spec import get_spec

    spec = get_spec(args.lander)
    x0 = _parse_x0(args.x0)
    if len(x0) != spec.num_states:
        raise InputError(f"--x0 needs {spec.num_states} values for {spec.name} ({', '.join(spec.state_names)}), got {len(x0)}")
    settings = ExpertSettings(nodes=args.nodes, smoothing=args.smoothing, backend=args.backend)
    settings.validate("expert (--nodes, --smoothing, --backend)")
    sol = FuelOptimalExpert(spec.name, settings).solve(np.array(x0))
    if args.json:
        print(json.dumps(sol.to_json()))
    else:
        print(
            f"{spec.name}: success={sol.success} ({sol.reason}) cost={sol.cost:.4f} "
            f"t_final={sol.t_final:.4f} s iterations={sol.iterations} "
            f"solve={sol.solve_seconds:.3f} s max_defect={sol.max_defect:.2e}"
        )
    return 0 if sol.success else 1


def cmd_generate(args) -> int:
    from controllers.campaign import CampaignSettings, run_campaign
    from controllers.expert import ExpertSettings
    from controllers.parallel import open_executor

    settings = CampaignSettings(
        lander=args.lander, trajectories=args.trajectories, seed=args.seed,
        expert=ExpertSettings(nodes=args.nodes, smoothing=args.smoothing, backend=args.backend),
    )
    _positive("--workers", args.workers)
    with open_executor(args.workers, args.scheduler) as executor:
        info = run_campaign(Path(args.out), settings, executor=executor, progress=not args.quiet)
    if info["damaged_resolved"]:
        _log(f"moved {len(info['damaged_resolved'])} damaged trajectory file(s) to {Path(args.out) / 'damaged'} "
             f"and solved them again: {info['damaged_resolved']}")
    _print_info(info, as_json=False)
    return 0


def _print_info(info: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(info))
        return
    print(f"dataset: {info['lander']}, {info['completed']}/{info['requested']} trajectories solved, "
          f"{len(info['failures'])} failed, {info['missing']} missing")
    for name, s in info["splits"].items():
        print(f"  {name:<10} {s['trajectories']:>7} trajectories {s['pairs']:>9} pairs")
    if info["median_solve_seconds"] is not None:
        known = "" if not info.get("iterations_unknown") else f" ({info['iterations_unknown']} unknown)"
        print(f"  median solve {info['median_solve_seconds']:.3f} s, median IPOPT iterations "
              f"{info['median_iterations'] if info['median_iterations'] is not None else float('nan'):.0f}{known}")
    for f in info["failures"][:10]:
        print(f"  failed #{f['trajectory_id']}: {f['reason']}")


def cmd_dataset_info(args) -> int:
    from controllers.campaign import dataset_info

    _print_info(dataset_info(Path(args.dir)), as_json=args.json)
    return 0


# ----------------------------------------------------------------------------- study commands
def _settings_for(run_dir: Path):
    """The settings a run folder was made with (its settings.json), else the quick preset."""
    from controllers.files import read_json
    from pinpoint.settings import load_settings, settings_from_record

    meta = read_json(run_dir / "settings.json")
    return settings_from_record(meta) if meta else load_settings("quick")


def _with_device(s, device: "str | None"):
    """The settings with ``--device`` applied (None: as they are), checked at once, so
    that a missing GPU stops the command before any stage runs."""
    from controllers.training_loop import compute_device

    if device is not None:
        s = dataclasses.replace(s, device=device)
    compute_device(s.device)
    return s


def _landers_of(run, lander_arg=None) -> list[str]:
    from landers.spec import canonical_lander_name

    if lander_arg:
        return [canonical_lander_name(lander_arg)]
    landers = run.landers()
    if not landers:
        raise InputError(f"{run.root} is not a Pinpoint run folder (no stages.json found); "
                         "run 'pinpoint run' or 'pinpoint train' first")
    return landers


def _locked(run_dir: Path, args):
    from controllers.files import FolderLock

    return FolderLock(run_dir, "pinpoint " + " ".join(sys.argv[1:]) if sys.argv[1:] else f"pinpoint {args.command}")


def cmd_train(args) -> int:
    from controllers.campaign import TrajectoryDataset
    from pinpoint import stages
    from pinpoint.run_folder import Run
    from pinpoint.settings import load_settings

    data = Path(args.data)
    ds = TrajectoryDataset(data)
    run = Run(Path(args.out))
    s = _with_device(load_settings(args.preset, args.config), args.device)
    _positive("--workers", args.workers)
    lander = ds.spec.name
    s = s.for_lander(lander)
    with _locked(run.root, args):
        stages.record_run_metadata(run, s, [lander], sys.argv)
        stages.register_external_data(run, lander, "data", data, _log)
        terminal = None
        if args.terminal_data:
            terminal = Path(args.terminal_data)
            stages.register_external_data(run, lander, "data.terminal", terminal, _log)
        elif s.data.terminal_trajectories:
            terminal = stages.stage_terminal_data(run, lander, s, args.workers, _log)
        stages.stage_train(run, lander, s, data, _log, terminal=terminal)
    return 0


def _per_lander(args, stage) -> int:
    """Runs ``stage(run, lander, settings)`` for each lander of RUN, then the report."""
    from pinpoint.report import write_report
    from pinpoint.run_folder import Run

    run = Run(Path(args.run))
    landers = _landers_of(run, getattr(args, "lander", None))
    s = _with_device(_settings_for(run.root), getattr(args, "device", None))
    with _locked(run.root, args):
        for lander in landers:
            stage(run, lander, s.for_lander(lander))
        write_report(run.root)
    return 0


def cmd_certify(args) -> int:
    from pinpoint import stages

    return _per_lander(args, lambda run, lander, s: stages.stage_certify(
        run, lander, s, stages.dataset_dir(run, lander), _log))


def cmd_sos(args) -> int:
    from pinpoint import stages

    return _per_lander(args, lambda run, lander, s: stages.stage_sos(
        run, lander, s, stages.dataset_dir(run, lander), _log))


def cmd_simulate(args) -> int:
    from pinpoint import stages

    if args.landings is not None:
        _positive("--landings", args.landings)
    _positive("--workers", args.workers)
    return _per_lander(args, lambda run, lander, s: stages.stage_simulate(
        run, lander, s, args.workers, _log, landings=args.landings, scheduler=args.scheduler))


def _scheduler_answers(address) -> None:
    """Fails at once, not at a search's first batch, when no scheduler answers at ``address``."""
    if address:
        from controllers.parallel import DaskExecutor

        DaskExecutor(address).close()


def cmd_verify(args) -> int:
    from pinpoint import stages

    if args.budget_minutes is not None and not args.budget_minutes > 0:
        raise InputError(f"--budget-minutes must be > 0, got {args.budget_minutes}")
    _scheduler_answers(args.scheduler)
    return _per_lander(args, lambda run, lander, s: stages.stage_verify(
        run, lander, s, _log, budget_minutes=args.budget_minutes, scheduler=args.scheduler))


def cmd_reach(args) -> int:
    from pinpoint import stages

    if args.max_boxes is not None:
        _positive("--max-boxes", args.max_boxes)
    _scheduler_answers(args.scheduler)
    return _per_lander(args, lambda run, lander, s: stages.stage_reach(
        run, lander, s, _log, scheduler=args.scheduler, max_boxes=args.max_boxes))


def cmd_report(args) -> int:
    from pinpoint.report import write_report

    run_dir = Path(args.run)
    if not (run_dir / "report.json").exists():
        raise InputError(f"{run_dir} has no report.json; run 'pinpoint run' first")
    print(write_report(run_dir))
    return 0


def cmd_run(args) -> int:
    from landers.spec import LANDER_NAMES, canonical_lander_name
    from pinpoint import stages
    from pinpoint.estimate import PIPELINE_STAGES, estimate_line, estimate_seconds, side_by_side_schedule
    from pinpoint.report import write_report
    from pinpoint.run_folder import Run
    from pinpoint.settings import load_settings

    landers = list(LANDER_NAMES) if args.lander == "both" else [canonical_lander_name(args.lander)]
    _positive("--workers", args.workers)
    s = _with_device(load_settings(args.preset, args.config), args.device)
    run = Run(Path(args.out))
    side_by_side = len(landers) > 1 and not args.one_lander_at_a_time
    schedule = side_by_side_schedule(s, landers, args.workers) if side_by_side else {}
    with _locked(run.root, args):
        stages.record_run_metadata(run, s, landers, sys.argv,
                                   {"all_cores_from": schedule} if side_by_side else None)
        workers = args.workers
        if args.scheduler:  # the campaigns and landings run on the cluster's worker threads
            from controllers.parallel import DaskExecutor

            probe = DaskExecutor(args.scheduler)
            workers = probe.workers
            probe.close()
        for lander in landers:  # side by side, each lander's process has one torch thread
            _log(f"[{lander}] {estimate_line(s, lander, workers, 1 if side_by_side else 2, schedule.get(lander))}")
        start = time.perf_counter()
        if side_by_side:
            # The landers run side by side, a process and a torch thread each: the rollouts
            # gain nothing from a second thread (the V_dot batches and the verifier do),
            # so two single-threaded landers keep both cores busier than one lander on two.
            # The lander with the longest estimated study (the rigid body) is the critical
            # path: its campaigns first use every worker, then it trains while each other
            # lander solves its own campaigns on its share of the workers. With a
            # scheduler, every campaign uses the whole cluster before the landers start.
            share = max(1, args.workers // len(landers))
            first = landers if args.scheduler else [max(
                landers, key=lambda ld: sum(estimate_seconds(s.for_lander(ld), ld, share, 1).values()))]
            for lander in first:
                sl = s.for_lander(lander)
                stages.stage_data(run, lander, sl, args.workers, _log, scheduler=args.scheduler)
                stages.stage_terminal_data(run, lander, sl, args.workers, _log, scheduler=args.scheduler)
            for lander, stage in schedule.items():
                _log(f"[{lander}] runs on every core from {stage} on, where the other landers are estimated to "
                     "have finished")
            _landers_side_by_side(run.root, landers, s, args.workers, args.scheduler, schedule, PIPELINE_STAGES)
        else:
            for lander in landers:
                stages.lander_pipeline(run, lander, s.for_lander(lander), args.workers, _log, args.scheduler)
                write_report(run.root)
        out = write_report(run.root)
    _log(f"done in {(time.perf_counter() - start) / 60:.1f} min; report: {out}")
    print(out)
    return 0


def _lander_process(root: str, lander: str, settings, share, scheduler, position: int, parent: int) -> None:
    """Child process of :func:`_landers_side_by_side`: one lander's stages, each on the
    threads and workers its schedule gives it (``share``, a pinpoint.threads.CoreShare:
    one torch thread on two cores, all of them from the stage where the others are
    estimated to have finished). Exits 2 with one line on bad input, like the CLI."""
    from controllers.parallel import die_with_parent

    die_with_parent(parent)
    from controllers.training_loop import label_progress_bars
    from pinpoint import stages
    from pinpoint.run_folder import Run

    share.adopt("data")
    label_progress_bars(f"[{lander}] ", position)
    try:
        stages.lander_pipeline(Run(Path(root)), lander, settings.for_lander(lander), share.local_workers("data"), _log,
                               scheduler, cores=share)
    except InputError as err:
        print(f"pinpoint: error: [{lander}] {str(err).strip().splitlines()[0]}", file=sys.stderr)
        sys.exit(2)


def _landers_side_by_side(root: Path, landers: list, settings, workers: int, scheduler, schedule: dict,
                          stage_order: tuple) -> None:
    """Runs each lander's stages in its own process (spawned, dying with this one) and
    waits for all; a lander that fails stops the command once the others finish. The
    landers share the command's cores and ``workers`` local processes equally; a lander
    in ``schedule`` ({lander: stage}) takes them all from that stage on."""
    import multiprocessing
    import os

    from pinpoint.threads import CoreShare

    ctx = multiprocessing.get_context("spawn")
    cores = int(RECORD.get("threads") or 1)
    shares = {ld: CoreShare(cores, workers, len(landers), stage_order, schedule.get(ld)) for ld in landers}
    procs = [ctx.Process(target=_lander_process, args=(str(root), lander, settings, shares[lander], scheduler, k,
                                                       os.getpid()),
                         name=f"pinpoint-{lander}") for k, lander in enumerate(landers)]
    try:
        for p in procs:
            p.start()
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join()
    failed = [(lander, p.exitcode) for lander, p in zip(landers, procs) if p.exitcode != 0]
    if any(code == 2 for _, code in failed):
        raise InputError("; ".join(f"{lander} stopped on bad input (its message is above)" for lander, _ in failed))
    if failed:
        raise RuntimeError("; ".join(f"{lander} failed (exit {code}; its traceback is above)" for lander, code in failed))


# ----------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors on one line (exit 2) like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _device_option(parser, default: str = "the settings'") -> None:
    parser.add_argument("--device", choices=["cpu", "cuda"],
                        help=f"where the torch stages run (default: {default} device setting, cpu unless set)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pinpoint", description="Certified neural feedback control for pinpoint landers.")
    p.add_argument("--threads", type=int, help="threads of torch, NumPy and OpenMP, fixed before they load and "
                                               "recorded in settings.json (default: the cores this process may run on)")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("expert", help="solve one fuel-optimal landing")
    e.add_argument("--lander", required=True, help="point-mass or rigid-body")
    e.add_argument("--x0", required=True, help='initial state "a,b,c,d,e,f"')
    e.add_argument("--nodes", type=int, default=100, help="collocation nodes N (>= 5)")
    e.add_argument("--smoothing", type=float, default=0.1, help="eps in sqrt(u.u + eps) [N^2]")
    e.add_argument("--backend", choices=("exact", "drake"), default="exact",
                   help="exact: IPOPT with exact Hessians (default); drake: Drake's IpoptSolver")
    e.add_argument("--json", action="store_true", help="print the whole solution as JSON")
    e.set_defaults(func=cmd_expert)

    g = sub.add_parser("generate", help="run a resumable expert campaign")
    g.add_argument("--lander", required=True, help="point-mass or rigid-body")
    g.add_argument("--trajectories", type=int, required=True, help="trajectories to solve (train/validation/test split "
                                                                   "80/10/10); a rerun with more adds to the folder")
    g.add_argument("--workers", type=int, default=1, help="local solver processes (default: 1)")
    g.add_argument("--scheduler", help="a Dask scheduler's address (tcp://HOST:PORT) to run on instead of local processes")
    g.add_argument("--out", required=True, help="dataset folder (created; an existing one is resumed)")
    g.add_argument("--seed", type=int, default=0, help="seed of the initial states drawn from the box (default: 0)")
    g.add_argument("--nodes", type=int, default=100, help="collocation nodes N (>= 5)")
    g.add_argument("--smoothing", type=float, default=0.1, help="eps in sqrt(u.u + eps) [N^2]")
    g.add_argument("--backend", choices=("exact", "drake"), default="exact",
                   help="exact: IPOPT with exact Hessians (default); drake: Drake's IpoptSolver")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    d = sub.add_parser("dataset", help="inspect a dataset folder")
    dsub = d.add_subparsers(dest="dataset_command", required=True, help="info")
    di = dsub.add_parser("info", help="trajectories, pairs and failures per split; names damaged files")
    di.add_argument("dir", help="a dataset folder made by 'pinpoint generate'")
    di.add_argument("--json", action="store_true", help="print the summary as JSON")
    di.set_defaults(func=cmd_dataset_info)

    t = sub.add_parser("train", help="imitation learning, NNLF pretraining and constrained training")
    t.add_argument("--data", required=True, help="dataset folder made by 'pinpoint generate'")
    t.add_argument("--out", required=True, help="run folder")
    t.add_argument("--preset", default="quick", choices=["quick", "paper"],
                   help="quick: the embedded default (minutes on 2 cores); paper: the paper's sizes")
    t.add_argument("--config", help="YAML file overriding preset settings")
    t.add_argument("--terminal-data", help="terminal-phase dataset folder (default: solve data.terminal_trajectories "
                                           "into RUN/<lander>/data_terminal; 0 of them: none)")
    t.add_argument("--workers", type=int, default=1, help="processes for the terminal-phase campaign")
    _device_option(t)
    t.set_defaults(func=cmd_train)

    for name, func, helptext in (("certify", cmd_certify, "sampled certificates and V_dot phase plots"),
                                 ("sos", cmd_sos, "quadratic SDP/SOS baselines (surrogate only) and the comparison")):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("run", help="a run folder written by 'pinpoint run' or 'pinpoint train'")
        c.add_argument("--lander", help="point-mass or rigid-body (default: every lander of the run)")
        _device_option(c, "the run's")
        c.set_defaults(func=func)

    m = sub.add_parser("simulate", help="closed-loop Monte Carlo landings in Drake's Simulator")
    m.add_argument("run", help="a run folder with a trained policy")
    m.add_argument("--landings", type=int, help="landings to simulate (default: monte_carlo.landings)")
    m.add_argument("--workers", type=int, default=2, help="local simulation processes (default: 2)")
    m.add_argument("--scheduler", help="a Dask scheduler's address (tcp://HOST:PORT) to run on instead of local processes")
    m.add_argument("--lander", help="point-mass or rigid-body (default: every lander of the run)")
    _device_option(m, "the run's")
    m.set_defaults(func=cmd_simulate)

    v = sub.add_parser("verify", help="sound certificates of the true closed loop (branch and bound, resumable)")
    v.add_argument("run", help="a run folder with a trained policy and NNLF (its verification/ checkpoints "
                               "are continued)")
    v.add_argument("--lander", help="point-mass or rigid-body (default: every lander of the run)")
    v.add_argument("--budget-minutes", type=float, help="per lander, shared by the candidates "
                                                         "(default: verification.budget_minutes)")
    v.add_argument("--scheduler", help="a Dask scheduler's address (tcp://HOST:PORT) whose workers bound boxes "
                                       "beside this process (default: verification.processes local processes)")
    _device_option(v, "the run's")
    v.set_defaults(func=cmd_verify)

    w = sub.add_parser("reach", help="the reach certificate: a learned time to go W, trained and proved in "
                                     "counterexample-guided rounds, and the proved share of the initial-condition box")
    w.add_argument("run", help="a run folder written by 'pinpoint run' (needs its policy.pt)")
    w.add_argument("--lander", help="point-mass or rigid-body (default: every lander of the run)")
    w.add_argument("--max-boxes", type=int, help="boxes bounded per round's search of D (default: reach.max_boxes); "
                                                 "a count, so a rerun repeats the result")
    w.add_argument("--scheduler", help="a Dask scheduler's address (tcp://HOST:PORT) whose workers bound boxes "
                                       "beside this process (default: reach.processes local processes)")
    _device_option(w, "the run's")
    w.set_defaults(func=cmd_reach)

    r = sub.add_parser("run", help="the whole study: data, training, certificates, Monte Carlo, SOS, "
                                   "verification, reach certificate, report",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="example:\n  pinpoint run --lander point-mass --out runs/quick\n"
                              "  (then read runs/quick/report.md; a rerun continues where it stopped)")
    r.add_argument("--lander", required=True, help="point-mass, rigid-body or both")
    r.add_argument("--preset", default="quick", choices=["quick", "paper"],
                   help="quick: the embedded default (minutes on 2 cores); paper: the paper's sizes (a cluster)")
    r.add_argument("--out", default="runs/quick", help="run folder (default: runs/quick); a rerun skips the "
                                                       "stages already done")
    r.add_argument("--workers", type=int, default=2, help="local processes for the campaigns and landings "
                                                          "(default: 2)")
    r.add_argument("--scheduler", help="a Dask scheduler's address (tcp://HOST:PORT) for the expert campaigns, "
                                       "the landings and the verifier's boxes (default: local processes)")
    r.add_argument("--one-lander-at-a-time", action="store_true",
                   help="with --lander both: run the landers one after the other (default: side by side "
                        "after the expert campaigns)")
    _device_option(r)
    r.add_argument("--config", help="YAML file overriding the preset's settings, section by section "
                                    "(e.g. 'verification: {budget_minutes: 10}')")
    r.set_defaults(func=cmd_run)

    p_ = sub.add_parser("report", help="rebuild RUN/report.md from the stored results")
    p_.add_argument("run", help="a run folder with a report.json")
    p_.set_defaults(func=cmd_report)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads is not None and args.threads < 1:
        print(f"pinpoint: error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    if args.threads is not None and args.threads != RECORD.get("threads"):  # main(argv) called in-process
        fix_thread_environment(args.threads)
        if "torch" in sys.modules:
            import torch

            torch.set_num_threads(args.threads)
    try:
        if getattr(args, "device", None) is not None:  # a missing GPU stops the command before it reads anything
            from controllers.training_loop import compute_device

            compute_device(args.device)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("pinpoint: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except (InputError, PermissionError, NotADirectoryError, IsADirectoryError) as err:
        # The OS errors name a path the user gave that cannot be written or read as asked.
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"pinpoint: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
