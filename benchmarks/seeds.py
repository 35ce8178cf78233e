"""The quick preset at several seeds: the sampled targets and the fuel gaps of one run per
seed, and whether each target holds at every seed.

    python benchmarks/seeds.py [--lander point-mass] [--seeds 0 1 2] [--out runs/seeds]
                               [--reuse 0=runs/quick] [--config FILE --name seeds_NAME]

Seed k shifts every seed of the study by k: the expert campaigns' initial states and
splits (data), each training stage's draws (imitation, refinement, nnlf, constrained,
local_decay, polish, and a lander's own overrides of them), and the evaluation draws
(certificates, monte_carlo), so the runs share no sample. The verifier's and the reach
certificate's seeds stay: they draw its sampled cross-checks, not the proof. Seed 0 is the
preset itself. Each seed's run goes to OUT/seed<k> with its config beside it and resumes
like any run; --reuse takes an existing run folder of that seed instead (it must have been
made by the preset with no config, or with ``--config`` alone). ``--config`` (a YAML
--config of `pinpoint run`) is the base every seed's config is laid over, for a variant
of the preset (benchmarks/configs/terminal_law_4.yaml, say). Writes
benchmarks/results/seeds.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402
from landers.spec import canonical_lander_name  # noqa: E402
from pinpoint.settings import preset  # noqa: E402

TRAINING = ("data", "imitation", "refinement", "nnlf", "constrained", "local_decay", "polish")
EVALUATION = ("certificates", "monte_carlo")
# The targets every seed must meet (issue 36's sampled targets, issue 34's fuel targets).
TARGETS = {"point-mass": {"xmc": 0.999, "closed_loop": 0.9999, "landed": 0.99, "gap_median": 1.5, "gap_p95": 10.0},
           "rigid-body": {"xmc": 0.999, "closed_loop": 0.9999, "landed": 0.99, "gap_median": 2.0, "gap_p95": 20.0}}


def seed_config(k: int, base: dict | None = None) -> dict:
    """The config that shifts every training and evaluation seed of the quick preset by k,
    laid over ``base`` (a config's sections; its own seeds are replaced)."""
    s = preset("quick")
    cfg = {name: {"seed": int(getattr(s, name).seed) + k} for name in TRAINING + EVALUATION}
    by = {}
    for lander, sections in s.by_lander.items():
        own = {sec: {"seed": int(v["seed"]) + k} for sec, v in sections.items() if isinstance(v, dict) and "seed" in v}
        if own:
            by[lander] = own
    if by:
        cfg["by_lander"] = by
    out = {k2: (dict(v) if isinstance(v, dict) else v) for k2, v in (base or {}).items()}
    for sec, v in cfg.items():
        if sec == "by_lander":
            merged = {lander: dict(x) for lander, x in (out.get("by_lander") or {}).items()}
            for lander, secs in v.items():
                for name, val in secs.items():
                    merged.setdefault(lander, {}).setdefault(name, {}).update(val)
            out["by_lander"] = merged
        else:
            out.setdefault(sec, {}).update(v)
    return out


def run_seed(k: int, lander: str, out: Path, base: dict | None = None) -> Path:
    """OUT/seed<k>, made (or resumed) by `pinpoint run` under seed k's config."""
    folder = out / f"seed{k}"
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pinpoint", "run", "--lander", lander, "--out", str(folder)]
    if k or base:
        cfg = folder.parent / f"seed{k}.yaml"
        cfg.write_text(yaml.safe_dump(seed_config(k, base), sort_keys=True))
        cmd += ["--config", str(cfg)]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return folder


def row(k: int, run: Path, lander: str) -> list:
    r = json.loads((run / "report.json").read_text())[lander]
    certs, mc = r.get("certificates", {}), r.get("monte_carlo") or {}
    xmc, cl = certs.get("nnlf_mc_test", {}), certs.get("nnlf_closed_loop", {})
    nnlf = (r.get("verification") or {}).get("nnlf", {})
    bad = None if "states" not in cl else cl["states"] - cl["states_satisfied"]
    return [k, xmc.get("fraction"), cl.get("state_fraction"), bad, cl.get("states"), mc.get("landed_fraction"),
            mc.get("fuel_gap_median_pct"), mc.get("fuel_gap_p95_pct"), mc.get("fuel_gap_samples"),
            nnlf.get("level") if nnlf.get("sound") else None, nnlf.get("tolerance_box_multiple")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lander", default="point-mass", help="point-mass or rigid-body (default: point-mass)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seed shifts (default: 0 1 2)")
    ap.add_argument("--out", default="runs/seeds", help="folder of the seeds' run folders (default: runs/seeds)")
    ap.add_argument("--reuse", action="append", default=[], metavar="K=RUN",
                    help="take RUN as seed K's run instead of making one (repeatable)")
    ap.add_argument("--config", default=None, help="a YAML config every seed's config is laid over")
    ap.add_argument("--name", default="seeds", help="the result file's name in benchmarks/results/")
    a = ap.parse_args(argv)
    try:
        lander = canonical_lander_name(a.lander)
        reuse = {int(k): Path(v) for k, v in (x.split("=", 1) for x in a.reuse)}
    except ValueError:
        print(f"error: --reuse takes K=RUN with K an integer seed (got {a.reuse}); or --lander: {a.lander!r} "
              "is not point-mass or rigid-body", file=sys.stderr)
        return 2
    base = None
    if a.config is not None:
        try:
            base = yaml.safe_load(Path(a.config).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            print(f"error: --config {a.config}: {e}; give a readable YAML file", file=sys.stderr)
            return 2
    for k, run in reuse.items():
        if not (run / "report.json").exists():
            print(f"error: --reuse {k}={run}: no report.json there; give a finished run folder", file=sys.stderr)
            return 2
    runs = {k: reuse[k] if k in reuse else run_seed(k, lander, Path(a.out), base) for k in a.seeds}
    rows = [row(k, runs[k], lander) for k in a.seeds]
    made = [json.loads((run / "settings.json").read_text()).get("commit", "unknown") for run in runs.values()]
    t = TARGETS[lander]
    checks = [("xmc", 1, ">="), ("closed_loop", 2, ">="), ("landed", 5, ">="), ("gap_median", 6, "<="),
              ("gap_p95", 7, "<=")]
    held = ["every seed"] + [None] * 10
    for name, col, op in checks:
        vals = [r[col] for r in rows]
        ok = all(v is not None and (v >= t[name] if op == ">=" else v <= t[name]) for v in vals)
        held[col] = f"{'met' if ok else 'MISSED'} ({op} {t[name]:g})"
    rows.append(held)
    cols = ["seed", "X_MC P(V̇≤0)", "closed-loop states V̇≤0", "states V̇>0", "states", "landed",
            "fuel gap median %", "fuel gap p95 %", "fuel landings", "NNLF proved level", "NNLF tolerance box ×k"]
    variant = "quick preset" + (f" with {Path(a.config).name}" if a.config else "")
    save(a.name, f"{variant}, {lander}, seeds {' '.join(map(str, a.seeds))}", cols, rows,
                notes=["Shares are fractions (1 = 100 %), sampled estimates: X_MC over the preset's test draws, "
                       "closed-loop states logged along the Monte Carlo's landings (their unit: the landing), "
                       "fuel gaps over the landings with an expert reference. The proved level is a bound.",
                       "The runs' commits (their settings.json), seed by seed: " + ", ".join(made) + "."],
         extra={"commit": ", ".join(sorted(set(made)))})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
