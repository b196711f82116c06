"""`viscera demo`: push the default real-time liver in your browser.

The default model is the shipped patched liver (without --level: the level it is shipped for,
today -1; with --level: when viscera ships one for that level): node-patch local bases over the
whole free surface, switched by the probe, the most accurate reduced model (9.1 % median field
error on held-out pushes at level -1); its columns are
recomputed once into --cache-dir, then read from there; else the shipped hyper-reduced nonlinear
viscoelastic liver with one global basis trained over the whole free surface (--global-model
picks it always), otherwise that model built once (minutes, with progress and time left in every
phase; --scheduler uses a running Dask cluster) into --cache-dir and reused afterwards.
--paper-model serves the founding paper's linear model instead (trained in a patch around the top
of the liver, built likewise); --patched builds the node-patch local bases here (once, from the
same training). Then the real-time loop runs at
--rate-hz and the viewer is served at http://HOST:PORT (127.0.0.1 unless --host says otherwise).
Press on the organ and drag to push it; the loop's achieved rate is printed every few seconds and
shown in the viewer. Beside the hyper-reduced model's loop a Newton-step error check of the
current state runs a few times per second on its own thread (--no-error-check: the model's
coverage indicator instead); the page shows its estimate, threshold and age, and colours the
contact region when it is over the threshold. Ctrl-C stops.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from viscera.cli.serve import add_server_options, check_server_options, plain_help
from viscera.rom.reduced_model import DEFAULT_CACHE_DIR


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `demo` subcommand."""
    p = sub.add_parser("demo", help="push the default real-time liver (shipped, or built once) in the browser viewer",
                       description=plain_help(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_server_options(p)
    add_model_options(p)
    p.set_defaults(func=run)


def add_model_options(p: argparse.ArgumentParser) -> None:
    """The options that choose and build the default model (`demo`, and `serve` without a file)."""
    p.add_argument("--level", type=int, default=None,
                   help="[integer] liver phantom refinement level (0: about 4000 nodes, the paper's size; -1 is "
                        "coarse and quick to build; default: the level of the shipped patched model, the most "
                        "accurate real-time liver, when one is shipped and no other model is asked for, else 0)")
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR,
                   help=f"[folder] where reduced models are built and reused, and a shipped patched model's "
                        f"recomputed columns cached (default {DEFAULT_CACHE_DIR})")
    p.add_argument("--paper-model", action="store_true",
                   help="[flag] the founding paper's linear reduced model (trained around the top of the liver) "
                        "instead of the hyper-reduced whole-surface model")
    p.add_argument("--global-model", action="store_true",
                   help="[flag] the hyper-reduced model with one global basis (shipped, or built here) even where "
                        "a patched model is shipped for --level (default: the shipped patched model when there is "
                        "one: 9 %% median field error on held-out pushes at level -1 against 46 %% for the global "
                        "basis)")
    p.add_argument("--patched", action="store_true",
                   help="[flag] build the patched model (node-patch local bases over the whole free surface, "
                        "switched by the probe) here once into --cache-dir from the same training (about 6 min at "
                        "level -1 on a loaded 2-core machine, a 51 MB file; level 0 is larger), then reuse it; "
                        "without it the shipped patched model of --level is used when there is one")
    p.add_argument("--patch-spacing-mm", type=float, default=None, metavar="MM",
                   help="[mm] with --patched: spacing of the patch centres (default 12 mm)")
    p.add_argument("--rebuild", action="store_true",
                   help="[flag] build the hyper-reduced model here (or reuse the cached build) instead of the "
                        "shipped file")
    p.add_argument("--modes", type=int, default=None, metavar="N",
                   help="[count] modes of a model built here (default: the reductor's defaults, 12); implies --rebuild")
    p.add_argument("--tau", type=float, default=None, metavar="TAU",
                   help="[1] ECSW tolerance of a model built here, relative residual in (0, 1) (default 0.01); "
                        "implies --rebuild")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="[URL] running Dask scheduler for the training solves and the reduction of a build (e.g. "
                        "tcp://host:8786; implies --rebuild); default: a local cluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="[count] local cluster size for a build (default: all cores; implies --rebuild)")


def _build_options(args: argparse.Namespace) -> bool:
    """Whether the options ask for a model built here (--modes, --tau, --scheduler, --workers)."""
    return any(v is not None for v in (args.modes, args.tau, args.scheduler, args.workers))


def default_level(args: argparse.Namespace) -> int:
    """``--level``, or where it is not given the level of the shipped patched liver (the finest one
    shipped) when the options ask for no other model (no --paper-model, --patched, --global-model,
    --rebuild or build option), else 0."""
    from viscera.rom import build

    if args.level is not None:
        return int(args.level)
    other = args.paper_model or args.patched or args.global_model or args.rebuild or _build_options(args)
    levels = [] if other else build.shipped_levels(operator="patched")
    return max(levels) if levels else 0


def default_model(args: argparse.Namespace) -> Path:
    """The model file the options name (see :func:`add_model_options`), built if needed; resolves
    ``args.level`` (:func:`default_level`)."""
    import viscera as vc
    from viscera.cli import CliError
    from viscera.rom import build

    args.level = default_level(args)

    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers sizes the local cluster and cannot be combined with --scheduler",
                       hint="size an existing cluster when starting its workers")
    if args.patch_spacing_mm is not None and not args.patched:
        raise CliError("--patch-spacing-mm sets the patched model", hint="add --patched")
    chosen = [name for name, on in (("--paper-model", args.paper_model), ("--patched", args.patched),
                                    ("--global-model", args.global_model)) if on]
    if len(chosen) > 1:
        raise CliError(f"{' and '.join(chosen)} name different models", hint="choose one")
    if args.paper_model:
        print(f"viscera {args.command}: paper-way reduced liver (level {args.level}) in {args.cache_dir} "
              "(built once, then reused)", flush=True)
        return build.default_reduced_liver(cache_dir=args.cache_dir, level=args.level)
    if args.patched:
        from viscera.rom.patched import DEFAULT_M_NODES, DEFAULT_SPACING_M

        spacing = DEFAULT_SPACING_M if args.patch_spacing_mm is None else 1e-3 * args.patch_spacing_mm
        try:
            config = build.HyperConfig(level=args.level, patched=True, patch_spacing_m=spacing,
                                       patch_nodes=DEFAULT_M_NODES, scheduler=args.scheduler, n_workers=args.workers,
                                       **({} if args.tau is None else {"tau": args.tau}))
        except vc.ParameterError as e:
            raise CliError(str(e), hint="--patch-spacing-mm > 0, 0 < --tau < 1, --workers >= 1") from None
        print(f"viscera {args.command}: patched real-time liver (level {args.level}, node-patch bases "
              f"{1e3 * spacing:g} mm apart) in {args.cache_dir} (built once, then reused)", flush=True)
        path, results = build.default_patched_liver(args.level, args.cache_dir, config=config)
        if results is not None:
            print(build.format_hyper_results(results), flush=True)
        return path
    config = None
    if _build_options(args):
        try:
            config = build.HyperConfig(level=args.level,
                                       n_modes=args.modes if args.modes is not None else build.DEFAULT_HYPER_MODES,
                                       tau=args.tau if args.tau is not None else build.DEFAULT_HYPER_TAU,
                                       scheduler=args.scheduler, n_workers=args.workers)
        except vc.ParameterError as e:
            raise CliError(str(e), hint="--modes >= 1, 0 < --tau < 1, --workers >= 1") from None
    shipped = not args.rebuild and config is None
    patched = shipped and not args.global_model and args.level in build.shipped_levels(operator="patched")
    shipped = shipped and (patched or args.level in build.shipped_levels())
    kind = "patched, node-patch local bases" if patched else "hyper-reduced, one global basis"
    print(f"viscera {args.command}: real-time liver (level {args.level}, {kind}, whole surface) "
          + ("shipped with viscera" if shipped else f"in {args.cache_dir} (built once, then reused)"), flush=True)
    path, results = build.real_time_liver(args.level, args.cache_dir, rebuild=args.rebuild, config=config,
                                          global_model=args.global_model)
    if results is not None:
        print(build.format_hyper_results(results), flush=True)
    return path


def run(args: argparse.Namespace) -> int:
    """Runs `viscera demo`."""
    from viscera.cli import CliError
    from viscera.viewer import ViewerApp, reduced_model_catalog, require_realtime, run_viewer

    check_server_options(args)
    try:
        require_realtime()  # before a build of minutes, not after it
    except RuntimeError as e:
        raise CliError(str(e)) from None
    path = default_model(args)
    if args.paper_model:
        models, missing = cached_models(path, args.cache_dir, args.level)
    else:
        from viscera.materials import PRESETS

        models = {"liver": path}
        missing = {name: "the real-time model is trained for the liver preset (--paper-model offers cached others)"
                   for name in PRESETS if name != "liver"}
    catalog = reduced_model_catalog(models, rate_hz=args.rate_hz, missing=missing,
                                    error_check=not args.no_error_check, cache_dir=args.cache_dir)
    app = ViewerApp(catalog, host=args.host, port=args.port, preset=next(iter(models)))
    return run_viewer(app, open_browser=not args.no_browser, report_every_s=args.report_every_s)


def cached_models(default: Path, cache_dir: Path, level: int) -> tuple[dict[str, Path], dict[str, str]]:
    """The material presets that have a paper-way reduced liver of this ``level`` in ``cache_dir``
    (the default model first, then any other cached ``liver-l{level}-*.vrom`` of another built-in
    preset), and the presets that have none, each with the reason."""
    from viscera.materials import PRESETS
    from viscera.rom.reduced_model import ReducedModel, ReducedModelFileError
    from viscera.viewer.sources import material_name

    models: dict[str, Path] = {}
    for path in [default, *sorted(Path(cache_dir).glob(f"liver-l{level}-*.vrom"))]:
        try:
            name = material_name(ReducedModel.load(path).material, fallback="")
        except (ReducedModelFileError, OSError, ValueError):
            continue  # damaged or of another format: not offered
        if path == default and not name:
            name = "liver"
        if name and name not in models and (name in PRESETS or path == default):
            models[name] = path
    missing = {name: f"no cached reduced liver of level {level} (the demo builds the 'liver' preset)"
               for name in PRESETS if name not in models}
    return models, missing
