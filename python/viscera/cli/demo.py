"""`viscera demo`: push the default reduced liver in your browser.

Builds the default reduced liver once (several minutes the first time, with progress and time
left; reused from --cache-dir afterwards), starts the real-time loop at --rate-hz and serves the
viewer at http://HOST:PORT (127.0.0.1 unless --host says otherwise). Press on the organ and drag to push
it; the loop's achieved rate is printed every few seconds and shown in the viewer. Ctrl-C stops.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from viscera.cli.serve import add_server_options, check_server_options, plain_help


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `demo` subcommand."""
    p = sub.add_parser("demo", help="build (or reuse) the reduced liver and push it in the browser viewer",
                       description=plain_help(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_server_options(p)
    p.add_argument("--level", type=int, default=0,
                   help="liver phantom refinement level (default 0: about 4000 nodes, the paper's size; "
                        "-1 is coarse and quick to build)")
    p.add_argument("--cache-dir", type=Path, default=Path("results/cache"),
                   help="where reduced models are built and reused (default results/cache)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera demo`."""
    from viscera.cli import CliError
    from viscera.viewer import ViewerApp, reduced_model_catalog, require_realtime, run_viewer

    check_server_options(args)
    try:
        require_realtime()  # before a build of minutes, not after it
    except RuntimeError as e:
        raise CliError(str(e)) from None
    from viscera.rom.build import default_reduced_liver

    print(f"viscera demo: reduced liver (level {args.level}) in {args.cache_dir} (built once, then reused)",
          flush=True)
    path = default_reduced_liver(cache_dir=args.cache_dir, level=args.level)
    models, missing = cached_models(path, args.cache_dir, args.level)
    catalog = reduced_model_catalog(models, rate_hz=args.rate_hz, missing=missing)
    app = ViewerApp(catalog, host=args.host, port=args.port, preset=next(iter(models)))
    return run_viewer(app, open_browser=not args.no_browser, report_every_s=args.report_every_s)


def cached_models(default: Path, cache_dir: Path, level: int) -> tuple[dict[str, Path], dict[str, str]]:
    """The material presets that have a reduced liver of this ``level`` in ``cache_dir`` (the
    default model first, then any other cached ``liver-l{level}-*.vrom`` of another built-in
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
