"""The same command twice gives the same results: a tiny pipeline run twice in fresh
processes at 2 threads writes byte-identical model files and equal report figures, the
verified levels included (the verifier's budget counts boxes, tests/tiny.yaml)."""

import json
import os
import subprocess
import sys

TIMING_KEYS = {"seconds", "wall_seconds", "timings", "simulation_seconds", "seconds_expected", "seconds_reserved",
               "boxes_per_second", "median_solve_seconds", "solve_seconds", "background", "elapsed"}


def _figures(x, root: str):
    """report.json without its timings, and with the run folder's path written RUN."""
    if isinstance(x, dict):
        return {k: _figures(v, root) for k, v in x.items() if k not in TIMING_KEYS and "seconds" not in k}
    if isinstance(x, list):
        return [_figures(v, root) for v in x]
    if isinstance(x, str):
        return x.replace(root, "RUN")
    return x


def _run(root, out):
    env = dict(os.environ, PYTHONPATH=str(root), MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-m", "pinpoint", "--threads", "2", "run", "--lander", "point-mass", "--out", str(out),
                        "--config", str(root / "tests" / "tiny.yaml")], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]


def test_a_run_repeats_bit_for_bit(tmp_path, root):
    a, b = tmp_path / "a", tmp_path / "b"
    _run(root, a)
    _run(root, b)
    models = sorted(p.relative_to(a) for p in a.rglob("*.pt"))
    assert len(models) >= 6
    differ = [str(m) for m in models if (a / m).read_bytes() != (b / m).read_bytes()]
    assert differ == []
    ra, rb = (_figures(json.loads((p / "report.json").read_text()), str(p)) for p in (a, b))
    assert _differences(ra["point-mass"]["verification"], rb["point-mass"]["verification"]) == []
    assert _differences(ra, rb) == []


def _differences(x, y, path="") -> list:
    """The leaf paths where two JSON values differ, with both values."""
    if isinstance(x, dict) and isinstance(y, dict):
        out = [f"{path}.{k}: only in one" for k in set(x) ^ set(y)]
        for k in sorted(set(x) & set(y)):
            out += _differences(x[k], y[k], f"{path}.{k}")
        return out
    if isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        return [d for i, (a, b) in enumerate(zip(x, y)) for d in _differences(a, b, f"{path}[{i}]")]
    return [] if x == y else [f"{path}: {x!r} != {y!r}"[:300]]


def test_the_cli_fixes_the_thread_environment_before_torch_loads(root):
    """A user's OMP_NUM_THREADS=1 and OMP_DYNAMIC=TRUE would change how torch splits its
    reductions, so the CLI overrides them before torch loads, in a fresh process."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_DYNAMIC="TRUE", MKL_NUM_THREADS="7")
    code = ("import pinpoint.cli, os, torch, json; from pinpoint.threads import RECORD, available_cores; "
            "print(json.dumps([torch.get_num_threads(), available_cores(), os.environ['OMP_DYNAMIC'], RECORD]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, check=True)
    threads, cores, dynamic, record = json.loads(out.stdout.strip().splitlines()[-1])
    assert threads == cores == record["threads"]
    assert dynamic == "FALSE"
    assert record["late"] == []
    assert record["overridden"]["OMP_NUM_THREADS"] == "1" and record["overridden"]["MKL_NUM_THREADS"] == "7"


def test_threads_are_chosen_on_the_command_line_not_in_the_shell(root):
    """`pinpoint --threads 1` fixes one thread before torch loads, whatever the shell says,
    and a bad count is refused with exit 2."""
    env = dict(os.environ, OMP_NUM_THREADS="2", PYTHONPATH=str(root))
    code = ("import sys; sys.argv = ['pinpoint', '--threads', '1', 'run', '--help']; import pinpoint.cli, os, torch, "
            "json; from pinpoint.threads import RECORD; "
            "print(json.dumps([torch.get_num_threads(), os.environ['OMP_NUM_THREADS'], RECORD['threads']]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [1, "1", 1]
    bad = subprocess.run([sys.executable, "-m", "pinpoint", "--threads", "0", "dataset", "info", "nowhere"], cwd=root,
                         env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "--threads must be >= 1" in bad.stderr


def test_a_seed_shift_moves_every_training_and_evaluation_seed(tmp_path):
    """benchmarks/seeds.py's config, loaded as a user's config, shifts each stage's seed
    and the rigid body's own seeds by k, and leaves the verifier's alone."""
    import dataclasses

    import yaml

    from benchmarks.seeds import EVALUATION, TRAINING, seed_config
    from pinpoint.settings import load_settings, preset

    base = preset("quick")
    cfg = tmp_path / "seed2.yaml"
    cfg.write_text(yaml.safe_dump(seed_config(2)))
    shifted = load_settings("quick", str(cfg))
    seeded = {f.name for f in dataclasses.fields(base) if hasattr(getattr(base, f.name), "seed")}
    assert set(TRAINING + EVALUATION) == seeded - {"verification", "reach"}
    for lander in ("point-mass", "rigid-body"):
        a, b = base.for_lander(lander), shifted.for_lander(lander)
        for name in TRAINING + EVALUATION:
            assert getattr(b, name).seed == getattr(a, name).seed + 2, (lander, name)
        assert b.verification.seed == a.verification.seed and b.reach.seed == a.reach.seed
        assert dataclasses.replace(b.local_decay, seed=a.local_decay.seed) == a.local_decay
    # Laid over a variant's config (--config), the shift keeps the variant's settings.
    variant = tmp_path / "law.yaml"
    variant.write_text(yaml.safe_dump(seed_config(1, {"terminal_law": {"box_multiple": 4.0},
                                                      "by_lander": {"rigid-body": {"nnlf": {"policy_steps": 7}}}})))
    law = load_settings("quick", str(variant))
    assert law.terminal_law.box_multiple == 4.0 and law.imitation.seed == base.imitation.seed + 1
    rb = law.for_lander("rigid-body")
    assert rb.nnlf.policy_steps == 7 and rb.nnlf.seed == base.for_lander("rigid-body").nnlf.seed + 1


def test_background_and_pool_processes_run_one_thread_under_the_cli_environment(root, tmp_path):
    """The CLI sets OMP, MKL and OpenBLAS counts alike; torch takes MKL_NUM_THREADS over
    OMP_NUM_THREADS, so a background task (NNLF step 1 beside the refinement) and a pool
    worker must get all three at 1, and a spawned child that imports the command's main
    module again (as `pinpoint`'s own script is) must keep them, or it trains on two
    threads."""
    script = tmp_path / "main.py"
    script.write_text(
        "import pinpoint.cli, torch\n"
        "from controllers.parallel import BackgroundTask, single_thread_process_pool\n"
        "if __name__ == '__main__':\n"
        "    background = BackgroundTask(torch.get_num_threads, niceness=0).wait()\n"
        "    with single_thread_process_pool(2) as pool:\n"
        "        workers = sorted({pool.submit(torch.get_num_threads).result() for _ in range(4)})\n"
        "    print(torch.get_num_threads(), background, workers)\n")
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run([sys.executable, str(script), "--threads", "2"], cwd=root, env=env, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "2 1 [1]"
