"""The ``pinpoint`` command line: it only parses arguments and wires stages together."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def _parse_x0(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError as err:
        raise ValueError(f"--x0 must be comma-separated numbers, got {text!r}") from err
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"--x0 must be finite numbers (no NaN/inf), got {text!r}")
    return values


def cmd_expert(args) -> int:
    import numpy as np

    from controllers.expert import ExpertSettings, FuelOptimalExpert
    from landers.spec import get_spec

    spec = get_spec(args.lander)
    x0 = _parse_x0(args.x0)
    if len(x0) != spec.num_states:
        raise ValueError(f"--x0 needs {spec.num_states} values for {spec.name} ({', '.join(spec.state_names)}), got {len(x0)}")
    settings = ExpertSettings(nodes=args.nodes, smoothing=args.smoothing)
    sol = FuelOptimalExpert(spec.name, settings).solve(np.array(x0))
    if args.json:
        print(json.dumps(sol.to_json()))
    else:
        print(
            f"{spec.name}: success={sol.success} ({sol.reason}) cost={sol.cost:.4f} "
            f"t_final={sol.t_final:.4f} s iterations={sol.iterations} "
            f"solve={sol.solve_seconds:.3f} s max_defect={sol.max_defect:.2e}"
        )
    return 0 if sol.success else 1


def cmd_generate(args) -> int:
    from controllers.campaign import CampaignSettings, LocalProcessExecutor, SerialExecutor, run_campaign
    from controllers.expert import ExpertSettings

    settings = CampaignSettings(
        lander=args.lander, trajectories=args.trajectories, seed=args.seed,
        expert=ExpertSettings(nodes=args.nodes, smoothing=args.smoothing),
    )
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    executor = LocalProcessExecutor(args.workers) if args.workers > 1 else SerialExecutor()
    info = run_campaign(Path(args.out), settings, executor=executor, progress=not args.quiet)
    _print_info(info, as_json=False)
    return 0


def _print_info(info: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(info))
        return
    print(f"dataset: {info['lander']}, {info['completed']}/{info['requested']} trajectories solved, "
          f"{len(info['failures'])} failed, {info['missing']} missing")
    for name, s in info["splits"].items():
        print(f"  {name:<10} {s['trajectories']:>7} trajectories {s['pairs']:>9} pairs")
    if info["median_solve_seconds"] is not None:
        print(f"  median solve {info['median_solve_seconds']:.3f} s, median IPOPT iterations {info['median_iterations']:.0f}")
    for f in info["failures"][:10]:
        print(f"  failed #{f['trajectory_id']}: {f['reason']}")


def cmd_dataset_info(args) -> int:
    from controllers.campaign import dataset_info

    _print_info(dataset_info(Path(args.dir)), as_json=args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pinpoint", description="Certified neural feedback control for pinpoint landers.")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("expert", help="solve one fuel-optimal landing")
    e.add_argument("--lander", required=True, help="point-mass or rigid-body")
    e.add_argument("--x0", required=True, help='initial state "a,b,c,d,e,f"')
    e.add_argument("--nodes", type=int, default=100)
    e.add_argument("--smoothing", type=float, default=0.1, help="eps in sqrt(u.u + eps) [N^2]")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_expert)

    g = sub.add_parser("generate", help="run a resumable expert campaign")
    g.add_argument("--lander", required=True)
    g.add_argument("--trajectories", type=int, required=True)
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--out", required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--nodes", type=int, default=100)
    g.add_argument("--smoothing", type=float, default=0.1)
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(func=cmd_generate)

    d = sub.add_parser("dataset", help="inspect a dataset folder")
    dsub = d.add_subparsers(dest="dataset_command", required=True)
    di = dsub.add_parser("info")
    di.add_argument("dir")
    di.add_argument("--json", action="store_true")
    di.set_defaults(func=cmd_dataset_info)

    _add_later_stages(sub)
    return p


def _add_later_stages(sub) -> None:
    try:
        from certification import stages
    except ImportError:  # stages not built yet
        return
    stages.add_subcommands(sub)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("pinpoint: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError, PermissionError) as err:
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"pinpoint: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
