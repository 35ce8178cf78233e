"""Benchmark result files: every benchmark prints its table and writes it, with the
machine, commit and date it was measured on, to ``benchmarks/results/<name>.json``.

The docs' measured tables are generated from these files (``python -m pinpoint.docs``),
never typed by hand, so a table always names the run that produced it.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pinpoint.provenance import checkout_commit  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.system()}


_COMMIT_AT_START = checkout_commit()


def commit() -> str:
    """The checkout's commit when the benchmark started (this module's import), with
    "+changes" when its tracked files differed from it then: what the benchmark ran. Read
    later, a result file the benchmark itself had just written would count as a change."""
    return _COMMIT_AT_START


def named_runs(items: list, lander: str) -> list:
    """[(NAME, RUN folder)] from NAME=RUN arguments, each RUN holding RUN/<lander>/policy.pt;
    a bad one raises InputError naming it (the scripts print it in one line, exit 2)."""
    from landers.errors import InputError

    runs = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not (Path(path) / lander / "policy.pt").exists():
            raise InputError(f"argument {item!r}: give NAME=RUN with RUN/{lander}/policy.pt")
        runs.append((name, Path(path)))
    return runs


class RunForVerification:
    """What a verifier benchmark needs of one run folder and lander: the policy, the NNLF
    (None when the run has none), the lander's settings (settings.json with the preset's
    per-lander values), the landing tolerances and the terminal law (None without one)."""

    def __init__(self, run: Path, lander: str):
        from certification.lyapunov import NeuralLyapunov
        from controllers.policy import PolicyNetwork
        from controllers.terminal_law import terminal_law
        from pinpoint.settings import settings_from_record

        d = Path(run) / lander
        self.policy = PolicyNetwork.load(d / "policy.pt")
        self.nnlf = NeuralLyapunov.load(d / "nnlf.pt") if (d / "nnlf.pt").exists() else None
        self.settings = settings_from_record(json.loads((Path(run) / "settings.json").read_text())).for_lander(lander)
        self.tolerances = self.settings.monte_carlo.tolerances()
        law = self.settings.terminal_law
        self.law = terminal_law(self.policy.spec, self.tolerances, law) if law is not None else None

    def verify(self, candidate: str, verification) -> tuple[dict, float]:
        """(the candidate's verification record, wall seconds) under the settings
        ``verification``, over the lander's whole domain, from no checkpoint."""
        import tempfile
        import time

        from certification.verification import verify_lander

        spec = self.policy.spec
        wall = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            rec = verify_lander(self.policy, self.nnlf, verification, self.tolerances, spec.domain_lower,
                                spec.domain_upper, None, checkpoint_dir=Path(tmp), progress=False,
                                terminal_S=None if self.law is None else self.law.S, log=lambda m: None)[candidate]
        return rec, time.perf_counter() - wall


def run_cli(main) -> None:
    """Run a benchmark's ``main()`` as its script: its return code is the exit status, and
    bad arguments (an InputError) print one line and exit 2."""
    from landers.errors import InputError

    try:
        sys.exit(main())
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def print_table(columns: list, rows: list) -> None:
    """The table as aligned text."""
    cells = [[str(c) for c in columns]] + [[_cell(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    for k, r in enumerate(cells):
        print("  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths))))
        if k == 0:
            print("  ".join("-" * w for w in widths))


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def save(name: str, title: str, columns: list, rows: list, notes: list | None = None, extra: dict | None = None,
         out: Path | None = None) -> Path:
    """Prints the table and writes it to benchmarks/results/<name>.json (or ``out``)."""
    print_table(columns, rows)
    for n in notes or []:
        print(f"  {n}")
    record = {"benchmark": name, "title": title, "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
              "machine": machine(), "commit": commit(),
              "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
              "columns": list(columns), "rows": [list(r) for r in rows], "notes": list(notes or []),
              **(extra or {})}
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(tmp, path)
    print(f"written: {path}")
    return path
