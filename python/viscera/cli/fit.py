"""`viscera fit`: fit reduced-polynomial and Prony parameters to measured tests, write a material file.

    viscera fit --uniaxial uni.csv --relaxation relax.csv --terms 5 --prony 2 -o liver_fit.toml --plot fit.png

Prints the parameter table (values, standard errors, 95% confidence intervals) and the residual of
each data set, then writes the material file (``viscera.materials`` format, fit provenance in
``[fit]``) that ``viscera simulate`` and the other commands read. docs/fitting.md has the details.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

from viscera import DEFAULT_BULK_PER_SHEAR


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `fit` subcommand."""
    p = sub.add_parser(
        "fit",
        help="fit material parameters to uniaxial, relaxation or creep tests (CSV) and write a material file",
        description="Fits the reduced polynomial W = sum C_i0 (I1-3)^i and a Prony series to measured data with "
        "the engine's homogeneous (incompressible uniaxial) model; CSV headers carry units (docs/fitting.md).",
    )
    p.add_argument("--uniaxial", type=Path, action="append", default=[], metavar="FILE",
                   help="uniaxial curve CSV: stretch (-) or strain (-), and nominal_stress_pa|_kpa or "
                   "cauchy_stress_pa|_kpa; optional time_s (s). Repeatable")
    p.add_argument("--relaxation", type=Path, action="append", default=[], metavar="FILE",
                   help="relaxation test CSV: time_s (s), a stress column (Pa/kPa) or normalised_stress (-), "
                   "optional stretch (-). Repeatable")
    p.add_argument("--creep", type=Path, action="append", default=[], metavar="FILE",
                   help="creep test CSV: time_s (s), stretch (-), optional nominal_stress_pa|_kpa. Repeatable")
    p.add_argument("--terms", type=int, default=5, metavar="N",
                   help="reduced-polynomial order N, 1..6 (dimensionless count; default 5)")
    p.add_argument("--prony", type=int, default=None, metavar="K",
                   help="Prony terms K, 0..6 (dimensionless count; default 2 with relaxation/creep data, else 0)")
    p.add_argument("--stretch", type=float, default=None, metavar="LAMBDA",
                   help="held stretch of relaxation files without a stretch column (dimensionless, e.g. 1.2)")
    p.add_argument("--ramp-time-s", type=float, default=0.0, metavar="T",
                   help="duration of the linear loading ramp from t = 0 for --stretch / --nominal-stress-pa "
                   "(s; default 0 = ideal step)")
    p.add_argument("--nominal-stress-pa", type=float, default=None, metavar="P",
                   help="held nominal stress of creep files without a stress column (Pa)")
    p.add_argument("--uniaxial-limit", choices=("instantaneous", "long_term"), default="instantaneous",
                   help="what uniaxial curves without time_s measure: the instantaneous response (fast test) "
                   "or the fully relaxed one (dimensionless choice; default instantaneous)")
    p.add_argument("--hyperelastic", default=None, metavar="MATERIAL",
                   help="fix C_i0 (Pa) from a preset or material file and fit only the Prony series")
    p.add_argument("--bulk-modulus-pa", type=float, default=None, metavar="KAPPA",
                   help="bulk modulus written to the material file (Pa; not fitted; default "
                   f"{DEFAULT_BULK_PER_SHEAR:g} x the shear modulus 2 C10)")
    p.add_argument("--density-kg-m3", type=float, default=1000.0, metavar="RHO",
                   help="density written to the material file (kg/m^3; default 1000)")
    p.add_argument("--stability-margin", type=float, default=0.5, metavar="FRACTION",
                   help="extend the data's log-strain range by this fraction at each end for the stability "
                   "check (dimensionless; default 0.5)")
    p.add_argument("--name", default=None, help="material name (text; default: the output file's stem)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FILE",
                   help="material file to write (TOML; SI units inside)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG", help="also write data vs fit as a PNG image")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera fit`: reads the data, fits, prints the table, writes the material file."""
    from viscera.cli import CliError
    from viscera.fitting import fit, read_creep_csv, read_relaxation_csv, read_uniaxial_csv
    from viscera.materials import resolve

    if not (args.uniaxial or args.relaxation or args.creep):
        raise CliError("no data given", hint="pass --uniaxial, --relaxation and/or --creep CSV files")
    if args.output.suffix.lower() != ".toml":
        raise CliError(f"output {args.output} is not a .toml file", hint="material files are TOML, e.g. -o liver_fit.toml")
    if not args.output.parent.exists():
        raise CliError(f"the folder of {args.output} does not exist", hint="create it first or choose another path")
    if args.stretch is not None and not args.relaxation:
        raise CliError("--stretch is for relaxation files", hint="drop it or pass --relaxation FILE")
    if args.nominal_stress_pa is not None and not args.creep:
        raise CliError("--nominal-stress-pa is for creep files", hint="drop it or pass --creep FILE")
    for opt in ("ramp_time_s", "stability_margin", "density_kg_m3"):
        v = getattr(args, opt)
        if not math.isfinite(v) or v < 0 or (opt == "density_kg_m3" and v == 0):
            raise CliError(f"--{opt.replace('_', '-')} {v} must be a finite, {'positive' if opt == 'density_kg_m3' else 'non-negative'} number")
    timed = bool(args.relaxation or args.creep)
    n_prony = args.prony if args.prony is not None else (2 if timed else 0)

    uniaxial = [read_uniaxial_csv(f, limit=args.uniaxial_limit) for f in args.uniaxial]
    relaxation = [read_relaxation_csv(f, stretch=args.stretch, ramp_time_s=args.ramp_time_s) for f in args.relaxation]
    creep = [read_creep_csv(f, nominal_stress_pa=args.nominal_stress_pa, ramp_time_s=args.ramp_time_s) for f in args.creep]
    fixed = None
    if args.hyperelastic is not None:
        spec = resolve(args.hyperelastic)
        if spec.law != "reduced_polynomial":
            raise CliError(f"--hyperelastic {args.hyperelastic}: law {spec.law!r} is not a reduced polynomial")
        fixed = list(spec.parameters["coefficients_pa"])

    with warnings.catch_warnings():  # identifiability notes are printed with the table, not as warnings
        warnings.simplefilter("ignore", UserWarning)
        result = fit(uniaxial=uniaxial, relaxation=relaxation, creep=creep, n_terms=args.terms, n_prony=n_prony,
                     coefficients_pa=fixed, stability_margin=args.stability_margin)
    print(result.format())
    name = args.name or args.output.stem
    sources = [str(f) for f in (*args.uniaxial, *args.relaxation, *args.creep)]
    spec = result.to_material(name, density_kg_m3=args.density_kg_m3, bulk_modulus_pa=args.bulk_modulus_pa,
                              sources=sources)
    spec.material()  # the engine accepts it (raises MaterialError otherwise) before anything is written
    spec.save(args.output)
    print(f"wrote {args.output}", file=sys.stderr)
    if args.plot is not None:
        result.plot(args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0
