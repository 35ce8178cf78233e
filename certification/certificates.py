"""Sampled certificates of V_dot <= 0 (Brunke et al. 2022 levels applied to c = V_dot).

A fraction of samples is an estimate. Every certificate reports its count, its sampling
distribution and its sampling unit. A one-sided 95 % Clopper-Pearson lower bound on the
probability, and the level that bound supports, are given only where the draws are
independent:

- ``sampling_unit = "state"``: independent states (X_MC test samples);
- ``sampling_unit = "trajectory"``: states along trajectories (expert test pairs, the
  Monte Carlo's logged states). The nodes of one trajectory are not independent, so the
  bound is over trajectories: the share whose every state has V_dot <= 0. The share of
  states is reported beside it, without a bound.

Level III (V_dot <= 0 on the whole domain) is never claimed from samples; the sound
certificates are in :mod:`certification.verification`.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
import torch
from scipy.stats import beta

from certification.lyapunov import vdot_policy
from controllers.policy import in_dtype
from controllers.training_loop import compute_device
from landers.errors import raise_first_bad


@dataclasses.dataclass
class CertificateSettings:
    """The sampled certificates of a study (YAML section ``certificates``)."""

    xmc_test_samples: int = 100000
    """Independent X_MC test states for nnlf_mc_test (paper: 10^6 and more)."""
    p_satisfy: float = 0.999
    """Level II threshold on P(V_dot <= 0)."""
    adversarial_steps: int = 100
    """Projected gradient ascent steps before a 100 % fraction is reported."""
    seed: int = 12345

    def validate(self) -> None:
        raise_first_bad("certificates", self, [
            ("xmc_test_samples", self.xmc_test_samples >= 1, "must be >= 1"),
            ("p_satisfy", 0 < self.p_satisfy < 1, "must be in (0, 1)"),
            ("adversarial_steps", self.adversarial_steps >= 0, "must be >= 0"),
        ])


def clopper_pearson_lower(satisfied: int, total: int, confidence: float = 0.95) -> float:
    """One-sided lower confidence bound on a success probability (independent draws)."""
    if total <= 0:
        return float("nan")
    if satisfied <= 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, satisfied, total - satisfied + 1))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Clopper-Pearson interval for k successes in n independent draws."""
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _level(lower: float, worst: float, total: int, p_satisfy: float, eps_satisfy: float) -> str:
    if total and lower >= p_satisfy:
        return "II"
    if total and worst <= eps_satisfy and eps_satisfy > 0:
        return "I"
    return "none"


def sampled_certificate(vdot_values: np.ndarray, distribution: str, p_satisfy: float = 0.999,
                        eps_satisfy: float = 0.0, adversarial_worst: Optional[float] = None,
                        trajectory_ids: Optional[np.ndarray] = None) -> dict:
    """Certificate dict for V_dot samples.

    Args:
        vdot_values: V_dot at each sample [1/s in V's units].
        distribution: what was sampled, in words.
        p_satisfy: Level II threshold on the probability.
        eps_satisfy: Level I threshold on max V_dot.
        adversarial_worst: the worst V_dot a search found (joins ``worst_vdot``).
        trajectory_ids: the trajectory of each sample; given, the sampling unit is the
            trajectory (see the module docstring), else the samples are independent states.

    Levels: "II" if the 95 % lower bound on the probability is >= p_satisfy; "I" if
    max V_dot <= eps_satisfy on the samples; else "none".
    """
    v = np.asarray(vdot_values, float)
    states = int(v.size)
    states_ok = int(np.sum(v <= 0.0))
    worst = float(v.max()) if states else float("nan")
    sampled_worst = worst
    if adversarial_worst is not None:
        worst = max(worst, float(adversarial_worst))
    out = {"distribution": distribution, "p_satisfy": p_satisfy, "worst_vdot": worst,
           "sampled_worst_vdot": sampled_worst, "states": states, "states_satisfied": states_ok,
           "state_fraction": states_ok / states if states else float("nan")}
    if trajectory_ids is None:
        satisfied, total = states_ok, states
        out["sampling_unit"] = "state"
    else:
        ids = np.asarray(trajectory_ids)
        if ids.shape != v.shape:
            raise ValueError(f"trajectory_ids has shape {ids.shape}, V_dot {v.shape}")
        unique, inverse = np.unique(ids, return_inverse=True)
        bad = np.zeros(len(unique), bool)
        np.logical_or.at(bad, inverse, ~(v <= 0.0))
        satisfied, total = int(np.sum(~bad)), int(len(unique))
        out["sampling_unit"] = "trajectory"
    lower = clopper_pearson_lower(satisfied, total)
    out.update({"satisfied": satisfied, "total": total, "fraction": satisfied / total if total else float("nan"),
                "lower_bound_95": lower, "level": _level(lower, worst, total, p_satisfy, eps_satisfy)})
    if adversarial_worst is not None:
        out["adversarial_worst_vdot"] = float(adversarial_worst)
    return out


def adversarial_search(candidate, policy, spec, starts: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                       steps: int = 100, step_size: float = 0.02, keep: int = 2048, device=None) -> dict:
    """Projected gradient ascent on V_dot(x, clip(pi(x))) over the box [lower, upper].

    Starts from the ``keep`` samples with the largest V_dot among ``starts``; the step is
    a signed gradient step scaled by the box width. Returns the worst V_dot and its state.
    ``device``: where the steps run ("cpu", the default, or "cuda").
    """
    dtype = torch.float64
    dev = compute_device(device)
    cand, pol = in_dtype(candidate, dtype).to(dev), in_dtype(policy, dtype).to(dev)
    lo = torch.as_tensor(lower, dtype=dtype, device=dev)
    hi = torch.as_tensor(upper, dtype=dtype, device=dev)
    x0 = torch.as_tensor(np.clip(starts, lower, upper), dtype=dtype, device=dev)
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
            best_val, best_x = worst, x[m].detach().cpu().numpy().copy()
        (g,) = torch.autograd.grad(vd.sum(), x)
        with torch.no_grad():
            x += step_size * width * torch.sign(g)
            x.copy_(torch.max(torch.min(x, hi), lo))
    with torch.no_grad():
        vd = vdot_policy(cand, pol, x)
        m = int(torch.argmax(vd))
        if float(vd[m]) > best_val:
            best_val, best_x = float(vd[m]), x[m].cpu().numpy().copy()
    return {"worst_vdot": best_val, "state": best_x.tolist() if best_x is not None else None,
            "box_lower": np.asarray(lower).tolist(), "box_upper": np.asarray(upper).tolist(), "steps": steps}


def xmc_support_box(spec, sigmas: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """The box searched adversarially for X_MC: +-4 sigma (tilt capped at its limit)."""
    hi = sigmas * spec.xmc_sigma
    if spec.tilt_index is not None:
        hi = hi.copy()
        hi[spec.tilt_index] = min(hi[spec.tilt_index], spec.tilt_limit)
    return -hi, hi
