"""RUN/report.md from RUN/report.json and RUN/settings.json (``pinpoint report RUN``)."""

from __future__ import annotations

import json
from pathlib import Path

PAPER = {
    "point-mass": {"quadratic_expert_test": "74.8 %", "nnlf_expert_test": "100 %", "nnlf_mc_test": "100 %",
                   "monte_carlo": "1000 / 1000 land", "nnlf_closed_loop": "99.9935 %"},
    "rigid-body": {"quadratic_expert_test": "72.7 %", "nnlf_expert_test": "100 %", "nnlf_mc_test": "99.9999 %",
                   "monte_carlo": "1000 / 1000 land", "nnlf_closed_loop": "99.9999 %"},
}
ROWS = [
    ("quadratic_expert_test", "P(V̇ ≤ 0), V = ½xᵀx, expert test pairs"),
    ("nnlf_expert_test", "P(V̇_φ ≤ 0), expert test pairs (NNLF step 1)"),
    ("nnlf_mc_test", "P(V̇_φ ≤ 0), X_MC test under π_θ (after constrained training)"),
    ("nnlf_closed_loop", "P(V̇_φ ≤ 0) on simulated closed-loop states"),
]
FIGURES = [
    ("vdot_quadratic_expert_test.png", "V̇ sign, quadratic V on expert test pairs"),
    ("vdot_nnlf_expert_test.png", "V̇ sign, NNLF (step 1) on expert test pairs"),
    ("vdot_nnlf_mc_test.png", "V̇ sign, NNLF on X_MC test states under π_θ"),
    ("vdot_nnlf_closed_loop.png", "V̇ sign, NNLF on simulated states"),
    ("training_curves.png", "Training: behavioral cloning, NNLF pretraining, constrained maximin"),
    ("open_loop_policy_test.png", "Open-loop policy test on expert test trajectories"),
    ("monte_carlo_histories.png", "Monte Carlo closed-loop histories"),
    ("verified_sets.png", "Verified sets {V ≤ c} of the true closed loop, slices through the target"),
    ("sos_vs_nnlf_coverage.png", "SOS quadratic region of the policy's polynomial surrogate (surrogate only, not a "
                                 "certificate of the true loop) vs the NNLF's V̇ sign"),
]


def _interval(v) -> str:
    if not v or any(x is None or x != x for x in v):
        return "—"
    return f"[{v[0]:.2f} %, {v[1]:.2f} %]"


def _pct(x):
    return "—" if x is None else f"{100 * x:.4f} %"


def _f(x, fmt="{:.4g}"):
    try:
        return fmt.format(x)
    except (TypeError, ValueError):
        return "—"


def _value_table(title: str, rows: list) -> list:
    """Markdown lines of a report subsection holding a two-column (quantity, value) table."""
    return [f"### {title}", "", "| | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows), ""]


def _proved_phrase(name: str, v: dict) -> str:
    """'NAME (c = ..., largest box inside ±(...), its landing-time bound, X_MC mass ...)' for a
    sound verification record.

    The sets proved in a quick budget can hold no sampled X_MC state, so a mass of 0 is
    given as the count it is (0 of N samples), and the box's half-widths (state units: m,
    m/s, rad, rad/s) say how large the set is."""
    bits = [f"c = {_f(v.get('level'), '{:.3g}')}"]
    hw = v.get("inner_box_half_widths")
    if hw:
        bits.append("largest box inside ±(" + ", ".join(f"{h:.2g}" for h in hw) + ")")
    if v.get("tolerance_box_multiple"):
        bits.append(f"{v['tolerance_box_multiple']:.3g} × the tolerances' box inside")
    if v.get("landing_time_bound") is not None:
        bits.append(f"into the tolerances' box within {v['landing_time_bound']:.3g} s")
    mass, n = v.get("xmc_mass"), v.get("size_samples")
    if mass == 0 and n:
        bits.append(f"X_MC mass 0 of {n:,} samples")
    else:
        bits.append(f"X_MC mass {_pct(mass)}")
    return f"{name} ({', '.join(bits)})"


def summary_lines(rep: dict) -> list:
    """At most ten lines: what was proved, what was only sampled, what failed or fell short."""
    certified, sampled, failed = [], [], []
    for lander, r in rep.items():
        if not isinstance(r, dict):
            continue
        ver = r.get("verification", {})
        proved = [_proved_phrase(CANDIDATE_NAMES.get(n, n), v) for n, v in ver.items() if v.get("sound")]
        proved += [jacobian_phrase(CANDIDATE_NAMES.get(n, n), v["jacobian"]) for n, v in ver.items()
                   if (v.get("jacobian") or {}).get("sound")]
        if proved:
            certified.append(f"{lander}: " + "; ".join(proved))
        for n, v in ver.items():
            if inside_tolerances(v):
                failed.append(f"{lander}: {CANDIDATE_NAMES.get(n, n)}'s proved set lies inside the landing tolerances: "
                              "it proves nothing about landing")
            jac = v.get("jacobian") or {}
            if jac.get("sound") and jac.get("tolerance_level") is not None and jac["level"] <= jac["tolerance_level"]:
                failed.append(f"{lander}: {CANDIDATE_NAMES.get(n, n)}'s Jacobian funnel lies inside the landing "
                              "tolerances: it proves nothing about landing")
        if "reach" in r:
            reach = r["reach"] or {}
            (certified if reach.get("sound") and reach.get("proved_boxes") else failed).append(
                reach_sentence(lander, reach))
        not_proved = [n for n, v in ver.items() if not v.get("sound")]
        if not_proved:
            failed.append(f"{lander}: not proved: {', '.join(not_proved)}")
        certs, mc = r.get("certificates", {}), r.get("monte_carlo")
        bits = []
        if "nnlf_mc_test" in certs:
            xc = certs["nnlf_mc_test"]
            bits.append(f"X_MC P(V̇ ≤ 0) {_pct(xc['fraction'])}")
            if xc.get("level") == "none" and xc.get("lower_bound_95") is not None:
                failed.append(f"{lander}: X_MC's 95 % lower bound {_pct(xc['lower_bound_95'])} is under "
                              f"p_satisfy {_pct(xc.get('p_satisfy'))} (no Level II)")
        if "nnlf_closed_loop" in certs:
            c = certs["nnlf_closed_loop"]
            bits.append(f"simulated states {_pct(c.get('state_fraction', c['fraction']))}")
        if mc:
            bits.append(f"landed {mc['landed']}/{mc['landings']}, median fuel gap {_f(mc.get('fuel_gap_median_pct'), '{:.2f}')} %")
        loc = r.get("local_linearisation")
        if loc:
            bits.append(f"γ = {_f(loc['nnlf_growth_rate'], '{:.3g}')} 1/s")
            if not loc["nnlf_locally_decreasing"]:
                failed.append(f"{lander}: the NNLF grows near the target (γ ≥ 0)")
        if bits:
            sampled.append(f"{lander}: " + ", ".join(bits))
        sos = r.get("sos")
        if sos and sos.get("quadratic_sdp_solved") is False:
            failed.append(f"{lander}: the quadratic SDP failed ({sos.get('quadratic_sdp_status')})")
        if r.get("dataset", {}).get("failures"):
            failed.append(f"{lander}: {r['dataset']['failures']} expert trajectories without a validated solution")
    lines = [f"- **Proved** (sound bounds, true closed loop): {' | '.join(certified) or 'nothing'}",
             f"- **Sampled only** (estimates, not guarantees): {' | '.join(sampled) or '—'}",
             "- **SOS regions hold for a polynomial surrogate only**, not for the true loop."]
    lines += [f"- **Failed or fell short**: {f}" for f in failed[:7]]
    return lines[:10]


def write_report(run_dir: Path) -> Path:
    run_dir = Path(run_dir)
    rep = json.loads((run_dir / "report.json").read_text()) if (run_dir / "report.json").exists() else {}
    meta = json.loads((run_dir / "settings.json").read_text()) if (run_dir / "settings.json").exists() else {}
    L = ["# Pinpoint study report", "", "## Summary", "", *summary_lines(rep), ""]
    if meta:
        L += [f"Command: `{' '.join(meta.get('command', []))}`  ", f"Preset: **{meta.get('settings', {}).get('preset', '?')}**  ",
              "Software: " + ", ".join(f"{k} {v}" for k, v in meta.get("software", {}).items()), ""]
    L += ["Sampled fractions are estimates: each comes with its count, its sampling distribution and its sampling "
          "unit. A one-sided 95 % Clopper–Pearson lower bound, and Brunke et al.'s Level II when it reaches "
          "p_satisfy, are computed over independent draws only: over states for X_MC, over trajectories for "
          "states that lie on trajectories (expert test pairs, simulated landings), where the unit counts as "
          "satisfied when every one of its states has V̇ ≤ 0. The share of such states is given without a bound. "
          "None of these is a Level III (everywhere) guarantee.", ""]
    for lander, r in rep.items():
        if not isinstance(r, dict):
            continue
        certs = r.get("certificates", {})
        L += [f"## {lander}", "", "### Results (paper layout)", "",
              "| quantity | states with V̇ ≤ 0 | sampling unit | units satisfied | 95 % lower bound (units) | level "
              "| worst V̇ | paper (states) |", "|---|---|---|---|---|---|---|---|"]
        for key, label in ROWS:
            c = certs.get(key)
            paper = PAPER.get(lander, {}).get(key, '—')
            if c:
                states = c.get("states", c["total"])
                state_frac = c.get("state_fraction", c["fraction"])
                unit = c.get("sampling_unit", "state")
                L.append(f"| {label} | {_pct(state_frac)} ({c.get('states_satisfied', c['satisfied'])} / {states}) "
                         f"| {unit} | {c['satisfied']} / {c['total']} ({_pct(c['fraction'])}) "
                         f"| {_pct(c['lower_bound_95'])} | {c['level']} | {_f(c['worst_vdot'])} | {paper} |")
            else:
                L.append(f"| {label} | not run | | | | | | {paper} |")
        mc = r.get("monte_carlo")
        if mc:
            L.append(f"| Monte Carlo closed-loop landings | | landing | {mc['landed']} / {mc['landings']} land "
                     f"({_pct(mc['landed_fraction'])}) | {_pct(mc['landed_lower_95'])} | | | "
                     f"{PAPER.get(lander, {}).get('monte_carlo', '—')} |")
        L.append("")
        if "nnlf_mc_test" in certs and "adversarial" in certs["nnlf_mc_test"]:
            a = certs["nnlf_mc_test"]["adversarial"]
            L += [f"Adversarial search (projected gradient ascent on V̇ over ±4σ of X_MC, {a['steps']} steps): "
                  f"worst V̇ = {_f(a['worst_vdot'])}.", ""]
        for key in ("quadratic_mc_test",):
            if key in certs:
                c = certs[key]
                L += [f"For comparison, V = ½xᵀx on the same X_MC test under π_θ: {_pct(c['fraction'])} "
                      f"(lower bound {_pct(c['lower_bound_95'])}).", ""]
        L += ["Distributions:", ""]
        for key, _ in ROWS:
            if key in certs:
                L.append(f"- `{key}`: {certs[key]['distribution']}")
        L.append("")
        pol = r.get("policy")
        if pol:
            rows = [
                ("open-loop test MSE of the final policy [N²]", _f(pol['open_loop_test_mse'])),
                ("open-loop test MSE after behavioral cloning [N²]", _f(pol['open_loop_test_mse_pretrained'])),
            ]
            if pol.get("polish_steps"):
                rows.append(("open-loop test MSE after constrained training, before the polish [N²]",
                             _f(pol.get('open_loop_test_mse_constrained'))))
                rows.append(("policy polish (NNLF frozen): steps run, step kept (0: the co-trained policy)",
                             f"{pol['polish_steps']}, {pol.get('polish_best_step')}"))
            law = pol.get("terminal_law")
            if law:
                hw = law["box_half_widths"]
                rows.append((f"terminal LQR law imitated inside {law['box_multiple']:g} x the tolerances' box "
                             f"(half-widths {', '.join(f'{w:.3g}' for w in hw)}): closed-loop poles, decay of xᵀSx, "
                             "largest thrust share of the margin",
                             f"{law['fastest_pole']:.3g} to {law['slowest_pole']:.3g} 1/s, {law['decay_rate']:.3g} 1/s, "
                             f"{law['peak_thrust_share']:.2f}"))
                rows.append(("the final policy's largest error to the law on B_T, sampled (10⁴ uniform states) [N]",
                             _f(law.get("largest_error"))))
            if pol.get("open_loop_test_mse_refined") is not None:
                rows.append((f"open-loop test MSE after the refinement ({pol.get('refinement_steps')} "
                             "closed-loop rollout steps) [N²]", _f(pol['open_loop_test_mse_refined'])))
            if pol.get("constrained_rollout_weight"):
                rows.append(("weight of the rollout loss in the co-training", _f(pol['constrained_rollout_weight'], '{:g}')))
            L += _value_table("Policy", rows + [
                (f"\\|π(0) − u_eq\\| [N] (hover pin {'on' if pol.get('pin_equilibrium') else 'off'})",
                 _f(pol['equilibrium_error'], '{:.3g}')),
                ("constrained training converged (paper's stopping rule)",
                 f"{pol.get('constrained_converged')} after {pol.get('constrained_episodes')} episodes"),
                ("constrained-training checkpoint", pol.get("constrained_checkpoint", "—")),
            ])
        loc = r.get("local_linearisation")
        if loc:
            L += _value_table("At the target (Lyapunov's indirect method)", [
                ("slowest closed-loop mode, max Re eig(A) [1/s]", _f(loc['slowest_mode'])),
                ("fastest closed-loop mode, min Re eig(A) [1/s] (a stiff loop near the target)",
                 _f(min(loc['closed_loop_eigenvalues_real'])) if loc.get('closed_loop_eigenvalues_real') else "—"),
                ("NNLF local growth rate γ (V̇ ≤ γV on the linearisation) [1/s]", _f(loc['nnlf_growth_rate'])),
                ("best γ any quadratic form could reach, 2 max Re eig(A) [1/s]", _f(loc['best_possible_growth_rate'])),
                ("NNLF decreasing on a neighbourhood of the target",
                 'yes (γ < 0)' if loc['nnlf_locally_decreasing']
                 else 'no (γ ≥ 0): V̇ > 0 along some directions arbitrarily close to the target'),
            ])
        if mc:
            L += _value_table("Monte Carlo", [
                ("landed", f"{mc['landed']} / {mc['landings']} (95 % interval {_pct(mc['landed_lower_95'])} – "
                           f"{_pct(mc.get('landed_upper_95'))})"),
                ("fuel gap to the expert, median / 95th percentile",
                 f"{_f(mc['fuel_gap_median_pct'], '{:.2f}')} % / {_f(mc['fuel_gap_p95_pct'], '{:.2f}')} %"),
                ("95 % interval on the median gap (order statistics)", _interval(mc.get('fuel_gap_median_ci95'))),
                ("landings with an expert solve from the same x0 / with a gap",
                 f"{mc.get('expert_fuel_landings', '—')} / {mc.get('fuel_gap_samples', '—')}"),
                ("their expert trajectories: from the dataset / solved by the Monte Carlo",
                 f"{mc['expert_fuel_from_reference']} from {mc['expert_fuel_reference']} / "
                 f"{mc['expert_fuel_solved']}" if mc.get('expert_fuel_from_reference')
                 else f"0 / {mc.get('expert_fuel_landings', '—')}"),
                ("median time to land [s]", _f(mc.get('time_to_land_median'))),
                ("landed thresholds", mc.get('thresholds')),
                ("simulation wall time [s]", _f(mc.get('simulation_seconds'))),
            ])
        sos = r.get("sos")
        if sos:
            cov = sos.get("coverage") or {}
            feasible = {True: "yes", False: "no (the solver proved the SDP infeasible)",
                        None: f"unknown: the solver failed ({sos.get('quadratic_expert_all_pairs_status')})"}
            sdp = (f"{_pct(sos.get('quadratic_sdp_fraction'))} / {_pct(sos['quadratic_expert_best_fraction'])}"
                   if sos.get("quadratic_sdp_solved", True) or sos.get("quadratic_sdp_P") is not None
                   else f"the SDP failed ({sos.get('quadratic_sdp_status')}); no quadratic reported")
            caveat = sos.get("roa_caveat") or "surrogate only, not a certificate of the true loop"
            rho = _f(sos['roa_rho']) + (f" ({sos['roa_reason']})" if sos.get("roa_reason") else "")
            if sos.get("roa_solver_failures"):
                rho += f"; {sos['roa_solver_failures']} bisection solves failed (counted as not certified)"
            L += _value_table(f"Quadratic SOS baseline ({caveat})", [
                (f"best quadratic xᵀPx (SDP, L1 relaxation, on {sos.get('quadratic_sdp_pairs', '?')} sampled test pairs): "
                 "share of those pairs / of all test pairs", sdp),
                ("some quadratic certifies every pair of the SDP's sample (feasibility SDP)",
                 feasible.get(sos.get('quadratic_expert_all_pairs_feasible'), "—")),
                (f"ROA sublevel ρ of xᵀPx for the polynomial surrogate of π ({sos.get('solver')}); {caveat}", rho),
                ("surrogate RMS fitting error of clip(π) [N]", _f(sos['roa_surrogate_error'])),
                ("true closed loop: samples inside the surrogate's ROA with V̇ > 0",
                 f"{sos.get('roa_check_positive_vdot_true_closed_loop')} / {sos.get('roa_check_samples')}"),
                ("share of X_MC: inside the surrogate's ROA / NNLF V̇ ≤ 0",
                 f"{_pct(cov.get('sos_share_xmc'))} / {_pct(cov.get('nnlf_share_xmc'))}"),
                ("share of the initial box: inside the surrogate's ROA / NNLF V̇ ≤ 0",
                 f"{_pct(cov.get('sos_share_box'))} / {_pct(cov.get('nnlf_share_box'))}"),
            ])
        ver = r.get("verification")
        if ver:
            L += verified_section(lander, ver)
        if r.get("reach"):
            L += reach_section(lander, r["reach"])
        ds = r.get("dataset")
        if ds:
            L += ["### Dataset", "", "| split | trajectories | pairs |", "|---|---|---|"]
            for k, v in ds.get("splits", {}).items():
                L.append(f"| {k} | {v['trajectories']} | {v['pairs']} |")
            for k, v in r.get("dataset_terminal", {}).get("splits", {}).items():
                if v["trajectories"]:
                    L.append(f"| {k}, terminal phase (positions x{meta.get('settings', {}).get('data', {}).get('terminal_position_scale', '?')}) "
                             f"| {v['trajectories']} | {v['pairs']} |")
            aug = meta.get("settings", {}).get("imitation", {}).get("symmetry_augmentation")
            if aug:
                L += ["", "Training and validation pairs are used with their symmetry images (point mass x8, rigid body x2); "
                          "the test split is used as solved."]
            unknown = ds.get("iterations_unknown")
            backend = {"exact": "IPOPT with exact Hessians", "drake/ipopt": "Drake's IpoptSolver, limited-memory Hessian",
                       "drake/snopt": "Drake's SnoptSolver"}.get(ds.get("backend"), ds.get("backend", "backend not recorded"))
            L += ["", f"Expert backend: {backend}. Median expert solve {_f(ds.get('median_solve_seconds'), '{:.3f}')} s, "
                      "median iterations "
                      f"{_f(ds.get('median_iterations'), '{:.0f}')}"
                      + (f" ({unknown} solves with an unreadable IPOPT log are not counted)" if unknown else "")
                      + f"; {ds.get('failures', 0)} trajectories without a validated expert solution.", ""]
        t = r.get("timings")
        if t:
            L += ["### Stage timings", "", "| stage | seconds |", "|---|---|"] + [f"| {k} | {v:.1f} |" for k, v in t.items()] + [""]
        L += ["### Figures", ""]
        for fname, cap in FIGURES:
            p = run_dir / lander / "figures" / fname
            if p.exists():
                L += [f"**{cap}**", "", f"![{cap}]({lander}/figures/{fname})", ""]
    if meta:
        L += ["## Settings", "", "```json", json.dumps(meta.get("settings", {}), indent=1), "```", ""]
    out = run_dir / "report.md"
    out.write_text("\n".join(L))
    return out


CANDIDATE_NAMES = {"nnlf": "NNLF", "quadratic_funnel": "xᵀPx shaped for the funnel (SDP on closed-loop samples)",
                   "quadratic_lyapunov": "xᵀPx, AᵀP + PA = −I at hover",
                   "quadratic_lqr": "xᵀSx, the terminal law's Riccati S",
                   "quadratic_sdp": "xᵀPx, the SDP's best on expert pairs", "quadratic_half": "½xᵀx",
                   "sos_quartic": "y(x)ᵀMy(x), y = [x; xᵢxⱼ], from an SOS program on a surrogate"}


def _widths(v) -> str:
    return "—" if not v else "(" + ", ".join(f"{w:.3g}" for w in v) + ")"


def verified_section(lander: str, ver: dict) -> list:
    """The report's "Verified" subsection: each candidate's proved set, in numbers and words."""
    L = ["### Verified (sound bounds on the true closed loop)", "",
         "Proved by branch and bound with float64 enclosures of V and V̇ = ∇V·f(x, clip(π(x))) over the policy "
         "network, the saturation and the lander's equations (`certification.verification`); a sample can only "
         "refute. `box_fraction` and `xmc_mass` are sampled shares of the initial-condition box and of X_MC "
         "inside the proved set: sizes, not certificates.", "",
         "| candidate | sound | level c | inner level ρ | δ [1/s·V] | decay rate λ [1/s] | reach time bound [s] | boxes "
         "| seconds / budget | box_fraction | xmc_mass | proved box around the target (half-widths) "
         "| tolerance box × k proved inside |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, rec in ver.items():
        L.append(f"| {CANDIDATE_NAMES.get(name, name)} | {'**yes**' if rec.get('sound') else 'no'} "
                 f"| {_f(rec.get('level'))} | {_f(rec.get('inner_level'))} | {_f(rec.get('delta'))} "
                 f"| {_f(rec.get('decay_rate'))} | {_f(rec.get('reach_time_bound'))} | {rec.get('boxes', '—')} "
                 f"| {_f(rec.get('seconds'), '{:.0f}')} / {_f(rec.get('budget_seconds'), '{:.0f}')} "
                 f"| {_pct(rec.get('box_fraction'))} | {_pct(rec.get('xmc_mass'))} "
                 f"| {_widths(rec.get('inner_box_half_widths'))} | {_f(rec.get('tolerance_box_multiple'), '{:.3g}')} |")
    L.append("")
    for name, rec in ver.items():
        label = CANDIDATE_NAMES.get(name, name)
        if rec.get("sound"):
            tol = rec.get("tolerances", {})
            lam = rec.get("decay_rate") or 0.0
            simple = (f"ln((λc + δ)/(λρ + δ))/λ = {rec['reach_time_simple']:.3g} s, V̇ ≤ −λV − δ being proved there "
                      f"with the decay rate λ = {lam:.3g} 1/s" if lam > 0
                      else f"(c − ρ)/δ = {rec['reach_time_simple']:.3g} s")
            L.append(f"- **{label}**: every trajectory that starts in {{V ≤ {rec['level']:.4g}}} ∩ D_c (D_c: the box "
                     f"±{_widths(rec.get('domain_upper'))}) stays in it and reaches {{V ≤ {rec['inner_level']:.3g}}} "
                     f"within {simple}; by the level-wise bound within "
                     f"{rec['reach_time_bound']:.3g} s. V > ρ is proved on the faces of the box inscribed in the "
                     f"landing tolerances (position < {tol.get('position')} m, velocity < {tol.get('velocity')} m/s"
                     + (f", tilt < {tol.get('tilt')} rad" if lander == "rigid-body" else "")
                     + "), so the part of {V ≤ ρ} around the target lies inside them.")
            L.append("  " + funnel_sentence(rec))
        else:
            why = rec.get("reason") or "not proved"
            cex = rec.get("counterexample")
            extra = (f" A state with V = {cex['V']:.3g} has V̇ = {cex['V_dot']:.3g}." if cex else "")
            L.append(f"- **{label}**: not proved: {why}.{extra}")
    L.append("")
    return L + jacobian_section(ver)


def inside_tolerances(rec: dict) -> bool:
    """Whether a sound record's whole proved set lies inside the landing tolerances: its
    level is below the proved lower bound of V on the faces of the tolerances' box."""
    floor = (rec.get("inner_search") or {}).get("lower")
    return bool(rec.get("sound") and not rec.get("contains_tolerance_box") and floor is not None
                and rec["level"] < floor)


def funnel_sentence(rec: dict) -> str:
    """One sentence on what a sound record says about landing."""
    k = rec.get("tolerance_box_multiple") or 0.0
    hw = _widths(rec.get("tolerance_box_half_widths"))
    if rec.get("contains_tolerance_box"):
        return (f"The proved set contains {k:.3g} × the tolerances' box ±{hw}: states that reach it stay in it, and "
                "with it the landing tolerances' box is a proved funnel.")
    if inside_tolerances(rec):
        return ("The whole proved set lies inside the landing tolerances (its level is below V's proved minimum on "
                "their box's faces): this proof says nothing about landing, only that a lander already landed stays "
                "near the target.")
    return f"The proved set does not contain the tolerances' box ±{hw} (no multiple of it was proved inside)."


def jacobian_phrase(name: str, j: dict) -> str:
    """'NAME by its Jacobian (c = ..., k x the tolerances' box inside, into them within T s)'."""
    bits = [f"c = {_f(j.get('level'), '{:.3g}')}",
            f"{_f(j.get('tolerance_box_multiple'), '{:.3g}')} × the tolerances' box inside"]
    if j.get("time_to_tolerances") is not None:
        bits.append(f"into them within {_f(j['time_to_tolerances'], '{:.3g}')} s")
    return f"{name} by its Jacobian ({', '.join(bits)})"


def jacobian_section(ver: dict) -> list:
    """The report's table of the quadratic candidates' Jacobian funnels (jacobian.py)."""
    recs = {n: v["jacobian"] for n, v in ver.items() if v.get("jacobian")}
    if not recs:
        return []
    L = ["#### Funnels proved from the closed loop's Jacobian", "",
         "A second proof for each quadratic V = xᵀPx (`certification/verification/jacobian.py`): over boxes that "
         "cover {V ≤ c}, bounds of every generalised Jacobian J of x ↦ f(x, clip(π(x))) prove "
         "PJ + JᵀP + 2αP negative definite, checked in exact rational arithmetic; by the mean-value theorem, "
         "V̇ ≤ −2αV + 2β√V in the whole set (β bounds the target's float64 residual). So {V ≤ c} is invariant and "
         "every trajectory from it enters the landing tolerances' box within the time bound given.", "",
         "| candidate | sound | level c | tolerance box × k inside | decay rate α [1/s] | time into the "
         "tolerances' box ≤ [s] | from the branch and bound's set ≤ [s] | boxes (passed) | seconds | why not |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for name, j in recs.items():
        L.append(f"| {CANDIDATE_NAMES.get(name, name)} | {'**yes**' if j.get('sound') else 'no'} "
                 f"| {_f(j.get('level'))} | {_f(j.get('tolerance_box_multiple'), '{:.3g}')} "
                 f"| {_f(j.get('decay_rate'), '{:.3g}')} | {_f(j.get('time_to_tolerances'), '{:.3g}')} "
                 f"| {_f(ver[name].get('landing_time_bound'), '{:.3g}')} "
                 f"| {j.get('boxes', 0)} ({j.get('passed', 0)}) | {_f(j.get('seconds'), '{:.0f}')} "
                 f"| {j.get('reason') or ''} |")
    return L + ["", "The last time column: from the branch and bound's proved set {V ≤ c} ∩ D_c (table above), its "
                "level-wise bound on V̇ down to the Jacobian funnel's level, then the funnel's own bound, where both "
                "proofs hold for the same P.", ""]


def reach_sentence(lander: str, reach: dict) -> str:
    """The report's one sentence per lander on the reach certificate."""
    if not reach:
        return f"{lander}: no reach certificate was run."
    if not reach.get("sound") or not reach.get("proved_boxes"):
        return (f"{lander}: no share of the initial-condition box is proved to land (reach level "
                f"w = {_f(reach.get('level'), '{:.3g}')}, {reach.get('proved_boxes', 0)} sub-boxes proved; sampled, "
                f"{_pct(reach.get('sampled_fraction'))} of {reach.get('sampled_states', '?'):,} uniform draws of the box "
                "lie in {W ≤ w}).")
    return (f"{lander}: {_pct(reach['proved_volume_fraction'])} of the initial-condition box (by volume, "
            f"{reach['proved_boxes']} proved sub-boxes) is proved to reach the landing tolerances' box within "
            f"{reach['time_bound']:.3g} s (sampled: {_pct(reach.get('sampled_fraction'))} of "
            f"{reach.get('sampled_states', 0):,} uniform draws lie in {{W ≤ {reach['level']:.3g}}}).")


def reach_section(lander: str, reach: dict) -> list:
    """The report's "Reach certificate" subsection."""
    target = reach.get("target") or {"name": "the landing tolerances' box"}
    funnel = "P" in target
    rows = [("sound (some level w > 0 proved)", "**yes**" if reach.get("sound") else "no"),
            ("target W brings the states into", target["name"]
             + (f" {{xᵀPx ≤ {target['level']:.4g}}}, into G within {target['funnel_time']:.3g} s" if funnel else "")),
            ("level w of W proved [W units: time to go / time scale]", _f(reach.get("level"))),
            ("ε, the proved decrease of W outside the target [W/s]", _f(reach.get("epsilon"))),
            ("knee k: below it the decrease proved is ε W / k; W's proved floor m outside the target [W]",
             f"{_f(reach.get('knee'))}; {_f(reach.get('floor'))}"),
            ("proved sub-boxes of the initial-condition box", reach.get("proved_boxes")),
            ("their share of the box's volume (sound)", _pct(reach.get("proved_volume_fraction"))),
            ("share of uniform draws of the box in {W ≤ w} (sampled)",
             f"{_pct(reach.get('sampled_fraction'))} of {reach.get('sampled_states', 0):,}"),
            ("share of uniform draws of the shell around the target (4 × its box, outside it) in {W ≤ w} "
             "(sampled; 0: the level proves nothing beyond the target)",
             f"{_pct(reach.get('shell_fraction'))} of {reach.get('shell_states', 0):,}"),
            ("time into the target from the proved sub-boxes [s]", _f(reach.get("time_to_target"))),
            ("landing-time bound into G from the proved sub-boxes [s]", _f(reach.get("time_bound"))),
            ("seconds", _f(reach.get("seconds"), "{:.0f}")),
            ("proved sub-boxes file", reach.get("boxes_file") or "—")]
    for rd in reach.get("rounds", []):
        rows.append((f"round {rd['round']}: level, boxes bounded, boxes left open",
                     f"{_f(rd['level'])}, {rd['boxes']}, {rd['open']}"))
    then = (" and then, inside the funnel (invariant), G within the funnel's own bound" if funnel else "")
    bound = ("(max W − k)⁺/ε + (k/ε) ln(min(max W, k)/m)" if (reach.get("knee") or 0) > 0 else "max W / ε")
    rate = "−ε min(1, W/k) and W ≥ m" if (reach.get("knee") or 0) > 0 else "−ε"
    return [*_value_table("Reach certificate (sound bounds on the true closed loop)", rows)[:-1],
            "", f"W is a learned time to go; proved: Ẇ ≤ {rate} on {{W ≤ w}} ∩ D outside the target, W > w on D's "
            "boundary boxes, and W ≤ w on each proved sub-box, so every trajectory from those sub-boxes enters the "
            f"target within {bound} seconds{then}. G is the landing tolerances' inscribed box.", "",
            reach_sentence(lander, reach), ""]
