"""The docs' measured tables, generated from benchmark result files.

Every measured number in README.md and docs/*.md sits between two markers,

    <!-- generated: NAME -->
    ...
    <!-- /generated -->

and is written by this module from ``benchmarks/results/NAME.json`` (written by the
benchmark scripts through ``benchmarks/record.py``, or by ``python -m pinpoint.docs
--record-run RUN`` from a named run's report.json). Nobody types those numbers:

    python -m pinpoint.docs            # rewrite the tables in place
    python -m pinpoint.docs --check    # exit 1 when a table differs from its file
    python -m pinpoint.docs --record-run runs/quick [--name run_quick]

A test runs ``--check``, so a doc and its result file cannot drift apart.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"(<!-- generated: ([A-Za-z0-9_\-]+) -->\n)(.*?)(<!-- /generated -->)", re.S)


def _cell(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if 0.99 <= v < 1.0:
            # A share near 1 keeps three significant digits of its distance from 1, so
            # that 0.99897 does not read as 0.999 beside a 0.999 target.
            return f"{v:.{math.floor(-math.log10(1.0 - v)) + 3}f}".rstrip("0")
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def table(record: dict) -> str:
    """The markdown of one result file: its table, then where and when it was measured."""
    cols = record["columns"]
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in record["rows"]]
    m = record.get("machine", {})
    lines += ["", f"*{record.get('title', record.get('benchmark'))}*: `{record.get('command', '?')}`, commit "
                  f"{record.get('commit', '?')}, {record.get('date', '?')}, {m.get('cpu', '?')} "
                  f"({m.get('cores', '?')} cores)."]
    lines += [f"{n}" for n in record.get("notes", [])]
    return "\n".join(lines) + "\n"


def _field_docs(cls) -> dict:
    """{field: its docstring} of a dataclass, read from its source (the string literal
    after each field)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for a, b in zip(body, body[1:]):
        if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
            out[a.target.id] = " ".join(b.value.value.split())
    return out


def settings_table() -> str:
    """Every setting of the quick preset: YAML section, field, default (quick / paper) and
    what it means, from the typed settings' own docstrings."""
    import dataclasses

    from pinpoint.settings import preset

    quick, paper = preset("quick"), preset("paper")
    lines = ["| setting | quick | paper | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(quick):
        section = getattr(quick, f.name)
        if not dataclasses.is_dataclass(section):
            continue
        lines += _rows(f.name, section, getattr(paper, f.name))
    lines += ["", "Per-lander overrides of the quick preset (`by_lander`): "
              + ", ".join(f"`{k}`: {v}" for k, v in quick.by_lander.items()) + "."]
    return "\n".join(lines) + "\n"


def _rows(prefix: str, section, paper_section) -> list:
    import dataclasses

    docs = {}
    for cls in type(section).__mro__:
        if dataclasses.is_dataclass(cls):
            docs = {**_field_docs(cls), **docs}
    rows = []
    for g in dataclasses.fields(section):
        q, p = getattr(section, g.name), getattr(paper_section, g.name)
        if dataclasses.is_dataclass(q):
            rows += _rows(f"{prefix}.{g.name}", q, p)
            continue
        rows.append(f"| `{prefix}.{g.name}` | {_cell(q)} | {_cell(p) if p != q else '='} "
                    f"| {docs.get(g.name, '').replace('|', '/')} |")
    return rows


GENERATED_FROM_CODE = {"settings": settings_table}


def render(text: str, results: Path = RESULTS) -> str:
    """``text`` with every generated block rewritten from its result file (or, for the
    names in GENERATED_FROM_CODE, from the code itself)."""
    def sub(m):
        if m.group(2) in GENERATED_FROM_CODE:
            return m.group(1) + GENERATED_FROM_CODE[m.group(2)]() + m.group(4)
        path = results / f"{m.group(2)}.json"
        if not path.exists():
            body = f"*No result file benchmarks/results/{m.group(2)}.json yet: run its benchmark.*\n"
        else:
            body = table(json.loads(path.read_text()))
        return m.group(1) + body + m.group(4)
    return BLOCK.sub(sub, text)


def stale(docs=None, results: Path = RESULTS) -> list:
    """The docs whose generated blocks differ from their result files."""
    return [p for p in (docs or DOCS) if p.exists() and render(p.read_text(), results) != p.read_text()]


def record_run(run: Path, name: str, commit: str | None = None) -> Path:
    """A named run's headline figures (from its report.json) as a result file, under the
    commit that made the run: ``commit``, else the one its settings.json records."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.record import save

    rep = json.loads((Path(run) / "report.json").read_text())
    made = json.loads((Path(run) / "settings.json").read_text()) if (Path(run) / "settings.json").exists() else {}
    commit = commit or made.get("commit") or "unknown (the run did not record it)"
    rows = []
    for lander, r in rep.items():
        if not isinstance(r, dict):
            continue
        certs, mc = r.get("certificates", {}), r.get("monte_carlo") or {}
        xmc, cl = certs.get("nnlf_mc_test", {}), certs.get("nnlf_closed_loop", {})
        ver, reach = r.get("verification", {}), r.get("reach") or {}
        nnlf = ver.get("nnlf", {})
        rows.append([lander, xmc.get("fraction"), cl.get("state_fraction", cl.get("fraction")),
                     mc.get("landed_fraction"), mc.get("fuel_gap_median_pct"), mc.get("fuel_gap_p95_pct"),
                     ", ".join(n for n, v in ver.items() if v.get("sound")) or "none",
                     nnlf.get("tolerance_box_multiple"),
                     max(max(v.get("tolerance_box_multiple") or 0.0,
                             (v.get("jacobian") or {}).get("tolerance_box_multiple") or 0.0)
                         for v in ver.values()) if ver else None,
                     reach.get("level"), reach.get("proved_volume_fraction"), reach.get("sampled_fraction"),
                     reach.get("time_bound"), sum((r.get("timings") or {}).values())])
    cols = ["lander", "X_MC P(V̇≤0)", "closed-loop states V̇≤0", "landed", "fuel gap median %", "fuel gap p95 %",
            "sound candidates", "NNLF tolerance box ×k", "best tolerance box ×k", "reach level w",
            "reach proved share (volume)", "reach sampled share", "reach time bound [s]",
            "stage seconds (summed; a background stage in full)"]
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    return save(name, f"run {Path(run).name} ({when})", cols, rows,
                notes=["Shares are fractions (1 = 100 %). Sampled figures are estimates; the sound candidates, the "
                       "tolerance-box multiples and the reach figures marked proved come from bounds."],
                extra={"commit": commit, "command": " ".join(made.get("command", [])) or "unknown"})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pinpoint.docs", description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when a generated table differs from its result file")
    ap.add_argument("--record-run", metavar="RUN", help="write RUN's report.json figures to a result file")
    ap.add_argument("--name", default="run_quick", help="the result file's name for --record-run (default: run_quick)")
    ap.add_argument("--commit", help="the commit that made RUN, for a run whose settings.json does not record it")
    args = ap.parse_args(argv)
    if args.record_run:
        record_run(Path(args.record_run), args.name, args.commit)
    if args.check:
        bad = stale()
        for p in bad:
            print(f"{p.relative_to(ROOT)}: a generated table differs from its result file; "
                  "run 'python -m pinpoint.docs'", file=sys.stderr)
        return 1 if bad else 0
    for p in DOCS:
        if p.exists():
            new = render(p.read_text())
            if new != p.read_text():
                p.write_text(new)
                print(f"rewritten: {p.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
