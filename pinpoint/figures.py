"""The study's figures (matplotlib, headless, PNG): V_dot-sign phase plots, training
curves, the open-loop policy test, Monte Carlo histories and the SOS coverage plot."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from controllers.files import read_json  # noqa: E402
from controllers.policy import in_dtype  # noqa: E402


def _save(fig, path: Path, dpi: int = 110) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def phase_plot(path, spec, X: np.ndarray, vd: np.ndarray, title: str, max_points: int = 40000) -> None:
    """V_dot-sign phase plot (paper Figs. 2-8): z-v_z (point mass) or phi-omega (rigid body)."""
    i, j = spec.phase_plane
    if len(X) > max_points:
        sel = np.random.default_rng(0).choice(len(X), max_points, replace=False)
        X, vd = X[sel], vd[sel]
    neg = vd <= 0
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax.scatter(X[neg, i], X[neg, j], s=2, c="tab:blue", label=f"V̇ ≤ 0 ({neg.sum()})", alpha=0.5, rasterized=True)
    ax.scatter(X[~neg, i], X[~neg, j], s=8, c="tab:red", label=f"V̇ > 0 ({(~neg).sum()})", rasterized=True)
    ax.set_xlabel(f"{spec.state_names[i]} [{spec.state_units[i]}]")
    ax.set_ylabel(f"{spec.state_names[j]} [{spec.state_units[j]}]")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    _save(fig, path)


def training_figure(d: Path, refined: bool = False) -> None:
    """RUN/<lander>/figures/training_curves.png from the stage logs in ``d``."""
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
        ax.set_title("refinement (validation starts)")
        ax.legend(fontsize=8)
    _save(fig, d / "figures" / "training_curves.png")


def open_loop_figure(path: Path, dataset, policy) -> None:
    """The policy against the expert's controls on three test trajectories."""
    spec = dataset.spec
    ids = [i for i in dataset.splits["test"] if (r := dataset.trajectory(i)) is not None and r["success"]][:3]
    fig, axes = plt.subplots(1, spec.num_controls, figsize=(4 * spec.num_controls, 3.2))
    p = in_dtype(policy, torch.float64)
    for i in ids:
        r = dataset.trajectory(i)
        with torch.no_grad():
            u = p.clipped(torch.as_tensor(r["states"])).numpy()
        for j, ax in enumerate(np.atleast_1d(axes)):
            line, = ax.plot(r["times"], r["controls"][:, j], lw=1.5)
            ax.plot(r["times"], u[:, j], "--", color=line.get_color(), lw=1)
            ax.set_title(f"{spec.control_names[j]} [N]: expert (—) vs π_θ(x*) (--)", fontsize=9)
            ax.set_xlabel("t [s]")
    _save(fig, path)


def monte_carlo_figure(path: Path, spec, rows: list, histories: list, max_lines: int = 200) -> None:
    """State histories of the closed-loop landings (red: not landed)."""
    fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
    for row, (t, X, _) in list(zip(rows, histories))[:max_lines]:
        color = "tab:blue" if row["landed"] else "tab:red"
        for j in range(6):
            axes.flat[j].plot(t, X[:, j], color=color, lw=0.5, alpha=0.4)
    for j, ax in enumerate(axes.flat):
        ax.set_title(f"{spec.state_names[j]} [{spec.state_units[j]}]", fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Closed-loop Monte Carlo (Drake Simulator, MultilayerPerceptron policy); red: not landed", fontsize=10)
    _save(fig, path, dpi=100)


def coverage_figure(path: Path, spec, roa: dict, xmc: np.ndarray, vd: np.ndarray) -> None:
    """The SOS region of the surrogate over X_MC states coloured by the NNLF's V_dot sign."""
    from certification.sos import SURROGATE_CAVEAT

    i, j = spec.phase_plane
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ok = vd <= 0
    ax.scatter(xmc[ok, i], xmc[ok, j], s=1, c="tab:blue", alpha=0.3, label="NNLF V̇ ≤ 0 (X_MC)", rasterized=True)
    ax.scatter(xmc[~ok, i], xmc[~ok, j], s=6, c="tab:red", label="NNLF V̇ > 0", rasterized=True)
    if roa.get("roa_rho", 0) > 0:
        P = np.array(roa["P"])
        # Projection of the ellipsoid {x^T P x <= rho} onto the (i, j) plane.
        S = np.linalg.inv(P)[np.ix_([i, j], [i, j])] * roa["roa_rho"]
        th = np.linspace(0, 2 * np.pi, 200)
        e = np.linalg.cholesky(S) @ np.vstack([np.cos(th), np.sin(th)])
        ax.plot(e[0], e[1], "k-", lw=2, label=f"SOS region of the surrogate (ρ = {roa['roa_rho']:.3g}),\n{SURROGATE_CAVEAT}")
    ax.set_xlabel(f"{spec.state_names[i]} [{spec.state_units[i]}]")
    ax.set_ylabel(f"{spec.state_names[j]} [{spec.state_units[j]}]")
    ax.set_title("SOS quadratic region (surrogate loop) vs NNLF V̇ sign", fontsize=10)
    ax.legend(fontsize=7, loc="upper right", markerscale=3)
    _save(fig, path)


def verified_sets_figure(path: Path, spec, records: dict, nnlf, rows=None, grid: int = 241) -> None:
    """Slices through the target of the verified sets {V <= c} (every other state at 0),
    in the phase plane and in a position plane, over the Monte Carlo initial states and
    the domain D; a second row zooms to the boxes D_c the sets were proved in (dashed),
    since a proved set is often far smaller than D. Only sets proved sound are drawn."""
    from certification.lyapunov import QuadraticLyapunov

    planes = [spec.phase_plane, (spec.position_indices[0], spec.position_indices[-1])]
    colors = {"nnlf": "tab:blue", "quadratic_lyapunov": "tab:orange", "quadratic_sdp": "tab:green",
              "quadratic_half": "tab:purple", "quadratic_funnel": "tab:red",
              "quadratic_lqr": "tab:brown"}
    sound = {name: rec for name, rec in records.items() if rec.get("sound")}
    windows = [(spec.domain_lower, spec.domain_upper, "domain D", True)]
    if sound:
        half = np.max([np.maximum(np.abs(rec["domain_lower"]), np.abs(rec["domain_upper"])) for rec in sound.values()], 0)
        windows.append((-1.15 * half, 1.15 * half, "zoom to the boxes D_c of the proofs", False))
    fig, axes = plt.subplots(len(windows), 2, figsize=(11, 4.6 * len(windows)), squeeze=False)
    x0 = np.array([r["x0"] for r in rows]) if rows else None
    lo, hi = spec.domain_lower, spec.domain_upper
    for row, (w_lo, w_hi, what, full) in zip(axes, windows):
        for ax, (i, j) in zip(row, planes):
            A, B = np.meshgrid(np.linspace(w_lo[i], w_hi[i], grid), np.linspace(w_lo[j], w_hi[j], grid))
            X = np.zeros((A.size, spec.num_states))
            X[:, i], X[:, j] = A.ravel(), B.ravel()
            if x0 is not None and full:
                ax.scatter(x0[:, i], x0[:, j], s=4, c="0.6", label="Monte Carlo initial states", zorder=1)
            if full:
                ax.add_patch(plt.Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ls=":",
                                           color="k", label="domain D"))
            for name, rec in sound.items():
                module = nnlf if name == "nnlf" else QuadraticLyapunov(np.array(rec["P"]), spec.num_states)
                with torch.no_grad():
                    v = in_dtype(module, torch.float64)(torch.as_tensor(X)).numpy().reshape(A.shape)
                color = colors.get(name, "k")
                if v.min() < rec["level"] < v.max():
                    ax.contour(A, B, v, levels=[rec["level"]], colors=color, linewidths=2, zorder=3)
                ax.plot([], [], color=color, lw=2, label=f"{name}: V ≤ {rec['level']:.3g} (proved)")
                if not full:
                    c_lo, c_hi = np.asarray(rec["domain_lower"]), np.asarray(rec["domain_upper"])
                    ax.add_patch(plt.Rectangle((c_lo[i], c_lo[j]), c_hi[i] - c_lo[i], c_hi[j] - c_lo[j], fill=False,
                                               ls="--", color=color, lw=1, label=f"D_c of {name}"))
            ax.set_xlim(w_lo[i], w_hi[i])
            ax.set_ylim(w_lo[j], w_hi[j])
            ax.locator_params(axis="x", nbins=5)  # millimetre zooms: long tick labels must not collide
            ax.set_xlabel(f"{spec.state_names[i]} [{spec.state_units[i]}]")
            ax.set_ylabel(f"{spec.state_names[j]} [{spec.state_units[j]}]")
            ax.set_title(f"slice {spec.state_names[i]}–{spec.state_names[j]} (other states 0), {what}", fontsize=10)
        row[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{spec.name}: sound regions of the true closed loop (branch and bound)", fontsize=11)
    _save(fig, path)
