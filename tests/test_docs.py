"""The docs: the README stays a user's page, its measured tables equal their result
files, and every command-line argument says what it is."""

import argparse
import json
from pathlib import Path

from pinpoint import docs
from pinpoint.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def test_readme_is_short_and_names_both_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert "bash .ci/setup-env && .venv/bin/pinpoint run --lander point-mass --out runs/quick" in text
    assert "bash .ci/setup-env && .venv/bin/python -m pytest -q" in text
    for page in ("pipeline", "expert", "training", "verification", "monte_carlo", "configuration", "scaling",
                 "benchmarks", "extending", "api"):
        assert (ROOT / "docs" / f"{page}.md").exists() and f"docs/{page}.md" in text


def test_generated_tables_equal_their_result_files():
    assert docs.stale() == [], "run 'python -m pinpoint.docs'"


def test_a_changed_result_file_makes_its_table_stale(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    record = {"benchmark": "x", "title": "t", "columns": ["a", "b"], "rows": [[1, 2.5]], "machine": {}}
    (results / "x.json").write_text(json.dumps(record))
    page = tmp_path / "page.md"
    page.write_text(docs.render("<!-- generated: x -->\n<!-- /generated -->\n", results))
    assert "| 1 | 2.5 |" in page.read_text() and docs.stale([page], results) == []
    record["rows"] = [[1, 3.5]]
    (results / "x.json").write_text(json.dumps(record))
    assert docs.stale([page], results) == [page]


def test_every_argument_has_help():
    missing = []
    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                for a in sub._actions:
                    if not isinstance(a, argparse._HelpAction) and not a.help:
                        missing.append(f"{name} {a.dest}")
                    if isinstance(a, argparse._SubParsersAction):
                        for inner, p in a.choices.items():
                            missing += [f"{name} {inner} {b.dest}" for b in p._actions
                                        if not isinstance(b, argparse._HelpAction) and not b.help]
    assert missing == []
    assert "pinpoint run --lander point-mass" in build_parser()._subparsers._group_actions[0].choices["run"].format_help()


def test_readme_example_runs(tmp_path):
    """The README's Python example, on a policy file of its own (untrained)."""
    from controllers.policy import PolicyNetwork

    text = (ROOT / "README.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "policy.pt"
    PolicyNetwork("point-mass").save(path)
    exec(compile(code.replace("runs/quick/point-mass/policy.pt", str(path)), "README.md", "exec"), {})


def test_a_share_near_one_keeps_its_distance_from_one():
    """0.99897 misses a 0.999 target; its table cell must not read 0.999 (four significant
    digits did). Other numbers keep four significant digits."""
    assert docs._cell(0.99897) == "0.99897"
    assert docs._cell(0.9999292256) == "0.9999292"
    assert docs._cell(0.9997) == "0.9997"
    assert docs._cell(0.99) == "0.99"
    assert docs._cell(1.0) == "1"
    assert docs._cell(0.98765) == "0.9877"
    assert docs._cell(2.3364803766) == "2.336"
