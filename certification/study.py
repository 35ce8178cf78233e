"""The study's stages, cached and resumable, writing RUN/<lander>/... and RUN/report.json.

Each stage records in RUN/<lander>/stages.json a key (hash of its settings and of the
keys of the stages it depends on). A rerun skips a stage whose key and outputs are
unchanged, so changing a late stage's settings redoes only that stage and the ones
after it; an interrupted stage resumes from its own checkpoints where it has them
(the campaign per trajectory, constrained training per episode).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from certification.certificates import (
    adversarial_search,
    phase_plot,
    sampled_certificate,
    xmc_support_box,
)
from certification.errors import PinpointError
from certification.lyapunov import (NeuralLyapunov, QuadraticLyapunov, batched_vdot, closed_loop_jacobian,
                                    local_growth_rate)
from certification.settings import StudySettings, to_dict
from certification.training import (
    constrained_training,
    make_nnlf,
    pretrain_on_expert,
    pretrain_on_policy,
)
from controllers.campaign import (
    CampaignSettings,
    DatasetError,
    LocalProcessExecutor,
    SerialExecutor,
    TrajectoryDataset,
    run_campaign,
    software_versions,
    write_json_atomic,
)
from controllers.closed_loop import ExpertStarts, RolloutObjective, refine_policy
from controllers.policy import PolicyNetwork, policy_mse, train_policy
from landers.spec import canonical_lander_name

STAGES = ("data", "train", "certify", "simulate", "sos")


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_json(path: Path, data) -> None:
    write_json_atomic(path, data, default=_json_default)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def read_json(path: Path, default=None):
    path = Path(path)
    if not path.exists():
        return default
    return json.loads(path.read_text())


class Run:
    """A run folder: RUN/report.json (all landers) and RUN/<lander>/ per lander."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def lander_dir(self, lander: str) -> Path:
        return self.root / canonical_lander_name(lander)

    @property
    def report_path(self) -> Path:
        return self.root / "report.json"

    def report(self) -> dict:
        return read_json(self.report_path, {})

    def update_report(self, lander: str, section: str, value) -> None:
        rep = self.report()
        rep.setdefault(canonical_lander_name(lander), {})
        entry = rep[canonical_lander_name(lander)]
        if isinstance(value, dict) and isinstance(entry.get(section), dict):
            entry[section].update(value)
        else:
            entry[section] = value
        write_json(self.report_path, rep)

    def landers(self) -> list[str]:
        return [d.name for d in sorted(self.root.iterdir()) if d.is_dir() and (d / "stages.json").exists()] \
            if self.root.exists() else []

    # ------------------------------------------------------------------ caching
    def stages(self, lander: str) -> dict:
        return read_json(self.lander_dir(lander) / "stages.json", {})

    def stage(self, lander: str, name: str, key_material, outputs: list[str], fn: Callable[[], dict],
              log: Callable[[str], None] = print) -> dict:
        d = self.lander_dir(lander)
        d.mkdir(parents=True, exist_ok=True)
        key = _hash(key_material)
        done = self.stages(lander).get(name)
        if done and done.get("key") == key and all((d / o).exists() for o in outputs):
            log(f"[{lander}] {name}: cached ({done.get('seconds', 0):.1f} s when run)")
            return done
        log(f"[{lander}] {name}: running")
        start = time.perf_counter()
        info = fn() or {}
        record = {"key": key, "seconds": time.perf_counter() - start, "finished": time.time(), **info}
        st = self.stages(lander)
        st[name] = record
        write_json(d / "stages.json", st)
        rep = self.report()
        rep.setdefault(lander, {}).setdefault("timings", {})[name] = record["seconds"]
        write_json(self.report_path, rep)
        return record

    def key(self, lander: str, name: str) -> Optional[str]:
        return self.stages(lander).get(name, {}).get("key")


# ----------------------------------------------------------------------------- stages
def stage_data(run: Run, lander: str, s: StudySettings, workers: int, log=print, data_dir: Optional[Path] = None):
    """Expert campaign into RUN/<lander>/data (or use an existing dataset folder)."""
    d = run.lander_dir(lander)
    data = Path(data_dir) if data_dir else d / "data"
    campaign = CampaignSettings(lander=lander, trajectories=s.data.trajectories_for(lander), seed=s.data.seed,
                                expert=s.data.expert)
    _campaign_stage(run, lander, "data", "dataset", campaign, data, workers, log)
    return data


def _campaign_stage(run: Run, lander: str, stage: str, section: str, campaign: CampaignSettings, data: Path,
                    workers: int, log) -> None:
    """One cached expert campaign into ``data``, summarised in report section ``section``."""

    def fn():
        executor = LocalProcessExecutor(workers) if workers > 1 else SerialExecutor()
        info = run_campaign(data, campaign, executor=executor)
        return {"data_dir": str(data), "dataset": {k: info[k] for k in ("splits", "median_solve_seconds",
                                                                          "median_iterations", "completed")},
                "failures": len(info["failures"])}

    rec = run.stage(lander, stage, {"campaign": campaign.identity(), "data": str(data)}, [], fn, log)
    run.update_report(lander, section, rec.get("dataset", {}))


def stage_terminal_data(run: Run, lander: str, s: StudySettings, workers: int, log=print) -> Optional[Path]:
    """The terminal-phase expert campaign into RUN/<lander>/data_terminal (None when
    data.terminal_trajectories is 0): initial positions from the box scaled by
    data.terminal_position_scale, split 4 : 1 : 0 (train, validation; never test)."""
    if s.data.terminal_trajectories == 0:
        return None
    d = run.lander_dir(lander)
    data = d / "data_terminal"
    campaign = CampaignSettings(lander=lander, trajectories=s.data.terminal_trajectories, seed=s.data.seed + 1,
                                split=(4, 1, 0), expert=s.data.expert,
                                position_scale=s.data.terminal_position_scale)
    _campaign_stage(run, lander, "data.terminal", "dataset_terminal", campaign, data, workers, log)
    return data


def _load_splits(data: Path):
    try:
        ds = TrajectoryDataset(data)
    except DatasetError as err:
        raise PinpointError(str(err)) from err
    return ds, {k: ds.pairs(k) for k in ("train", "validation", "test")}


def stage_train(run: Run, lander: str, s: StudySettings, data: Path, log=print, device: str = "cpu",
                terminal: Optional[Path] = None):
    """Behavioral cloning, NNLF steps 1 and 2, constrained maximin co-training.

    ``terminal``: a terminal-phase dataset (stage_terminal_data) whose train and
    validation pairs join those of ``data``; the test split is always ``data``'s."""
    d = run.lander_dir(lander)
    ds, sp = _load_splits(data)
    if ds.spec.name != canonical_lander_name(lander):
        raise PinpointError(f"dataset {data} is for {ds.spec.name}, not {lander}")
    spec = ds.spec
    (X, U, _), (Xv, Uv, _), (Xt, Ut, _) = sp["train"], sp["validation"], sp["test"]
    if len(X) == 0:
        raise PinpointError(f"dataset {data} has no solved training trajectories; generate more")
    terminal_key = None
    if terminal is not None:
        tds, tsp = _load_splits(terminal)
        if tds.spec.name != spec.name:
            raise PinpointError(f"terminal dataset {terminal} is for {tds.spec.name}, not {spec.name}")
        X, U = np.concatenate([X, tsp["train"][0]]), np.concatenate([U, tsp["train"][1]])
        Xv, Uv = np.concatenate([Xv, tsp["validation"][0]]), np.concatenate([Uv, tsp["validation"][1]])
        terminal_key = run.key(lander, "data.terminal") or str(terminal)
        log(f"{spec.name}: + terminal-phase pairs: {len(tsp['train'][0])} train, {len(tsp['validation'][0])} validation")
    if s.imitation.symmetry_augmentation:
        X, U = spec.symmetry_images(X, U)
        Xv, Uv = spec.symmetry_images(Xv, Uv)
        log(f"{spec.name}: symmetry augmentation x{1 + len(spec.symmetries)}: {len(X)} train, {len(Xv)} validation pairs")
    data_key = run.key(lander, "data") or _hash(sorted(p.name for p in (data / "trajectories").glob("*.npz")))

    def fn_bc():
        res = train_policy(spec.name, X, U, Xv, Uv, s.imitation)
        res.policy.save(d / "policy_pretrained.pt", {"best_epoch": res.best_epoch})
        write_json(d / "bc_log.json", {"train_loss": res.train_loss, "validation_loss": res.validation_loss,
                                       "best_epoch": res.best_epoch, "seconds": res.seconds})
        return {"best_epoch": res.best_epoch}

    bc_key = {"data": data_key, "imitation": dataclasses.asdict(s.imitation)}
    if terminal_key is not None:  # absent when unused, so earlier runs stay cached
        bc_key["terminal"] = terminal_key
    rec = run.stage(lander, "train.imitation", bc_key, ["policy_pretrained.pt"], fn_bc, log)

    # Closed-loop refinement (controllers.closed_loop): starts on the expert's train and
    # validation trajectories, the terminal campaign's included; read only when a stage runs.
    cl = s.closed_loop
    refine = cl.steps > 0

    @functools.cache
    def starts(split: str) -> Optional[ExpertStarts]:
        recs = [ds.trajectory(i) for i in ds.splits[split]]
        if terminal is not None:
            recs += [tds.trajectory(i) for i in tds.splits[split]]
        if not any(r is not None and r["success"] for r in recs):
            return None
        return ExpertStarts(spec, recs, s.imitation.symmetry_augmentation)

    start_policy = "policy_pretrained.pt"
    upstream = rec["key"]
    if refine:
        def fn_refine():
            res = refine_policy(PolicyNetwork.load(d / "policy_pretrained.pt"), starts("train"), starts("validation"),
                                X, U, cl)
            res.policy.save(d / "policy_refined.pt", {"best_step": res.best_step})
            write_json(d / "refine_log.json", {"log": res.log, "best_step": res.best_step, "seconds": res.seconds})
            return {"best_step": res.best_step}

        ref_rec = run.stage(lander, "train.closed_loop", {"bc": rec["key"], "closed_loop": dataclasses.asdict(cl)},
                            ["policy_refined.pt"], fn_refine, log)
        start_policy, upstream = "policy_refined.pt", ref_rec["key"]

    def fn_nnlf():
        V = make_nnlf(spec, s.nnlf)
        log1 = pretrain_on_expert(V, spec, X, U, s.nnlf)
        V.save(d / "nnlf_step1.pt")
        policy = PolicyNetwork.load(d / start_policy)
        log2 = pretrain_on_policy(V, policy, spec, s.nnlf)
        V.save(d / "nnlf_step2.pt")
        write_json(d / "nnlf_log.json", {"step1": log1, "step2": log2})
        return {}

    nnlf_key = {"bc": upstream, "nnlf": dataclasses.asdict(s.nnlf)}
    rec2 = run.stage(lander, "train.nnlf", nnlf_key, ["nnlf_step1.pt", "nnlf_step2.pt"], fn_nnlf, log)

    def fn_con():
        policy = PolicyNetwork.load(d / start_policy)
        V = NeuralLyapunov.load(d / "nnlf_step2.pt")
        objective = RolloutObjective(spec, starts("train"), cl) if s.constrained.rollout_weight > 0 else None
        out = constrained_training(V, policy, spec, X, U, Xv, Uv, s.constrained, checkpoint=ck, rollout=objective)
        policy.save(d / "policy.pt", {"converged": out["converged"]})
        V.save(d / "nnlf.pt")
        write_json(d / "constrained_log.json", out)
        return {"converged": out["converged"], "episodes": len(out["episodes"])}

    con_key = {"nnlf": rec2["key"], "constrained": dataclasses.asdict(s.constrained)}
    if s.constrained.rollout_weight > 0:  # absent when unused, so earlier runs stay cached
        con_key["closed_loop"] = dataclasses.asdict(cl)
    # The checkpoint's name carries the settings hash, so an interrupted run resumes only
    # into the same problem; checkpoints of other settings are left alone until done.
    ck = d / f"constrained_checkpoint_{_hash(con_key)}.pt"
    con_rec = run.stage(lander, "train.constrained", con_key, ["policy.pt", "nnlf.pt"], fn_con, log)
    for old in d.glob("constrained_checkpoint_*.pt"):
        old.unlink()
    pre = PolicyNetwork.load(d / "policy_pretrained.pt")
    post = PolicyNetwork.load(d / "policy.pt")
    run.update_report(lander, "policy", {
        "open_loop_test_mse": policy_mse(post, Xt, Ut),
        "open_loop_test_mse_pretrained": policy_mse(pre, Xt, Ut),
        "open_loop_test_mse_refined": policy_mse(PolicyNetwork.load(d / start_policy), Xt, Ut) if refine else None,
        "closed_loop_refinement_steps": int(cl.steps),
        "constrained_rollout_weight": float(s.constrained.rollout_weight),
        "equilibrium_error": post.equilibrium_error(),
        "pin_equilibrium": post.pin_equilibrium,
        "test_pairs": int(len(Xt)),
        "constrained_converged": bool(con_rec.get("converged", False)),
        "constrained_episodes": int(con_rec.get("episodes", 0)),
    })
    _training_figures(d, spec, refined=refine)
    return con_rec


def stage_certify(run: Run, lander: str, s: StudySettings, data: Path, log=print):
    d = run.lander_dir(lander)
    ds, sp = _load_splits(data)
    spec = ds.spec
    Xt, Ut, _ = sp["test"]
    cs = s.certificates

    def fn():
        figs = d / "figures"
        figs.mkdir(exist_ok=True)
        certs = {}
        q = QuadraticLyapunov(num_states=spec.num_states)
        vq = batched_vdot(q, spec, Xt, Ut)
        certs["quadratic_expert_test"] = sampled_certificate(
            vq, "expert test states and controls (all nodes of the test trajectories), V = x^T x / 2", cs.p_satisfy)
        phase_plot(figs / "vdot_quadratic_expert_test.png", spec, Xt, vq, "V = ½xᵀx on expert test pairs")
        V1 = NeuralLyapunov.load(d / "nnlf_step1.pt")
        v1 = batched_vdot(V1, spec, Xt, Ut)
        certs["nnlf_expert_test"] = sampled_certificate(
            v1, "expert test states and controls, NNLF after step 1", cs.p_satisfy)
        phase_plot(figs / "vdot_nnlf_expert_test.png", spec, Xt, v1, "NNLF (step 1) on expert test pairs")
        V = NeuralLyapunov.load(d / "nnlf.pt")
        policy = PolicyNetwork.load(d / "policy.pt")
        xmc = spec.sample_xmc(np.random.default_rng([cs.seed, 1]), cs.xmc_test_samples)
        vm = batched_vdot(V, spec, xmc, policy=policy)
        lo, hi = xmc_support_box(spec)
        adv = adversarial_search(V, policy, spec, xmc, lo, hi, steps=cs.adversarial_steps)
        certs["nnlf_mc_test"] = sampled_certificate(
            vm, spec.xmc_description() + ", independent test sample, u = clip(pi(x))", cs.p_satisfy,
            adversarial_worst=adv["worst_vdot"])
        certs["nnlf_mc_test"]["adversarial"] = adv
        phase_plot(figs / "vdot_nnlf_mc_test.png", spec, xmc, vm, "NNLF, X_MC test under π_θ")
        # The paper's baseline on the closed loop too, for comparison.
        vqm = batched_vdot(q, spec, xmc, policy=policy)
        certs["quadratic_mc_test"] = sampled_certificate(vqm, spec.xmc_description() + ", V = x^T x / 2, u = clip(pi(x))", cs.p_satisfy)
        write_json(d / "certificates.json", certs)
        _open_loop_figure(figs / "open_loop_policy_test.png", ds, policy)
        return {}

    key = {"train": run.key(lander, "train.constrained"), "cert": dataclasses.asdict(cs)}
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


# ----------------------------------------------------------------------------- figures
def _training_figures(d: Path, spec, refined: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = d / "figures"
    figs.mkdir(exist_ok=True)
    bc = read_json(d / "bc_log.json", {})
    nn = read_json(d / "nnlf_log.json", {})
    con = read_json(d / "constrained_log.json", {})
    ref = read_json(d / "refine_log.json", {}) if refined else {}
    fig, axes = plt.subplots(1, 4 if ref else 3, figsize=(17 if ref else 13, 3.6))
    if bc:
        axes[0].semilogy(bc["train_loss"], label="train (normalised)")
        axes[0].semilogy(bc["validation_loss"], label="validation [N²]")
        axes[0].set_title("behavioral cloning MSE")
        axes[0].set_xlabel("epoch")
        axes[0].legend(fontsize=8)
    if nn:
        for k, lab in (("step1", "step 1: expert pairs"), ("step2", "step 2: X_MC under π")):
            axes[1].plot([r["max_vdot"] for r in nn[k]], label=lab)
        axes[1].axhline(0, color="k", lw=0.5)
        axes[1].set_yscale("symlog", linthresh=1e-3)
        axes[1].set_title("NNLF pretraining: batch max V̇")
        axes[1].set_xlabel("Adam step")
        axes[1].legend(fontsize=8)
    if con and con.get("episodes"):
        ep = con["episodes"]
        ax = axes[2]
        ax.plot([e["max_vdot_val"] for e in ep], label="max V̇ (validation X_MC)")
        ax.plot([e["lambda"] for e in ep], label="λ")
        ax.plot([e["mse_val"] for e in ep], label="imitation MSE_val [N²]")
        if "rollout_terminal" in ep[0]:
            ax.plot([e["rollout_terminal"] for e in ep], label="rollout terminal term (batch)")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_xlabel("episode")
        ax.set_title("constrained maximin")
        ax.legend(fontsize=8)
    if ref:
        ax = axes[3]
        steps = [e["step"] for e in ref["log"]]
        ax.plot(steps, [e["terminal"] for e in ref["log"]], "o-", label="terminal term")
        ax.plot(steps, [e["fuel_excess"] for e in ref["log"]], "s-", label="fuel excess (relative)")
        ax.plot(steps, [e["mse_normalised"] for e in ref["log"]], "^-", label="imitation MSE (normalised)")
        ax.axvline(ref["best_step"], color="k", lw=0.5, ls="--", label="kept")
        ax.set_xlabel("Adam step")
        ax.set_title("closed-loop refinement (validation starts)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(figs / "training_curves.png", dpi=110)
    plt.close(fig)


def _open_loop_figure(path: Path, ds: TrajectoryDataset, policy: PolicyNetwork) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = ds.spec
    ids = [i for i in ds.splits["test"] if (r := ds.trajectory(i)) is not None and r["success"]][:3]
    fig, axes = plt.subplots(1, spec.num_controls, figsize=(4 * spec.num_controls, 3.2))
    p = policy.to(torch.float64)
    for i in ids:
        r = ds.trajectory(i)
        with torch.no_grad():
            u = p.clipped(torch.as_tensor(r["states"])).numpy()
        for j, ax in enumerate(np.atleast_1d(axes)):
            line, = ax.plot(r["times"], r["controls"][:, j], lw=1.5)
            ax.plot(r["times"], u[:, j], "--", color=line.get_color(), lw=1)
            ax.set_title(f"{spec.control_names[j]} [N]: expert (—) vs π_θ(x*) (--)", fontsize=9)
            ax.set_xlabel("t [s]")
    policy.to(torch.float32)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def record_run_metadata(run: Run, s: StudySettings, landers: list[str], argv: list[str]) -> None:
    run.root.mkdir(parents=True, exist_ok=True)
    write_json(run.root / "settings.json", {"settings": to_dict(s), "landers": landers, "command": argv,
                                           "software": software_versions()})


def stage_simulate(run: Run, lander: str, s: StudySettings, workers: int, log=print, landings: Optional[int] = None):
    from certification.monte_carlo import run_monte_carlo

    d = run.lander_dir(lander)
    mc = dataclasses.replace(s.monte_carlo, landings=landings or s.monte_carlo.landings)
    if not (d / "policy.pt").exists():
        raise PinpointError(f"{d} has no trained policy; run 'pinpoint train' (or 'pinpoint run') first")

    def fn():
        out = run_monte_carlo(d / "policy.pt", d / "nnlf.pt", mc, workers=workers, expert_settings=s.data.expert, out_dir=d)
        write_json(d / "monte_carlo.json", out)
        return {}

    key = {"train": run.key(lander, "train.constrained"), "mc": dataclasses.asdict(mc), "expert": dataclasses.asdict(s.data.expert)}
    run.stage(lander, "simulate", key, ["monte_carlo.json"], fn, log)
    out = read_json(d / "monte_carlo.json")
    run.update_report(lander, "monte_carlo", out["summary"])
    run.update_report(lander, "certificates", {"nnlf_closed_loop": out["certificate"]})


def stage_sos(run: Run, lander: str, s: StudySettings, data: Path, log=print):
    from certification.sos import best_quadratic_on_pairs, coverage, roa_certificate
    from controllers.expert import numeric_derivatives

    d = run.lander_dir(lander)
    if not (d / "policy.pt").exists():
        raise PinpointError(f"{d} has no trained policy; run 'pinpoint train' (or 'pinpoint run') first")
    ds, sp = _load_splits(data)
    spec = ds.spec
    Xt, Ut, _ = sp["test"]

    def fn():
        best = best_quadratic_on_pairs(spec, Xt, numeric_derivatives(spec, Xt, Ut), solver="clarabel")
        # Cross-check the SDP's share on all test pairs in physical units.
        vq = batched_vdot(QuadraticLyapunov(np.array(best["best_P"]), spec.num_states), spec, Xt, Ut)
        best["quadratic_expert_best_fraction_all_test_pairs"] = float(np.mean(vq <= 0))
        policy = PolicyNetwork.load(d / "policy.pt")
        roa = roa_certificate(policy, spec, s.sos.surrogate_degree, s.sos.surrogate_radius,
                              s.sos.multiplier_degree, s.sos.solver, check_samples=s.sos.check_samples)
        V = NeuralLyapunov.load(d / "nnlf.pt")
        rng = np.random.default_rng(77)
        xmc = spec.sample_xmc(rng, 50000)
        box = spec.sample_initial_states(rng, 50000)
        cov = coverage(spec, roa.get("P", np.eye(6)), roa["roa_rho"], batched_vdot(V, spec, xmc, policy=policy), xmc,
                       box, batched_vdot(V, spec, box, policy=policy))
        out = {"best_quadratic": best, "roa": roa, "coverage": cov}
        write_json(d / "sos.json", out)
        _coverage_figure(d / "figures" / "sos_vs_nnlf_coverage.png", spec, roa, V, policy, xmc)
        return {}

    key = {"train": run.key(lander, "train.constrained"), "sos": dataclasses.asdict(s.sos), "data": run.key(lander, "data")}
    run.stage(lander, "sos", key, ["sos.json"], fn, log)
    out = read_json(d / "sos.json")
    run.update_report(lander, "sos", {
        "quadratic_expert_best_fraction": out["best_quadratic"]["quadratic_expert_best_fraction_all_test_pairs"],
        "quadratic_expert_all_pairs_feasible": out["best_quadratic"]["all_pairs_feasible"],
        "quadratic_sdp_pairs": out["best_quadratic"]["pairs"],
        "quadratic_sdp_fraction": out["best_quadratic"]["quadratic_expert_best_fraction"],
        "roa_rho": out["roa"]["roa_rho"],
        "roa_surrogate_error": out["roa"]["roa_surrogate_error"],
        "roa_check_positive_vdot_true_closed_loop": out["roa"].get("check_positive_vdot_true_closed_loop"),
        "roa_check_samples": out["roa"].get("check_samples"),
        "solver": out["roa"]["solver"],
        "coverage": out["coverage"],
    })


def _coverage_figure(path: Path, spec, roa, V, policy, xmc):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    i, j = spec.phase_plane
    vd = batched_vdot(V, spec, xmc, policy=policy)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ok = vd <= 0
    ax.scatter(xmc[ok, i], xmc[ok, j], s=1, c="tab:blue", alpha=0.3, label="NNLF V̇ ≤ 0 (X_MC)", rasterized=True)
    ax.scatter(xmc[~ok, i], xmc[~ok, j], s=6, c="tab:red", label="NNLF V̇ > 0", rasterized=True)
    if roa.get("roa_rho", 0) > 0:
        P = np.array(roa["P"])
        # Projection of the ellipsoid {x^T P x <= rho} onto the (i, j) plane.
        S = np.linalg.inv(P)[np.ix_([i, j], [i, j])] * roa["roa_rho"]
        th = np.linspace(0, 2 * np.pi, 200)
        L = np.linalg.cholesky(S)
        e = L @ np.vstack([np.cos(th), np.sin(th)])
        ax.plot(e[0], e[1], "k-", lw=2, label=f"SOS quadratic ROA (ρ = {roa['roa_rho']:.3g})")
    ax.set_xlabel(f"{spec.state_names[i]} [{spec.state_units[i]}]")
    ax.set_ylabel(f"{spec.state_names[j]} [{spec.state_units[j]}]")
    ax.set_title("SOS quadratic region vs NNLF certificate", fontsize=10)
    ax.legend(fontsize=7, loc="upper right", markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
