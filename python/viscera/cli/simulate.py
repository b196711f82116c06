"""`viscera simulate`: run a creep, relaxation or load-ramp experiment.

    viscera simulate paper-creep                         # the founding paper's creep test
    viscera simulate examples/experiments/box_creep.toml --force 0.05 --out results/bar
    viscera simulate results/bar/inputs.toml --out results/bar2     # rerun a finished run
    viscera simulate results/bar --resume                           # continue after Ctrl-C

The experiment file format is described in ``viscera.experiments.spec`` and docs/experiments.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = (
    "Run an experiment (creep, relaxation or load ramp) described in a TOML file, or a built-in one "
    "(paper-creep, paper-relaxation). Writes inputs.toml (rerunnable), history.csv/.json, summary.json, "
    "a PNG plot and the field as a VTU series (fields.pvd) into --out. Ctrl-C saves a checkpoint; "
    "--resume continues from it."
)


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `simulate` subcommand."""
    p = sub.add_parser("simulate", help="run a creep, relaxation or load-ramp experiment", description=DESCRIPTION)
    p.add_argument("experiment", nargs="?", metavar="EXPERIMENT",
                   help="[path or name] an experiment .toml, a results folder (reruns its inputs.toml) or a "
                        "built-in name (paper-creep, paper-relaxation)")
    p.add_argument("--list", action="store_true", help="[flag] list the built-in experiments and exit")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="[folder] where the outputs go (default: results/<experiment name>)")
    p.add_argument("--resume", action="store_true",
                   help="[flag] continue from DIR/checkpoint.npz (a longer --duration [s] extends a finished run)")
    p.add_argument("--overwrite", action="store_true", help="[flag] replace a previous run in DIR")
    p.add_argument("--dry-run", action="store_true",
                   help="[flag] validate and print the resolved experiment (TOML) without running it")
    g = p.add_argument_group("overrides (each replaces the experiment file's value)")
    g.add_argument("--force", type=float, metavar="N", help="[N] force: constant (creep) or final (ramp)")
    g.add_argument("--displacement", type=float, metavar="MM", help="[mm] prescribed displacement (relaxation)")
    g.add_argument("--ramp", type=float, metavar="S", help="[s] time to reach the final force (ramp)")
    g.add_argument("--duration", type=float, metavar="S", help="[s] simulated time")
    g.add_argument("--dt", type=float, metavar="S", help="[s] time step")
    g.add_argument("--level", type=int, metavar="N",
                   help="[integer, -1..2] liver phantom refinement level (0: 3711 nodes, the paper's size; -1: 930, coarse; 1, 2 finer)")
    g.add_argument("--element", choices=["tet4anp", "tet4"],
                   help="[-] element: tet4anp (locking-free) or tet4 (plain linear tetrahedron)")
    g.add_argument("--material", metavar="NAME|PATH",
                   help="[-] material preset (liver, liver-elastic) or material .toml file (SI units inside)")
    g.add_argument("--patch-radius", type=float, metavar="MM",
                   help="[mm] spread the load over the surface within this radius (0: the single node)")
    g.add_argument("--roi-radius", type=float, metavar="MM", help="[mm] radius of the recorded neighbourhood")
    g.add_argument("--fields-every", type=int, metavar="N", help="[steps] write a VTU frame every N steps (0: none)")
    g.add_argument("--checkpoint-every", type=int, metavar="N", help="[steps] save a checkpoint every N steps")
    g.add_argument("--name", help="[-] experiment name (the default output folder is results/<name>)")
    p.add_argument("--no-progress", action="store_true", help="[flag] no progress bar or progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera simulate`; returns the exit code (130 after Ctrl-C, with a checkpoint)."""
    from viscera.cli import CliError
    from viscera.experiments import BUILTINS, builtin, default_out, load_experiment, run_experiment
    from viscera.exceptions import VisceraError

    if args.list:
        for name in BUILTINS:
            spec = builtin(name)
            print(f"{name:18s} {spec.description}")
        return 0
    if not args.experiment:
        raise CliError("give an experiment: a .toml file, a results folder or a built-in name",
                       hint=f"built-in: {', '.join(BUILTINS)}; e.g. viscera simulate paper-creep")
    spec = load_experiment(args.experiment)
    spec = spec.with_overrides(
        force_N=args.force, displacement_mm=args.displacement, ramp_s=args.ramp, duration_s=args.duration,
        dt_s=args.dt, phantom_level=args.level, element=args.element, material=args.material,
        patch_radius_mm=args.patch_radius, roi_radius_mm=args.roi_radius, fields_every=args.fields_every,
        checkpoint_every=args.checkpoint_every, name=args.name,
    )
    if args.dry_run:
        sys.stdout.write(spec.to_toml())
        return 0
    if args.resume and args.overwrite:
        raise CliError("--resume and --overwrite exclude each other", hint="--resume continues, --overwrite restarts")
    out = args.out or default_out(spec)
    t_reached: list[float] = []
    try:
        run_experiment(spec, out, resume=args.resume, overwrite=args.overwrite, show_progress=not args.no_progress,
                       log=lambda line: print(line, flush=True), on_step=lambda k, t: t_reached.append(t))
    except KeyboardInterrupt:
        t = f" at t = {t_reached[-1]:g} s" if t_reached else ""
        print(f"viscera simulate: interrupted{t}; the outputs up to there are in {out}/", file=sys.stderr)
        print(f"  continue with: viscera simulate {out / 'inputs.toml'} --out {out} --resume", file=sys.stderr)
        return 130
    except VisceraError as e:
        if getattr(e, "hint", None) or not t_reached:
            raise
        # A step failed after some progress: say what was kept and how to go on.
        raise CliError(
            " ".join(str(e).split()),
            hint=f"the outputs up to t = {t_reached[-1]:g} s are in {out}/; try a smaller --dt [s] or load, "
                 f"then --resume or --overwrite",
        ) from e
    return 0
