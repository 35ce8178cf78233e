"""Sampled certificates of V_dot <= 0 (Brunke et al. 2022 levels applied to c = V_dot).

A fraction of samples is an estimate: every certificate reports the count, the
sampling distribution, a one-sided 95 % Clopper-Pearson lower bound on P(V_dot <= 0),
the level that bound supports, and the worst V_dot found. Level III (V_dot <= 0 on the
whole domain) is never claimed from samples.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from scipy.stats import beta

from certification.lyapunov import vdot_policy


def clopper_pearson_lower(satisfied: int, total: int, confidence: float = 0.95) -> float:
    """One-sided lower confidence bound on a success probability."""
    if total <= 0:
        return float("nan")
    if satisfied <= 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, satisfied, total - satisfied + 1))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def sampled_certificate(vdot_values: np.ndarray, distribution: str, p_satisfy: float = 0.999,
                        eps_satisfy: float = 0.0, adversarial_worst: Optional[float] = None) -> dict:
    """Certificate dict for V_dot samples.

    Levels: "II" if the 95 % lower bound on P(V_dot <= 0) is >= p_satisfy;
    "I" if max V_dot <= eps_satisfy on the samples; else "none".
    """
    v = np.asarray(vdot_values, float)
    total = int(v.size)
    satisfied = int(np.sum(v <= 0.0))
    lower = clopper_pearson_lower(satisfied, total)
    worst = float(v.max()) if total else float("nan")
    if adversarial_worst is not None:
        worst = max(worst, float(adversarial_worst))
    if total and lower >= p_satisfy:
        level = "II"
    elif total and worst <= eps_satisfy and eps_satisfy > 0:
        level = "I"
    else:
        level = "none"
    out = {
        "satisfied": satisfied,
        "total": total,
        "fraction": satisfied / total if total else float("nan"),
        "lower_bound_95": lower,
        "level": level,
        "p_satisfy": p_satisfy,
        "worst_vdot": worst,
        "sampled_worst_vdot": float(v.max()) if total else float("nan"),
        "distribution": distribution,
    }
    if adversarial_worst is not None:
        out["adversarial_worst_vdot"] = float(adversarial_worst)
    return out


def adversarial_search(candidate, policy, spec, starts: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                       steps: int = 100, step_size: float = 0.02, keep: int = 2048) -> dict:
    """Projected gradient ascent on V_dot(x, clip(pi(x))) over the box [lower, upper].

    Starts from the ``keep`` samples with the largest V_dot among ``starts``; the step is
    a signed gradient step scaled by the box width. Returns the worst V_dot and its state.
    """
    dtype = torch.float64
    cand, pol = candidate.to(dtype), policy.to(dtype)
    lo = torch.as_tensor(lower, dtype=dtype)
    hi = torch.as_tensor(upper, dtype=dtype)
    x0 = torch.as_tensor(np.clip(starts, lower, upper), dtype=dtype)
    with torch.no_grad():
        vd0 = vdot_policy(cand, pol, x0)
    top = torch.argsort(vd0, descending=True)[:keep]
    x = x0[top].clone().requires_grad_(True)
    width = hi - lo
    best_val, best_x = -np.inf, None
    for _ in range(steps):
        vd = vdot_policy(cand, pol, x)
        m = int(torch.argmax(vd))
        worst = float(vd[m].detach())
        if worst > best_val:
            best_val, best_x = worst, x[m].detach().numpy().copy()
        (g,) = torch.autograd.grad(vd.sum(), x)
        with torch.no_grad():
            x += step_size * width * torch.sign(g)
            x.copy_(torch.max(torch.min(x, hi), lo))
    with torch.no_grad():
        vd = vdot_policy(cand, pol, x)
        m = int(torch.argmax(vd))
        if float(vd[m]) > best_val:
            best_val, best_x = float(vd[m]), x[m].numpy().copy()
    candidate.to(torch.float32)
    policy.to(torch.float32)
    return {"worst_vdot": best_val, "state": best_x.tolist() if best_x is not None else None,
            "box_lower": np.asarray(lower).tolist(), "box_upper": np.asarray(upper).tolist(), "steps": steps}


def xmc_support_box(spec, sigmas: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """The box searched adversarially for X_MC: +-4 sigma (tilt capped at its limit)."""
    hi = sigmas * spec.xmc_sigma
    if spec.tilt_index is not None:
        hi = hi.copy()
        hi[spec.tilt_index] = min(hi[spec.tilt_index], spec.tilt_limit)
    return -hi, hi


def phase_plot(path, spec, X: np.ndarray, vd: np.ndarray, title: str, max_points: int = 40000) -> None:
    """V_dot-sign phase plot (paper Figs. 2-8): z-v_z (point mass) or phi-omega (rigid body)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
