"""`viscera train`: training snapshots of the liver for the Karhunen-Loeve reduction.

Designs the load cases (forces on free surface nodes), solves each with the full nonlinear model in
load increments as Dask tasks, and keeps every converged increment in a Zarr snapshot store.
Rerunning the same command resumes: finished cases are kept, half-written ones are redone.
See docs/training.md.
"""

from __future__ import annotations

import argparse
import sys

from viscera.rom.patched import DEFAULT_M_NODES, DEFAULT_SPACING_M


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `train` subcommand."""
    p = sub.add_parser(
        "train",
        help="compute training snapshots (full nonlinear solves of many load cases) into a Zarr store",
        description="Solve a space-filling design of nodal forces on the liver phantom (both ends fixed) with "
        "the full nonlinear elastic model and store every converged load increment as a snapshot. "
        "Rerun the same command to resume an interrupted run.",
    )
    g = p.add_argument_group("problem")
    g.add_argument("--level", type=int, default=0, metavar="N",
                   help="[integer] liver phantom refinement level (0: 3711 nodes, the paper's size; -1: 930 "
                        "nodes, quick; 1, 2 finer) (default: %(default)s)")
    g.add_argument("--material", default="liver", metavar="NAME|PATH",
                   help="[-] material preset name or material file (.toml, SI units inside) (default: %(default)s)")
    g.add_argument("--end-fraction", type=float, default=0.1, metavar="F",
                   help="[fraction of length] share of the organ's length fixed at each end of its long axis "
                        "(default: %(default)s)")
    g = p.add_argument_group("design")
    g.add_argument("--design", choices=("loads", "probe"), default="loads",
                   help="[-] 'loads': nodal forces in a cone about the inward normal (the paper's design); 'probe': "
                        "a 6 mm sphere pushed normal to the surface, depth- or force-controlled and sometimes held, "
                        "at farthest-point positions over the whole free surface away from the fixed ends, solved "
                        "with the full viscoelastic model (default: %(default)s)")
    g.add_argument("--cases", type=int, default=None, metavar="N",
                   help="[count] number of load cases (loads: default 64, a power of two balances the Sobol design "
                        "best; probe: training positions, default 96 at level 0 and 48 at level -1, sized for "
                        "the 15 min build)")
    g.add_argument("--select-cases", type=int, default=8, metavar="N",
                   help="[count] probe design only: selection positions after the training ones (default: %(default)s)")
    g.add_argument("--max-depth", type=float, default=12.0, metavar="MM",
                   help="[mm] probe design only: deepest push (depth targets in [max/2, max]) (default: %(default)s)")
    g.add_argument("--max-force", type=float, default=1.2, metavar="N",
                   help="[N] probe design only: largest push force (targets in [max/2, max]) (default: %(default)s)")
    g.add_argument("--hold", type=float, default=20.0, metavar="S",
                   help="[s] probe design only: hold duration of the held cases (a quarter of them) "
                        "(default: %(default)s)")
    g.add_argument("--increments", type=int, default=5, metavar="N",
                   help="[count] equal load increments per case; cut-backs may add more (default: %(default)s)")
    g.add_argument("--magnitude-min", type=float, default=0.2, metavar="N",
                   help="[N] smallest force magnitude (default: %(default)s)")
    g.add_argument("--magnitude-max", type=float, default=1.0, metavar="N",
                   help="[N] largest force magnitude (default: %(default)s)")
    g.add_argument("--max-angle", type=float, default=45.0, metavar="DEG",
                   help="[degrees] half-angle of the cone of force directions about the inward normal "
                        "(default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, metavar="S",
                   help="[integer] seed of the scrambled Sobol design (default: %(default)s)")
    g = p.add_argument_group("store and execution")
    g.add_argument("--store", default="results/train.zarr", metavar="PATH",
                   help="[folder] snapshot store directory (Zarr) (default: %(default)s)")
    g.add_argument("--tangents", choices=("final", "none", "all"), default="final",
                   help="[-] tangent stiffness matrices (N/m) to keep: at the full load of each case, none, or at "
                        "every increment (default: %(default)s)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="[URL] address of a running Dask scheduler (e.g. tcp://host:8786) whose workers share the "
                        "store's file system; 'serial' runs in this process; default: a local cluster")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="[count] worker processes of the local cluster (default: all cores, at most one per case)")
    g.add_argument("--retry-failed", action="store_true",
                   help="[flag] also rerun the cases recorded as failed (e.g. after changing solver settings)")
    g.add_argument("--no-progress", action="store_true", help="[flag] no progress bar or progress lines")
    g = p.add_argument_group("reduction (probe design only)")
    g.add_argument("--reduce", action="store_true",
                   help="[flag] after training, reduce the training cases' snapshots with the reductor (POD + ECSW, "
                        "the hyper-reduced nonlinear viscoelastic model) and save the model to --out")
    g.add_argument("--out", default=None, metavar="FILE",
                   help="[file] the reduced model (.vrom) written by --reduce (default: results/liver-hyper.vrom, "
                        "with --patched results/liver-patched.vrom; a patched model keeps its part files next to it, "
                        "in FILE with .parts in place of .vrom)")
    g.add_argument("--modes", type=int, default=None, metavar="N",
                   help="[count] POD modes of the reduced model (default: 12; not with --patched, where each patch "
                        "has 4 x --patch-nodes modes)")
    g.add_argument("--tau", type=float, default=None, metavar="TAU",
                   help="[1] ECSW tolerance, relative residual in (0, 1), of the model or of each patch "
                        "(default: 0.01)")
    g.add_argument("--patched", action="store_true",
                   help="[flag] with --reduce: build the patched model (one node-patch basis and ECSW reduction per "
                        "patch centre over the whole free surface, the online model switching by the probe "
                        "position) instead of one global basis; resumable from its part files")
    g.add_argument("--patch-spacing-mm", type=float, default=None, metavar="MM",
                   help=f"[mm] with --patched: spacing of the patch centres on the free surface (default: "
                        f"{1e3 * DEFAULT_SPACING_M:g} mm, 165 patches at level -1)")
    g.add_argument("--patch-nodes", type=int, default=None, metavar="N",
                   help=f"[count] with --patched: nearest free surface nodes per patch basis, 4 modes each "
                        f"(default: {DEFAULT_M_NODES})")
    g.add_argument("--patch-push-n", type=float, default=None, metavar="N",
                   help="[N] with --patched: add to every patch node's columns the full model's states of a "
                        "force-controlled push of this force (its 0.4 and 1.0 ramp records; one full solve per "
                        "node on Dask, resumable; 1.2 is the measured choice, with --tau 0.001; default: none)")
    g.add_argument("--ship", action="store_true",
                   help="[flag] with --reduce: also copy the model into the package as the shipped real-time "
                        "liver of --level (with --patched: the shipped patched model, written as a version 5 file "
                        "whose columns are recomputed at load) and record its sha256, size and settings in the "
                        "manifest (maintainers)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera train`; returns 0 when every case is complete or recorded as failed."""
    from viscera.cli import CliError

    if args.design == "probe":
        return _run_probe(args)
    if args.reduce or args.ship or _patched_options_given(args):
        raise CliError("--reduce, --ship and the --patched options need --design probe (the whole-surface "
                       "training of the hyper-reduced and patched models)", hint="add --design probe, or build the paper-way model with `viscera demo "
                       "--paper-model`")
    if args.cases is None:
        args.cases = 64
    if args.cases < 1:
        raise CliError(f"--cases {args.cases}: need at least one case")
    if args.increments < 1:
        raise CliError(f"--increments {args.increments}: need at least one increment")
    if not 0 < args.magnitude_min <= args.magnitude_max:
        raise CliError(f"force range {args.magnitude_min}..{args.magnitude_max} N is empty or not positive",
                       hint="use 0 < --magnitude-min <= --magnitude-max (newtons)")
    if not 0 <= args.max_angle <= 90:
        raise CliError(f"--max-angle {args.max_angle}: the cone half-angle must lie in [0, 90] degrees")
    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers sizes the local cluster and cannot be combined with --scheduler",
                       hint="size an existing cluster when starting its workers")
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers {args.workers}: need at least one worker")

    from viscera.rom.design import design_cases
    from viscera.rom.problem import OrganProblem
    from viscera.rom.store import SnapshotStore, StoreMismatchError
    from viscera.rom.train import train

    problem = OrganProblem.default_liver(args.level, args.end_fraction, args.material)
    cases = design_cases(problem, args.cases, magnitude_n=(args.magnitude_min, args.magnitude_max),
                         max_angle_deg=args.max_angle, seed=args.seed)
    meta = {"level": args.level, "end_fraction": args.end_fraction, "seed": args.seed,
            "magnitude_min_n": args.magnitude_min, "magnitude_max_n": args.magnitude_max,
            "max_angle_deg": args.max_angle, "material": args.material}
    try:
        store = SnapshotStore.open_or_create(args.store, problem, cases, n_increments=args.increments,
                                             tangents=args.tangents, meta=meta)
    except StoreMismatchError as e:
        raise CliError(str(e), hint=f"pass a new --store path, or the options the store {args.store} was made with "
                                    f"(`viscera info {args.store}` shows them)") from None
    n_done, n_failed = len(store.completed()), len(store.failed())
    print(f"viscera train: {problem!r}; {len(cases)} cases x {args.increments} increments -> {store.path} "
          f"({n_done} complete, {n_failed} failed, {len(cases) - n_done - n_failed} to do)", file=sys.stderr)
    summary = train(store, scheduler=args.scheduler, n_workers=args.workers, progress=not args.no_progress,
                    retry_failed=args.retry_failed)
    recorded = store.failed()
    crashed = {i: r for i, r in summary.failed.items() if i not in recorded}
    n_done = len(store.completed())
    print(f"viscera train: {summary.done} cases solved, {len(summary.failed)} failed in {summary.seconds:.1f} s "
          f"({summary.scheduler}, {summary.n_workers} workers); store: {n_done}/{len(cases)} complete, "
          f"{len(recorded)} failed (excluded from the snapshots)", file=sys.stderr)
    if crashed:
        raise CliError(f"{len(crashed)} cases stopped with an error (not a solver failure), e.g. case "
                       f"{next(iter(crashed))}: {next(iter(crashed.values()))}",
                       hint="rerun the same command to retry them; --debug shows tracebacks")
    return 0


def _run_probe(args: argparse.Namespace) -> int:
    """`viscera train --design probe`: the whole-surface probe design (viscera.rom.probe_design)."""
    import viscera as vc
    from viscera.cli import CliError
    from viscera.rom import probe_design as pd
    from viscera.rom.problem import OrganProblem
    from viscera.rom.store import StoreMismatchError
    from viscera.rom.train import train

    n_train = pd.DEFAULT_TRAIN_POSITIONS.get(args.level, 96) if args.cases is None else args.cases
    if args.ship and not args.reduce:
        raise CliError("--ship copies the model --reduce builds", hint="add --reduce")
    _check_patched_options(args)
    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers sizes the local cluster and cannot be combined with --scheduler",
                       hint="size an existing cluster when starting its workers")
    try:
        design = pd.ProbeDesign(n_train=n_train, n_select=args.select_cases, max_depth_m=args.max_depth * 1e-3,
                                max_force_n=args.max_force, hold_s=args.hold, seed=args.seed)
    except vc.ParameterError as e:
        raise CliError(str(e), hint="--cases >= 1, --select-cases >= 0, --max-depth (mm) and --max-force (N) "
                                    "positive, --hold (s) >= 0") from None
    print(f"viscera train: liver phantom level {args.level} ...", file=sys.stderr, flush=True)
    problem = OrganProblem.default_liver(args.level, args.end_fraction, args.material)
    meta = {"level": args.level, "end_fraction": args.end_fraction, "material": args.material}
    try:
        store = pd.probe_store(args.store, problem, design, meta=meta)
    except StoreMismatchError as e:
        raise CliError(str(e), hint=f"pass a new --store path, or the options the store {args.store} was made with "
                                    f"(`viscera info {args.store}` shows them)") from None
    cases = pd.store_cases(store)
    n_done, n_failed = len(store.completed()), len(store.failed())
    held = sum(c.hold_s > 0 for c in cases)
    print(f"viscera train: {problem!r}; probe design: {n_train} training + {args.select_cases} selection positions "
          f"({sum(c.control == 'depth' for c in cases)} depth-, {sum(c.control == 'force' for c in cases)} "
          f"force-controlled, {held} held {args.hold:g} s) -> {store.path} ({n_done} complete, {n_failed} failed, "
          f"{len(cases) - n_done - n_failed} to do)", file=sys.stderr)
    summary = train(store, scheduler=args.scheduler, n_workers=args.workers, progress=not args.no_progress,
                    retry_failed=args.retry_failed)
    n_done = len(store.completed())
    rate = 60.0 * summary.done / summary.seconds if summary.done else 0.0
    print(f"viscera train: {summary.done} probe cases solved ({rate:.1f} per minute), {len(summary.failed)} failed "
          f"in {summary.seconds:.1f} s ({summary.scheduler}, {summary.n_workers} workers); store: "
          f"{n_done}/{len(cases)} complete, {len(store.failed())} failed", file=sys.stderr)
    crashed = {i: r for i, r in summary.failed.items() if i not in store.failed()}
    if crashed:
        raise CliError(f"{len(crashed)} cases stopped with an error (not a solver failure), e.g. case "
                       f"{next(iter(crashed))}: {next(iter(crashed.values()))}",
                       hint="rerun the same command to retry them; --debug shows tracebacks")
    if args.reduce:
        _reduce_probe(args, problem, design)
    return 0


def _patched_options_given(args: argparse.Namespace) -> bool:
    return bool(args.patched or args.patch_spacing_mm is not None or args.patch_nodes is not None
                or args.patch_push_n is not None)


def _check_patched_options(args: argparse.Namespace) -> None:
    """The --patched options' combinations, refused with the fix before any training."""
    from viscera.cli import CliError

    if (args.patch_spacing_mm is not None or args.patch_nodes is not None or args.patch_push_n is not None) \
            and not args.patched:
        raise CliError("--patch-spacing-mm, --patch-nodes and --patch-push-n set the patched model",
                       hint="add --patched")
    if args.patched and not args.reduce:
        raise CliError("--patched chooses the model --reduce builds", hint="add --reduce")
    if args.patched and args.modes is not None:
        raise CliError("--modes is the global basis's size; a patched model has 4 x --patch-nodes modes per patch",
                       hint="drop --modes, or set --patch-nodes")
    if args.patched:  # the parameters' own checks, before the training
        import viscera as vc
        from viscera.rom.patch_training import ForcePushes
        from viscera.rom.patched import PatchParameters

        try:
            PatchParameters(spacing_m=1e-3 * (args.patch_spacing_mm if args.patch_spacing_mm is not None
                                              else 1e3 * DEFAULT_SPACING_M),
                            m_nodes=args.patch_nodes if args.patch_nodes is not None else DEFAULT_M_NODES,
                            push_columns=None if args.patch_push_n is None else ForcePushes(args.patch_push_n))
        except vc.ParameterError as e:
            raise CliError(str(e), hint="--patch-spacing-mm is a positive length in mm, --patch-nodes a count "
                                        ">= 1, --patch-push-n a positive force in N") from None


def _reduce_probe(args: argparse.Namespace, problem, design) -> None:
    """`--reduce` (and `--ship`): the hyper-reduced (or, with `--patched`, the patched) model of the
    trained store."""
    import viscera as vc
    from viscera.cli import CliError
    from viscera.rom import build

    out = args.out if args.out is not None else f"results/liver-{'patched' if args.patched else 'hyper'}.vrom"
    try:
        config = build.HyperConfig(level=args.level,
                                   n_modes=args.modes if args.modes is not None else build.DEFAULT_HYPER_MODES,
                                   tau=args.tau if args.tau is not None else build.DEFAULT_HYPER_TAU, design=design,
                                   scheduler=args.scheduler, n_workers=args.workers, patched=args.patched,
                                   patch_spacing_m=1e-3 * (args.patch_spacing_mm if args.patch_spacing_mm is not None
                                                           else 1e3 * DEFAULT_SPACING_M),
                                   patch_nodes=args.patch_nodes if args.patch_nodes is not None else DEFAULT_M_NODES,
                                   patch_push_force_n=args.patch_push_n if args.patched else None)
    except vc.ParameterError as e:
        raise CliError(str(e), hint="--modes >= 1, 0 < --tau < 1, --patch-spacing-mm (mm) > 0 and --patch-nodes "
                                    ">= 1") from None
    _, results = build.build_hyper_model(config, args.store, out, problem=problem, progress=not args.no_progress)
    print(f"viscera train: reduced model\n{build.format_hyper_results(results)}", file=sys.stderr)
    if args.ship:
        entry = build.write_shipped_model(out, args.level, results)
        print(f"viscera train: shipped as {build.SHIPPED_DIR / entry['file']} (sha256 {entry['sha256'][:16]}...)",
              file=sys.stderr)
