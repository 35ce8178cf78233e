"""The study's pipeline stages, cached and resumable (see :mod:`pinpoint.run_folder`).

Each stage is a module-level function whose inputs are its arguments: the run folder,
the lander, the settings and what earlier stages produced. It writes its files into
RUN/<lander>/ and its numbers into RUN/report.json. No mathematics lives here; the
stages call the domain packages.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from certification.certificates import adversarial_search, sampled_certificate, xmc_support_box
from certification.lyapunov import (NeuralLyapunov, QuadraticLyapunov, batched_vdot, closed_loop_jacobian,
                                    local_growth_rate)
from certification.nnlf_training import (constrained_training, make_nnlf, polish_policy, pretrain_on_expert,
                                         pretrain_on_policy, train_local_decay)
from controllers.campaign import CampaignSettings, TrajectoryDataset, run_campaign
from controllers.cloning import policy_mse, train_policy
from controllers.files import read_json, software_versions, write_json_atomic
from controllers.parallel import open_executor
from controllers.policy import PolicyNetwork
from controllers.refinement import ExpertStarts, RolloutObjective, refine_policy
from controllers.terminal_law import terminal_law
from landers.errors import InputError
from landers.spec import canonical_lander_name
from pinpoint import figures
from pinpoint.provenance import checkout_commit
from pinpoint.run_folder import FinishedTask, Run, settings_hash
from pinpoint.settings import StudySettings, to_dict
from pinpoint.threads import CoreShare

Log = Callable[[str], None]


def record_run_metadata(run: Run, s: StudySettings, landers: list[str], argv: list[str],
                        side_by_side: Optional[dict] = None) -> None:
    """RUN/settings.json: the full settings, the landers, the command line, the versions,
    the code's commit, the thread environment and, for landers run side by side, their
    schedule (``{"all_cores_from": {lander: stage}}``, pinpoint.threads.CoreShare)."""
    run.root.mkdir(parents=True, exist_ok=True)
    from pinpoint.threads import RECORD

    write_json_atomic(run.root / "settings.json", {"settings": to_dict(s), "landers": landers, "command": argv,
                                                   "software": software_versions(), "commit": checkout_commit(),
                                                   "thread_environment": dict(RECORD) or None,
                                                   "side_by_side": side_by_side})


# ----------------------------------------------------------------------------- data
OWN_DATASET_FOLDERS = {"data": "data", "data.terminal": "data_terminal"}
"""The folders in RUN/<lander> of the run's own expert campaigns, by stage name. A run's
own dataset is always found there, wherever the run folder lies and however ``--out``
spelled it; only a dataset made elsewhere (``pinpoint train --data DIR``) is found by the
path its stage recorded."""


def stage_data(run: Run, lander: str, s: StudySettings, workers: int, log: Log = print,
               scheduler: Optional[str] = None) -> Path:
    """The expert campaign into RUN/<lander>/data; returns the dataset folder. ``scheduler``:
    a Dask scheduler's address to solve on (default: ``workers`` local processes)."""
    campaign = CampaignSettings(lander=lander, trajectories=s.data.trajectories_for(lander), seed=s.data.seed,
                                expert=s.data.expert)
    return _campaign_stage(run, lander, "data", "dataset", campaign, workers, log, scheduler)


def stage_terminal_data(run: Run, lander: str, s: StudySettings, workers: int, log: Log = print,
                        scheduler: Optional[str] = None) -> Optional[Path]:
    """The terminal-phase expert campaign into RUN/<lander>/data_terminal (None when
    data.terminal_trajectories is 0): initial positions from the box scaled by
    data.terminal_position_scale, split 4 : 1 : 0 (train, validation; never test)."""
    if s.data.terminal_trajectories == 0:
        return None
    campaign = CampaignSettings(lander=lander, trajectories=s.data.terminal_trajectories, seed=s.data.seed + 1,
                                split=(4, 1, 0), expert=s.data.expert,
                                position_scale=s.data.terminal_position_scale)
    return _campaign_stage(run, lander, "data.terminal", "dataset_terminal", campaign, workers, log, scheduler)


def register_external_data(run: Run, lander: str, stage: str, data: Path, log: Log = print) -> None:
    """Records a dataset made elsewhere ('pinpoint train --data DIR') as a stage of RUN."""
    data = Path(data).resolve()
    run.stage(lander, stage, {"external": str(data)}, [], lambda: {"data_dir": str(data)}, log)


def _recorded_dataset_dir(run: Run, lander: str, stage: str = "data") -> Path:
    """The dataset folder of ``stage`` ("data" or "data.terminal"): the external folder its
    record names, else the run's own (OWN_DATASET_FOLDERS); it may not exist."""
    rec = run.stages(lander).get(stage) or {}
    if rec.get("data_dir") and "dataset" not in rec:  # the run's own campaigns record their summary
        return Path(rec["data_dir"])
    return run.lander_dir(lander) / OWN_DATASET_FOLDERS[stage]


def dataset_dir(run: Run, lander: str, stage: str = "data") -> Path:
    """The dataset folder a finished data stage used."""
    d = _recorded_dataset_dir(run, lander, stage)
    if not (d / "manifest.json").exists():
        raise InputError(f"no dataset for {lander} in {run.root}; run 'pinpoint train --data DIR --out {run.root}' first")
    return d


def _campaign_stage(run: Run, lander: str, stage: str, section: str, campaign: CampaignSettings,
                    workers: int, log: Log, scheduler: Optional[str] = None) -> Path:
    """One cached expert campaign into its folder of RUN/<lander> (OWN_DATASET_FOLDERS),
    summarised in report section ``section``; returns the folder. Its key is the
    campaign's identity alone, so a run folder that was moved, or named by another path,
    stays cached; the earlier key, which held the folder's path as --out spelled it, is
    still accepted."""
    folder = OWN_DATASET_FOLDERS[stage]
    data = run.lander_dir(lander) / folder

    def fn():
        with open_executor(workers, scheduler) as executor:
            info = run_campaign(data, campaign, executor=executor)
        return {"data_dir": folder, "dataset": {k: info[k] for k in ("splits", "backend", "median_solve_seconds",
                                                                      "median_iterations", "iterations_unknown",
                                                                      "completed")},
                "failures": len(info["failures"]), "damaged_resolved": info["damaged_resolved"]}

    earlier = run.stages(lander).get(stage) or {}
    legacy = (settings_hash({"campaign": campaign.identity(), "data": earlier["data_dir"]})
              if earlier.get("data_dir") else None)
    rec = run.stage(lander, stage, {"campaign": campaign.identity()}, [f"{folder}/manifest.json"], fn, log,
                    legacy_keys=(legacy,))
    run.update_report(lander, section, {**rec.get("dataset", {}), "failures": rec.get("failures", 0)})
    return data


# ----------------------------------------------------------------------------- training
@dataclasses.dataclass
class TrainingPairs:
    """The pairs the training stages use, read once: train and validation with the
    terminal campaign's pairs and the symmetry images (when enabled), test as solved."""

    spec: object
    dataset: TrajectoryDataset
    terminal: Optional[TrajectoryDataset]
    X: np.ndarray
    U: np.ndarray
    Xv: np.ndarray
    Uv: np.ndarray
    Xt: np.ndarray
    Ut: np.ndarray
    test_ids: np.ndarray
    symmetry_images: bool
    data_key: str
    terminal_key: Optional[str]
    law: Optional[object] = None
    """The terminal LQR law (controllers.terminal_law.TerminalLaw) every policy stage
    imitates inside its box, or None (terminal_law.box_multiple = 0)."""

    @functools.cached_property
    def _starts(self) -> dict:
        return {}

    def starts(self, split: str) -> Optional[ExpertStarts]:
        """Refinement starts on the successful trajectories of ``split`` (terminal campaign
        included), or None when there are none; read on first use."""
        if split not in self._starts:
            recs = [self.dataset.trajectory(i) for i in self.dataset.splits[split]]
            if self.terminal is not None:
                recs += [self.terminal.trajectory(i) for i in self.terminal.splits[split]]
            ok = any(r is not None and r["success"] for r in recs)
            self._starts[split] = ExpertStarts(self.spec, recs, self.symmetry_images) if ok else None
        return self._starts[split]


def load_training_pairs(run: Run, lander: str, s: StudySettings, data: Path, terminal: Optional[Path],
                        log: Log = print) -> TrainingPairs:
    """Reads the dataset (and the terminal campaign) of ``lander`` into TrainingPairs."""
    ds = TrajectoryDataset(data)
    if ds.spec.name != canonical_lander_name(lander):
        raise InputError(f"dataset {data} is for {ds.spec.name}, not {lander}")
    spec = ds.spec
    (X, U, _), (Xv, Uv, _), (Xt, Ut, test_ids) = (ds.pairs(k) for k in ("train", "validation", "test"))
    if len(X) == 0:
        raise InputError(f"dataset {data} has no solved training trajectories; generate more")
    tds, terminal_key = None, None
    if terminal is not None:
        tds = TrajectoryDataset(terminal)
        if tds.spec.name != spec.name:
            raise InputError(f"terminal dataset {terminal} is for {tds.spec.name}, not {spec.name}")
        (tX, tU, _), (tXv, tUv, _) = tds.pairs("train"), tds.pairs("validation")
        X, U = np.concatenate([X, tX]), np.concatenate([U, tU])
        Xv, Uv = np.concatenate([Xv, tXv]), np.concatenate([Uv, tUv])
        terminal_key = run.key(lander, "data.terminal") or str(terminal)
        log(f"{spec.name}: + terminal-phase pairs: {len(tX)} train, {len(tXv)} validation")
    if s.imitation.symmetry_augmentation:
        X, U = spec.symmetry_images(X, U)
        Xv, Uv = spec.symmetry_images(Xv, Uv)
        log(f"{spec.name}: symmetry augmentation x{1 + len(spec.symmetries)}: {len(X)} train, {len(Xv)} validation pairs")
    law = terminal_law(spec, s.monte_carlo.tolerances(), s.terminal_law)
    if law is not None:
        keep, keep_v = ~law.inside_band(X), ~law.inside_band(Xv)
        X, U, Xv, Uv = X[keep], U[keep], Xv[keep_v], Uv[keep_v]
        d = law.describe()
        log(f"{spec.name}: terminal law inside {s.terminal_law.box_multiple:g} x the tolerances' box (poles "
            f"{d['fastest_pole']:.3g} to {d['slowest_pole']:.3g} 1/s): {int((~keep).sum())} train and "
            f"{int((~keep_v).sum())} validation expert pairs inside {s.terminal_law.band:g} x that box left out")
    data_key = run.key(lander, "data") or settings_hash(sorted(p.name for p in (data / "trajectories").glob("*.npz")))
    return TrainingPairs(spec, ds, tds, X, U, Xv, Uv, Xt, Ut, test_ids, s.imitation.symmetry_augmentation,
                         data_key, terminal_key, law)


def stage_imitation(run: Run, lander: str, s: StudySettings, pairs: TrainingPairs, log: Log = print) -> dict:
    """Behavioral cloning -> policy_pretrained.pt, bc_log.json (on this process's torch
    threads, which the record gives)."""
    import torch

    d = run.lander_dir(lander)

    def fn():
        res = train_policy(pairs.spec.name, pairs.X, pairs.U, pairs.Xv, pairs.Uv, s.imitation, device=s.device,
                           terminal=pairs.law)
        res.policy.save(d / "policy_pretrained.pt", {"best_epoch": res.best_epoch})
        write_json_atomic(d / "bc_log.json", {"train_loss": res.train_loss, "validation_loss": res.validation_loss,
                                              "best_epoch": res.best_epoch, "seconds": res.seconds})
        return {"best_epoch": res.best_epoch, "device": s.device, "threads": torch.get_num_threads()}

    key = {"data": pairs.data_key, "imitation": dataclasses.asdict(s.imitation)}
    if pairs.terminal_key is not None:  # absent when unused, so earlier runs stay cached
        key["terminal"] = pairs.terminal_key
    if pairs.law is not None:  # likewise; every later policy stage's key chains from this one
        key["terminal_law"] = dataclasses.asdict(s.terminal_law)
    return run.stage(lander, "train.imitation", key, ["policy_pretrained.pt"], fn, log)


def stage_refinement(run: Run, lander: str, s: StudySettings, pairs: TrainingPairs, upstream: dict,
                     log: Log = print) -> dict:
    """Closed-loop rollout refinement of the clone -> policy_refined.pt, refine_log.json."""
    d = run.lander_dir(lander)

    def fn():
        res = refine_policy(PolicyNetwork.load(d / "policy_pretrained.pt"), pairs.starts("train"),
                            pairs.starts("validation"), pairs.X, pairs.U, s.refinement, device=s.device,
                            terminal=pairs.law)
        res.policy.save(d / "policy_refined.pt", {"best_step": res.best_step})
        write_json_atomic(d / "refine_log.json", {"log": res.log, "best_step": res.best_step, "seconds": res.seconds})
        return {"best_step": res.best_step, "device": s.device}

    key = {"bc": upstream["key"], "refinement": dataclasses.asdict(s.refinement)}
    return run.stage(lander, "train.refinement", key, ["policy_refined.pt"], fn, log)


def _key_settings(settings, later_fields: tuple) -> dict:
    """asdict(settings) for a stage's cache key, without those of ``later_fields`` (fields
    added after runs were cached) that hold their defaults, so those runs stay cached."""
    out = dataclasses.asdict(settings)
    default = type(settings)()
    for name in later_fields:
        if out[name] == getattr(default, name):
            del out[name]
    return out


def _nnlf_expert_key(s: StudySettings, pairs: TrainingPairs) -> dict:
    """NNLF step 1's key: the pairs it trains on and the NNLF's settings but step 2's."""
    nnlf = _key_settings(s.nnlf, ("input_scale",))
    del nnlf["policy_steps"]
    key = {"data": pairs.data_key, "symmetry_augmentation": bool(s.imitation.symmetry_augmentation), "nnlf": nnlf}
    if pairs.terminal_key is not None:
        key["terminal"] = pairs.terminal_key
    if pairs.law is not None:  # its band's expert pairs are left out of step 1's pairs too
        key["terminal_law"] = dataclasses.asdict(s.terminal_law)
    return key


def nnlf_expert_task(spec, X: np.ndarray, U: np.ndarray, settings, folder: str, device: str,
                     progress: bool = True) -> dict:
    """NNLF step 1 (eq. 15, expert pairs only) from a fresh NNLF -> ``folder``/nnlf_step1.pt
    and its steps' log nnlf_step1_log.json; returns {"seconds", "threads"}. Module-level,
    so that a background process can run it (BackgroundTask) while this one refines the
    policy."""
    import torch

    start = time.perf_counter()
    V = make_nnlf(spec, settings)
    log1 = pretrain_on_expert(V, spec, X, U, settings, progress=progress, device=device)
    write_json_atomic(Path(folder) / "nnlf_step1_log.json", log1)
    V.save(Path(folder) / "nnlf_step1.pt")
    return {"seconds": time.perf_counter() - start, "threads": torch.get_num_threads()}


def start_nnlf_expert(run: Run, lander: str, s: StudySettings, pairs: TrainingPairs, log: Log = print,
                      beside: Optional[str] = None):
    """Starts NNLF step 1 -> nnlf_step1.pt, nnlf_step1_log.json; returns its StartedStage
    (``result()``: the stage's record, once step 1 is done; ``running`` whether it runs
    now, False when it was cached).

    Step 1 needs the expert pairs only, not the policy. ``beside`` names the foreground
    work that leaves it a core ("the cloning" or "the refinement"): step 1 then runs on
    that core in a background process with one torch thread; with None it runs here, now,
    on this process's threads. Its numbers depend on that thread count (the stage records
    it), as every torch stage's do."""
    d = str(run.lander_dir(lander))

    def start():
        if beside:  # no progress bar: it would draw over the foreground's
            from controllers.parallel import BackgroundTask

            return BackgroundTask(nnlf_expert_task, pairs.spec, pairs.X, pairs.U, s.nnlf, d, s.device, False,
                                  niceness=0)
        return FinishedTask(nnlf_expert_task(pairs.spec, pairs.X, pairs.U, s.nnlf, d, s.device))

    where = f"in a background process (one torch thread) beside {beside}" if beside else "(the expert pairs)"
    return run.stage_started(lander, "train.nnlf_expert", _nnlf_expert_key(s, pairs),
                             ["nnlf_step1.pt", "nnlf_step1_log.json"], start, log, where,
                             {"background": bool(beside)})


def stage_nnlf(run: Run, lander: str, s: StudySettings, pairs: TrainingPairs, policy_file: str, upstream: dict,
               expert: dict, log: Log = print) -> dict:
    """NNLF step 2 (X_MC under the policy), from step 1's nnlf_step1.pt (``expert``, its
    record) -> nnlf_step2.pt, nnlf_log.json with both steps' logs."""
    d = run.lander_dir(lander)

    def fn():
        V = NeuralLyapunov.load(d / "nnlf_step1.pt")
        log2 = pretrain_on_policy(V, PolicyNetwork.load(d / policy_file), pairs.spec, s.nnlf, device=s.device)
        V.save(d / "nnlf_step2.pt")
        write_json_atomic(d / "nnlf_log.json", {"step1": read_json(d / "nnlf_step1_log.json", []), "step2": log2})
        return {"device": s.device}

    key = {"bc": upstream["key"], "nnlf_expert": expert["key"], "nnlf": _key_settings(s.nnlf, ("input_scale",))}
    return run.stage(lander, "train.nnlf", key, ["nnlf_step2.pt"], fn, log)


def stage_constrained(run: Run, lander: str, s: StudySettings, pairs: TrainingPairs, policy_file: str,
                      upstream: dict, log: Log = print) -> dict:
    """The maximin co-training -> policy_constrained.pt, nnlf_constrained.pt,
    constrained_log.json (resumable)."""
    d = run.lander_dir(lander)
    key = {"nnlf": upstream["key"], "constrained": dataclasses.asdict(s.constrained)}
    if s.constrained.rollout_weight > 0:  # absent when unused, so earlier runs stay cached
        key["refinement"] = dataclasses.asdict(s.refinement)
    # The checkpoint's name carries the settings hash, so an interrupted run resumes only
    # into the same problem; checkpoints of other settings are left alone until done.
    checkpoint = d / f"constrained_checkpoint_{settings_hash(key)}.pt"

    def fn():
        policy = PolicyNetwork.load(d / policy_file)
        V = NeuralLyapunov.load(d / "nnlf_step2.pt")
        objective = (RolloutObjective(pairs.spec, pairs.starts("train"), s.refinement, s.device)
                     if s.constrained.rollout_weight > 0 else None)
        out = constrained_training(V, policy, pairs.spec, pairs.X, pairs.U, pairs.Xv, pairs.Uv, s.constrained,
                                   checkpoint=checkpoint, rollout=objective, device=s.device, terminal=pairs.law)
        policy.save(d / "policy_constrained.pt", {"converged": out["converged"]})
        V.save(d / "nnlf_constrained.pt")
        write_json_atomic(d / "constrained_log.json", out)
        return {"converged": out["converged"], "episodes": len(out["episodes"]), "checkpoint": out["checkpoint"],
                "device": s.device}

    rec = run.stage(lander, "train.constrained", key, ["policy_constrained.pt", "nnlf_constrained.pt"], fn, log)
    for old in d.glob("constrained_checkpoint_*.pt"):
        old.unlink()
    return rec


def stage_local_decay(run: Run, lander: str, s: StudySettings, upstream: dict, log: Log = print) -> dict:
    """The NNLF's last stage with the co-trained policy frozen -> nnlf.pt, the NNLF every
    later stage judges (local_decay.steps = 0: the constrained stage's NNLF as it is)."""
    d = run.lander_dir(lander)

    def fn():
        V = NeuralLyapunov.load(d / "nnlf_constrained.pt")
        out = {"log": [], "best_step": 0}
        if s.local_decay.steps > 0:
            policy = PolicyNetwork.load(d / "policy_constrained.pt")
            out = train_local_decay(V, policy, policy.spec, s.local_decay, device=s.device)
        V.save(d / "nnlf.pt")
        write_json_atomic(d / "local_decay_log.json", out)
        return {"best_step": out["best_step"], "device": s.device}

    key = {"constrained": upstream["key"], "local_decay": _key_settings(s.local_decay, ("hard_xmc_states",))}
    return run.stage(lander, "train.local_decay", key, ["nnlf.pt"], fn, log)


def stage_polish(run: Run, lander: str, s: StudySettings, upstream: dict, log: Log = print) -> dict:
    """The policy's last stage with the final NNLF frozen -> policy.pt, the policy every
    later stage judges (polish.steps = 0: the co-trained policy as it is)."""
    d = run.lander_dir(lander)

    def fn():
        policy = PolicyNetwork.load(d / "policy_constrained.pt")
        out = {"log": [], "best_step": 0}
        if s.polish.steps > 0:
            V = NeuralLyapunov.load(d / "nnlf.pt")
            law = terminal_law(policy.spec, s.monte_carlo.tolerances(), s.terminal_law)
            out = polish_policy(policy, V, policy.spec, s.polish, device=s.device, terminal=law)
        policy.save(d / "policy.pt", {"polish_best_step": out["best_step"]})
        write_json_atomic(d / "polish_log.json", out)
        return {"best_step": out["best_step"], "device": s.device}

    # Off, the stage copies the co-trained policy, whatever the other polish settings say.
    key = {"local_decay": upstream["key"],
           "polish": dataclasses.asdict(s.polish) if s.polish.steps > 0 else {"steps": 0}}
    return run.stage(lander, "train.polish", key, ["policy.pt"], fn, log)


def stage_train(run: Run, lander: str, s: StudySettings, data: Path, log: Log = print,
                terminal: Optional[Path] = None, cores: Optional[CoreShare] = None) -> dict:
    """Cloning, the refinement (when refinement.steps > 0), NNLF steps 1 and 2, and the
    constrained co-training; then the report's policy section and the training figure.

    ``terminal``: a terminal-phase dataset whose train and validation pairs join those
    of ``data``; the test split is always ``data``'s. ``cores``: as for
    :func:`lander_pipeline`."""
    import torch

    from controllers.training_loop import torch_threads

    def adopt(stage: str) -> None:
        if cores is not None:
            cores.adopt(stage, log, lander)

    adopt("train.imitation")
    d = run.lander_dir(lander)
    pairs = load_training_pairs(run, lander, s, data, terminal, log)
    threads = torch.get_num_threads()
    refine = s.refinement.steps > 0
    # NNLF step 1 needs the expert pairs only: it runs beside the cloning (on a core the
    # cloning gives up) or beside the refinement (on the core its rollouts leave idle)
    # when either leaves one, else in line after the cloning.
    expert = None
    if s.nnlf_step1_beside_cloning(threads):
        expert = start_nnlf_expert(run, lander, s, pairs, log, beside="the cloning")
    try:
        with torch_threads(threads - 1 if expert is not None and expert.running else threads):
            bc = stage_imitation(run, lander, s, pairs, log)
    except BaseException:
        if expert is not None:
            expert.cancel()
        raise
    policy_file, upstream = "policy_pretrained.pt", bc
    if expert is None:
        spare = s.nnlf_step1_beside_refinement(threads)
        expert = start_nnlf_expert(run, lander, s, pairs, log, beside="the refinement" if spare else None)
    try:
        if refine:
            adopt("train.refinement")
            upstream = stage_refinement(run, lander, s, pairs, bc, log)
            policy_file = "policy_refined.pt"
        step1 = expert.result()
    except BaseException:
        expert.cancel()
        raise
    adopt("train.nnlf")
    nnlf = stage_nnlf(run, lander, s, pairs, policy_file, upstream, step1, log)
    adopt("train.constrained")
    con = stage_constrained(run, lander, s, pairs, policy_file, nnlf, log)
    adopt("train.local_decay")
    decay = stage_local_decay(run, lander, s, con, log)
    adopt("train.polish")
    polish = stage_polish(run, lander, s, decay, log)
    post = PolicyNetwork.load(d / "policy.pt")
    run.update_report(lander, "policy", {
        "open_loop_test_mse": policy_mse(post, pairs.Xt, pairs.Ut),
        "open_loop_test_mse_pretrained": policy_mse(PolicyNetwork.load(d / "policy_pretrained.pt"), pairs.Xt, pairs.Ut),
        "open_loop_test_mse_refined": policy_mse(PolicyNetwork.load(d / policy_file), pairs.Xt, pairs.Ut) if refine else None,
        "refinement_steps": int(s.refinement.steps),
        "constrained_rollout_weight": float(s.constrained.rollout_weight),
        "equilibrium_error": post.equilibrium_error(),
        "pin_equilibrium": post.pin_equilibrium,
        "test_pairs": int(len(pairs.Xt)),
        "constrained_converged": bool(con.get("converged", False)),
        "constrained_episodes": int(con.get("episodes", 0)),
        "constrained_checkpoint": con.get("checkpoint"),
        "open_loop_test_mse_constrained": policy_mse(PolicyNetwork.load(d / "policy_constrained.pt"), pairs.Xt, pairs.Ut),
        "polish_steps": int(s.polish.steps),
        "polish_best_step": int(polish.get("best_step", 0)),
        "terminal_law": _terminal_law_record(pairs.law, post, s),
    })
    figures.training_figure(d, refined=refine)
    return con


def _terminal_law_record(law, policy: PolicyNetwork, s: StudySettings) -> Optional[dict]:
    """The report's account of the terminal law (None without one): the law, and the final
    policy's largest thrust error to it at 10^4 uniform states of its box (sampled)."""
    if law is None:
        return None
    import torch

    rec = {k: v for k, v in law.describe().items() if k not in ("K", "S")}
    X = np.random.default_rng(17).uniform(-1.0, 1.0, (10000, policy.spec.num_states)) * law.half_widths
    with torch.no_grad():
        u = policy(torch.as_tensor(X, dtype=torch.float32)).double().numpy()
    rec.update({"box_multiple": float(s.terminal_law.box_multiple),
                "largest_error": float(np.abs(u - law.thrust(X)).max()), "error_samples": int(len(X))})
    return rec


# ----------------------------------------------------------------------------- certificates
def _final_key(run: Run, lander: str) -> Optional[str]:
    """The key of the last training stage (the final policy and NNLF)."""
    return run.key(lander, "train.polish")


def stage_certify(run: Run, lander: str, s: StudySettings, data: Path, log: Log = print) -> None:
    """Sampled certificates: the quadratic and the NNLF (step 1) on expert test pairs (unit:
    the trajectory), the final NNLF on an independent X_MC test sample (unit: the state)
    with an adversarial search, the phase plots, and Lyapunov's indirect method at the target."""
    d = run.lander_dir(lander)
    ds = TrajectoryDataset(data)
    spec = ds.spec
    Xt, Ut, test_ids = ds.pairs("test")
    status = ds.split_status("test")
    cs = s.certificates

    def fn():
        figs = d / "figures"
        excluded = (f"; {status['failed']} of {status['requested']} test trajectories have no expert solution "
                    "and are left out" if status["failed"] else "")
        certs = {}
        q = QuadraticLyapunov(num_states=spec.num_states)
        dev = s.device
        vq = batched_vdot(q, spec, Xt, Ut, device=dev)
        certs["quadratic_expert_test"] = sampled_certificate(
            vq, "expert test states and controls (all nodes of the test trajectories), V = x^T x / 2" + excluded,
            cs.p_satisfy, trajectory_ids=test_ids)
        figures.phase_plot(figs / "vdot_quadratic_expert_test.png", spec, Xt, vq, "V = ½xᵀx on expert test pairs")
        V1 = NeuralLyapunov.load(d / "nnlf_step1.pt")
        v1 = batched_vdot(V1, spec, Xt, Ut, device=dev)
        certs["nnlf_expert_test"] = sampled_certificate(
            v1, "expert test states and controls, NNLF after step 1" + excluded, cs.p_satisfy, trajectory_ids=test_ids)
        figures.phase_plot(figs / "vdot_nnlf_expert_test.png", spec, Xt, v1, "NNLF (step 1) on expert test pairs")
        for c in (certs["quadratic_expert_test"], certs["nnlf_expert_test"]):
            c["test_trajectories"] = status
        V = NeuralLyapunov.load(d / "nnlf.pt")
        policy = PolicyNetwork.load(d / "policy.pt")
        xmc = spec.sample_xmc(np.random.default_rng([cs.seed, 1]), cs.xmc_test_samples)
        vm = batched_vdot(V, spec, xmc, policy=policy, device=dev)
        lo, hi = xmc_support_box(spec)
        adv = adversarial_search(V, policy, spec, xmc, lo, hi, steps=cs.adversarial_steps, device=dev)
        certs["nnlf_mc_test"] = sampled_certificate(
            vm, spec.xmc_description() + ", independent test sample, u = clip(pi(x))", cs.p_satisfy,
            adversarial_worst=adv["worst_vdot"])
        certs["nnlf_mc_test"]["adversarial"] = adv
        figures.phase_plot(figs / "vdot_nnlf_mc_test.png", spec, xmc, vm, "NNLF, X_MC test under π_θ")
        vqm = batched_vdot(q, spec, xmc, policy=policy, device=dev)
        certs["quadratic_mc_test"] = sampled_certificate(
            vqm, spec.xmc_description() + ", V = x^T x / 2, u = clip(pi(x))", cs.p_satisfy)
        write_json_atomic(d / "certificates.json", certs)
        figures.open_loop_figure(figs / "open_loop_policy_test.png", ds, policy)
        return {}

    key = {"train": _final_key(run, lander), "cert": dataclasses.asdict(cs)}
    run.stage(lander, "certify", key, ["certificates.json"], fn, log)
    run.update_report(lander, "certificates", read_json(d / "certificates.json"))
    run.update_report(lander, "local_linearisation", local_linearisation(d))


def local_linearisation(d: Path) -> dict:
    """Lyapunov's indirect method at the target for the final NNLF and policy: the closed
    loop's eigenvalues and gamma, the least rate with V_dot <= gamma V along the
    linearisation (gamma < 0: V_dot < 0 on a neighbourhood of the target, for sure)."""
    V = NeuralLyapunov.load(d / "nnlf.pt")
    policy = PolicyNetwork.load(d / "policy.pt")
    spec = policy.spec
    A = closed_loop_jacobian(policy, spec).numpy()
    gamma = float(local_growth_rate(V, policy, spec).detach())
    eig = np.linalg.eigvals(A)
    slow = float(eig.real.max())
    return {"closed_loop_eigenvalues_real": sorted(float(e) for e in eig.real), "slowest_mode": slow,
            "nnlf_growth_rate": gamma, "best_possible_growth_rate": 2 * slow,
            "nnlf_locally_decreasing": bool(gamma < 0)}


# ----------------------------------------------------------------------------- Monte Carlo
def _expert_reference(run: Run, lander: str, s: StudySettings, log: Log):
    """The Monte Carlo's expert reference: the held-out test split of the run's dataset,
    whose expert solutions give the first landings their initial states and fuel (None,
    said in the log, when the run has no dataset of its own or it used another expert)."""
    from certification.monte_carlo import expert_reference_from_dataset, reference_mismatch

    data = _recorded_dataset_dir(run, lander)
    if not (data / "manifest.json").exists():
        log(f"[{lander}] Monte Carlo: no dataset in the run, so the expert is solved from every fuel landing")
        return None
    why = reference_mismatch(data, lander, s.data.expert)
    if why is not None:
        log(f"[{lander}] Monte Carlo: the dataset {data} is no expert reference ({why}); the expert is solved "
            "from every fuel landing")
        return None
    return expert_reference_from_dataset(data, lander, s.data.expert)


def _start_expert_fuel_prefetch(run: Run, lander: str, s: StudySettings, log: Log):
    """A BackgroundTask solving the Monte Carlo's expert problems that the reference (the
    dataset's test split) does not hold into RUN's fuel cache, or None when there are none
    left to solve (or the cache is damaged: the simulate stage then moves it aside and
    reports it)."""
    from certification.monte_carlo import expert_fuel_missing, prefetch_expert_fuel
    from controllers.parallel import BackgroundTask

    d = run.lander_dir(lander)
    reference = _expert_reference(run, lander, s, lambda msg: None)
    missing = expert_fuel_missing(lander, s.monte_carlo, s.data.expert, d, reference)
    if not missing:
        return None
    log(f"[{lander}] expert fuel for the Monte Carlo: {missing} solves start in a background process (nice 19)")
    return BackgroundTask(prefetch_expert_fuel, lander, s.monte_carlo, s.data.expert, d, reference)


def _require_policy(d: Path) -> None:
    if not (d / "policy.pt").exists():
        raise InputError(f"{d} has no trained policy; run 'pinpoint train' (or 'pinpoint run') first")


def stage_simulate(run: Run, lander: str, s: StudySettings, workers: int, log: Log = print,
                   landings: Optional[int] = None, scheduler: Optional[str] = None) -> None:
    """Closed-loop landings in Drake's Simulator -> monte_carlo.json and its figures
    (on ``workers`` local processes, or on the Dask scheduler at ``scheduler``)."""
    from certification.monte_carlo import run_monte_carlo

    d = run.lander_dir(lander)
    mc = dataclasses.replace(s.monte_carlo, landings=landings or s.monte_carlo.landings)
    _require_policy(d)

    reference = _expert_reference(run, lander, s, log)

    def fn():
        with open_executor(workers, scheduler) as executor:
            res = run_monte_carlo(d / "policy.pt", d / "nnlf.pt", mc, expert_settings=s.data.expert, cache_dir=d,
                                  executor=executor, device=s.device, reference=reference)
        write_json_atomic(d / "monte_carlo.json", {"summary": res.summary, "certificate": res.certificate,
                                                   "rows": res.rows})
        spec = PolicyNetwork.load(d / "policy.pt").spec
        figures.monte_carlo_figure(d / "figures" / "monte_carlo_histories.png", spec, res.rows, res.histories)
        figures.phase_plot(d / "figures" / "vdot_nnlf_closed_loop.png", spec, res.states, res.vdot,
                           "NNLF on simulated closed-loop states")
        return {}

    # The reference is the data stage's test split, so the data stage's key names it; the
    # earlier key also held its source text, with the dataset's path in it.
    key = {"train": _final_key(run, lander), "mc": dataclasses.asdict(mc), "expert": dataclasses.asdict(s.data.expert),
           "reference": None if reference is None else {"data": run.key(lander, "data")}}
    legacy = None if reference is None else settings_hash(
        {**key, "reference": {"data": run.key(lander, "data"), "source": reference.source}})
    run.stage(lander, "simulate", key, ["monte_carlo.json"], fn, log, legacy_keys=(legacy,))
    out = read_json(d / "monte_carlo.json")
    run.update_report(lander, "monte_carlo", out["summary"])
    run.update_report(lander, "certificates", {"nnlf_closed_loop": out["certificate"]})


# ----------------------------------------------------------------------------- SOS
def stage_sos(run: Run, lander: str, s: StudySettings, data: Path, log: Log = print) -> None:
    """The quadratic SDP on expert test pairs and the SOS region of the policy's
    polynomial surrogate (surrogate only) -> sos.json and the coverage figure."""
    from certification.sos import best_quadratic_on_pairs, coverage, roa_certificate
    from controllers.expert import numeric_derivatives

    d = run.lander_dir(lander)
    _require_policy(d)
    ds = TrajectoryDataset(data)
    spec = ds.spec
    Xt, Ut, _ = ds.pairs("test")

    def fn():
        best = best_quadratic_on_pairs(spec, Xt, numeric_derivatives(spec, Xt, Ut), solver="clarabel")
        if best["best_P"] is not None:  # the SDP's share on all test pairs in physical units
            vq = batched_vdot(QuadraticLyapunov(np.array(best["best_P"]), spec.num_states), spec, Xt, Ut,
                              device=s.device)
            best["quadratic_expert_best_fraction_all_test_pairs"] = float(np.mean(vq <= 0))
        else:
            best["quadratic_expert_best_fraction_all_test_pairs"] = float("nan")
        policy = PolicyNetwork.load(d / "policy.pt")
        roa = roa_certificate(policy, spec, s.sos.surrogate_degree, s.sos.surrogate_radius,
                              s.sos.multiplier_degree, s.sos.solver, check_samples=s.sos.check_samples,
                              device=s.device)
        V = NeuralLyapunov.load(d / "nnlf.pt")
        rng = np.random.default_rng(77)
        xmc = spec.sample_xmc(rng, 50000)
        box = spec.sample_initial_states(rng, 50000)
        vd_xmc = batched_vdot(V, spec, xmc, policy=policy, device=s.device)
        cov = (coverage(spec, roa["P"], roa["roa_rho"], vd_xmc, xmc, box,
                        batched_vdot(V, spec, box, policy=policy, device=s.device)) if "P" in roa else None)
        write_json_atomic(d / "sos.json", {"best_quadratic": best, "roa": roa, "coverage": cov})
        figures.coverage_figure(d / "figures" / "sos_vs_nnlf_coverage.png", spec, roa, xmc, vd_xmc)
        return {}

    key = {"train": _final_key(run, lander), "sos": dataclasses.asdict(s.sos), "data": run.key(lander, "data")}
    run.stage(lander, "sos", key, ["sos.json"], fn, log)
    out = read_json(d / "sos.json")
    best, roa = out["best_quadratic"], out["roa"]
    run.update_report(lander, "sos", {
        "quadratic_expert_best_fraction": best["quadratic_expert_best_fraction_all_test_pairs"],
        "quadratic_expert_all_pairs_feasible": best["all_pairs_feasible"],
        "quadratic_expert_all_pairs_status": best.get("all_pairs_status"),
        "quadratic_sdp_solved": best.get("relaxation_solved", True),
        "quadratic_sdp_status": best.get("relaxation_status"),
        "quadratic_sdp_pairs": best["pairs"],
        "quadratic_sdp_fraction": best["quadratic_expert_best_fraction"],
        "quadratic_sdp_P": best["best_P"],
        "roa_rho": roa["roa_rho"],
        "roa_caveat": roa.get("caveat"),
        "roa_reason": roa.get("reason"),
        "roa_surrogate_error": roa["roa_surrogate_error"],
        "roa_check_positive_vdot_true_closed_loop": roa.get("check_positive_vdot_true_closed_loop"),
        "roa_check_samples": roa.get("check_samples"),
        "roa_solver_failures": len(roa.get("solver_failures", [])),
        "solver": roa["solver"],
        "coverage": out["coverage"],
    })


# ----------------------------------------------------------------------------- verification
def stage_verify(run: Run, lander: str, s: StudySettings, log: Log = print,
                 budget_minutes: Optional[float] = None, scheduler: Optional[str] = None) -> None:
    """Sound certificates of the true closed loop for each candidate -> verification.json,
    the verified-set figure; the branch-and-bound queues are checkpointed in
    RUN/<lander>/verification/, so a rerun with a larger budget continues them. With
    ``scheduler`` the boxes are bounded on that Dask cluster's workers too (not part of
    the stage's key: the bounds are the same up to float64 rounding)."""
    from certification.verification import verify_lander

    d = run.lander_dir(lander)
    _require_policy(d)
    if not (d / "nnlf.pt").exists():
        raise InputError(f"{d} has no nnlf.pt; run 'pinpoint train' (or 'pinpoint run') first")
    vs = dataclasses.replace(s.verification, budget_minutes=budget_minutes or s.verification.budget_minutes)
    vs.validate()
    sos = read_json(d / "sos.json", {})
    sdp_P = (sos.get("best_quadratic") or {}).get("best_P")
    tolerances = s.monte_carlo.tolerances()

    def fn():
        policy = PolicyNetwork.load(d / "policy.pt")
        V = NeuralLyapunov.load(d / "nnlf.pt")
        spec = policy.spec
        law = terminal_law(spec, tolerances, s.terminal_law)
        out = verify_lander(policy, V, vs, tolerances, spec.domain_lower, spec.domain_upper, sdp_P,
                            checkpoint_dir=d / "verification", log=log, scheduler=scheduler, device=s.device,
                            terminal_S=None if law is None else law.S)
        write_json_atomic(d / "verification.json", out)
        states = read_json(d / "monte_carlo.json", {}).get("rows")
        figures.verified_sets_figure(d / "figures" / "verified_sets.png", spec, out, V, states)
        return {}

    key = {"train": _final_key(run, lander), "verification": dataclasses.asdict(vs),
           "sos": run.key(lander, "sos"), "tolerances": dataclasses.asdict(tolerances)}
    run.stage(lander, "verify", key, ["verification.json"], fn, log)
    run.update_report(lander, "verification", read_json(d / "verification.json"))


def stage_reach(run: Run, lander: str, s: StudySettings, log: Log = print, scheduler: Optional[str] = None,
                max_boxes: Optional[int] = None) -> None:
    """The reach certificate (certification.verification.reach): W, a learned time to go,
    trained and proved over D in ``reach.rounds`` counterexample-guided rounds, then the
    proved sub-boxes of the initial-condition box -> reach.json, reach_W.pt and
    reach_boxes.json. Its budget is a count of boxes (``max_boxes`` overrides
    reach.max_boxes), so a rerun repeats it."""
    from certification.verification import certify_reach
    from certification.verification.reach import funnel_target, target_box

    d = run.lander_dir(lander)
    _require_policy(d)
    rs = dataclasses.replace(s.reach, max_boxes=int(max_boxes or s.reach.max_boxes))
    rs.validate()
    tolerances = s.monte_carlo.tolerances()

    def fn():
        policy = PolicyNetwork.load(d / "policy.pt")
        target = None
        if rs.target == "funnel":
            target = funnel_target(target_box(policy.spec, tolerances), read_json(d / "verification.json", {}))
            log(f"[{lander}] reach target: {target.name}")
        rec = certify_reach(policy, rs, tolerances, folder=d, log=log, scheduler=scheduler, target=target)
        write_json_atomic(d / "reach.json", rec)
        return {}

    key = {"train": _final_key(run, lander), "reach": dataclasses.asdict(rs),
           "tolerances": dataclasses.asdict(tolerances)}
    if rs.target == "funnel":
        key["verify"] = run.key(lander, "verify")
    run.stage(lander, "reach", key, ["reach.json", "reach_boxes.json", "reach_W.pt"], fn, log)
    run.update_report(lander, "reach", read_json(d / "reach.json"))


def lander_pipeline(run: Run, lander: str, s: StudySettings, workers: int, log: Log = print,
                    scheduler: Optional[str] = None, cores: Optional[CoreShare] = None) -> None:
    """Every stage of 'pinpoint run' for one lander, in order (cached stages are skipped).

    ``cores``: this lander's schedule in a command that runs landers side by side
    (pinpoint.threads.CoreShare): at each stage it sets the torch threads and the local
    workers that stage runs on (None: ``workers`` and the process's torch threads
    throughout).

    The Monte Carlo's first landings start from the dataset's held-out test trajectories
    and take the expert's fuel from them. The expert solves it still needs (landings
    beyond the test split's count) do not depend on the policy: without a scheduler they
    run in a background process at the lowest priority while the policy trains, and the
    simulate stage finds them in the run's fuel cache."""
    data = stage_data(run, lander, s, workers, log, scheduler=scheduler)
    terminal = stage_terminal_data(run, lander, s, workers, log, scheduler=scheduler)
    prefetch = None if scheduler else _start_expert_fuel_prefetch(run, lander, s, log)

    def adopt(stage: str) -> int:  # that stage's local workers
        if cores is None:
            return workers
        cores.adopt(stage, log, lander)
        return cores.local_workers(stage)

    try:
        stage_train(run, lander, s, data, log, terminal=terminal, cores=cores)
        adopt("certify")
        stage_certify(run, lander, s, data, log)
    except BaseException:
        if prefetch is not None:
            prefetch.cancel()
        raise
    if prefetch is not None:
        start = time.perf_counter()
        solved = prefetch.wait()
        waited = time.perf_counter() - start
        log(f"[{lander}] expert fuel for the Monte Carlo: {solved} solves in the background"
            + (f" (waited {waited:.0f} s for them)" if waited > 1 else ""))
    stage_simulate(run, lander, s, adopt("simulate"), log, scheduler=scheduler)
    adopt("sos")
    stage_sos(run, lander, s, data, log)
    adopt("verify")
    stage_verify(run, lander, s, log, scheduler=scheduler)
    if s.reach.enabled:
        adopt("reach")
        stage_reach(run, lander, s, log, scheduler=scheduler)
