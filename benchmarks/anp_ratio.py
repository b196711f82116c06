"""T4ANP against plain tet4 on the same mesh and load: solve time, condensed and augmented.

Problem
-------
The static sag of ``liver_static.py`` (the liver-shaped mesh of :mod:`liver_mesh`, 4385 nodes,
21049 tets, the 285-node cap fixed, gravity rho g = 9810 N/m^3 along -z, 10 load steps of
Newton), with the compressible neo-Hookean solid E = 5000 Pa, nu = 0.3 (``--material
neo-hookean``, default) or the paper's Yeoh-5 liver law, kappa = 1000 mu (``--material liver``).
Three configurations on the same mesh and load:

* ``tet4``: plain linear tetrahedra;
* ``tet4anp_condensed``: T4ANP with its assembled tangent K_e + G^T D G (node-patch coupling,
  about 4x the nonzeros of tet4) solved by Cholesky (``VISCERA_ANP_SOLVE=condensed``);
* ``tet4anp_augmented``: T4ANP solved through the augmented nodal-pressure system
  [K_e, G^T; G, -D^-1] (tet4 pattern per field) by LDL^T, the default
  (``crates/viscera-core/src/solver/augmented.rs``).

Method
------
The Rust example ``crates/viscera-core/examples/anp_ratio.rs`` (built here with
``cargo build --release``) solves each configuration from scratch, interleaved run by run
(tet4, condensed, augmented, tet4, ...) so that the machine load affects all alike, ``--repeats``
times. Times are wall-clock seconds of ``Solver::solve_static`` (model build excluded) with its
assembly / factorisation / linear-solve split; the table shows medians and the ratio of the
medians to tet4's. The load average before and after is recorded: on a shared machine the
wall-clock figures are indicative only. Both T4ANP paths must give the same Newton iterations
and displacements (checked: largest displacement equal to 1e-9 relative).

Usage: ``python benchmarks/anp_ratio.py [--repeats 3] [--material neo-hookean|liver]
[--out benchmarks/results/anp_ratio.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from assembly_rate import load_mesh, write_mesh  # noqa: E402

#: the example binary cargo builds
EXAMPLE = REPO / "target" / "release" / "examples" / "anp_ratio"
CONFIGS = ("tet4", "tet4anp_condensed", "tet4anp_augmented")
TIMES = ("solve_s", "assembly_s", "factorisation_s", "linear_solve_s")


def main(argv: list[str] | None = None) -> int:
    """Builds and runs the example, prints the table and writes the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs of each configuration [count]")
    ap.add_argument("--material", choices=("neo-hookean", "liver"), default="neo-hookean",
                    help="neo-Hookean E = 5000 Pa, nu = 0.3, or the Yeoh-5 liver law")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON output file (default benchmarks/results/anp_ratio[_liver].json)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    out_path = args.out or HERE / "results" / ("anp_ratio.json" if args.material == "neo-hookean"
                                               else "anp_ratio_liver.json")

    subprocess.run(["cargo", "build", "--release", "-p", "viscera-core", "--example", "anp_ratio"],
                   cwd=REPO, check=True)
    name, pts, tets, fixed = load_mesh("liver_like")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="viscera-anp-ratio-") as tmp:
        mesh_file = Path(tmp) / "mesh.txt"
        write_mesh(mesh_file, pts, tets, fixed)
        proc = subprocess.Popen([str(EXAMPLE), str(mesh_file), str(args.repeats), args.material],
                                stdout=subprocess.PIPE, text=True)
        runs = []
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("{"):
                r = json.loads(line)
                runs.append(r)
                print(f"  run {len(runs)}/{3 * args.repeats}: {r['config']:<18} {r['solve_s']:7.2f} s "
                      f"(assembly {r['assembly_s']:.2f}, factorisation {r['factorisation_s']:.2f}, "
                      f"solve {r['linear_solve_s']:.2f}; {r['factorisations']} factorisations), "
                      f"its {sum(r['iterations'])}", flush=True)
        if proc.wait() != 0:
            raise SystemExit(f"anp_ratio example failed (exit {proc.returncode})")
    load_after = os.getloadavg()

    summary = {}
    for c in CONFIGS:
        rs = [r for r in runs if r["config"] == c]
        summary[c] = {k: statistics.median(r[k] for r in rs) for k in TIMES}
        summary[c]["newton_iterations"] = sum(rs[0]["iterations"])
        summary[c]["factorisations"] = rs[0]["factorisations"]
        summary[c]["max_u_m"] = rs[0]["max_u_m"]
    for c in CONFIGS:
        summary[c]["solve_vs_tet4"] = summary[c]["solve_s"] / summary["tet4"]["solve_s"]
    cond, aug = summary["tet4anp_condensed"], summary["tet4anp_augmented"]
    same = (cond["newton_iterations"] == aug["newton_iterations"]
            and abs(cond["max_u_m"] - aug["max_u_m"]) <= 1e-9 * abs(cond["max_u_m"]))

    print(f"static sag, {args.material}, {name}: {len(pts)} nodes, {len(tets)} tets, 10 load steps; "
          f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after ({os.cpu_count()} CPUs); "
          f"medians of {args.repeats}")
    print(f"{'configuration':<18} {'solve s':>8} {'assembly':>9} {'factor':>7} {'lin.solve':>9} "
          f"{'its':>4} {'factors':>7} {'vs tet4':>8}")
    for c in CONFIGS:
        s = summary[c]
        print(f"{c:<18} {s['solve_s']:>8.2f} {s['assembly_s']:>9.2f} {s['factorisation_s']:>7.2f} "
              f"{s['linear_solve_s']:>9.2f} {s['newton_iterations']:>4} {s['factorisations']:>7} "
              f"{s['solve_vs_tet4']:>7.2f}x")
    print(f"augmented vs condensed: {aug['solve_s'] / cond['solve_s']:.2f}x the time; "
          f"same Newton iterations and max |u|: {'yes' if same else 'NO'}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps({
        "benchmark": "anp_ratio", "mesh": name, "n_nodes": len(pts), "n_tets": len(tets),
        "material": args.material, "load": "gravity 9810 N/m^3 along -z, 10 load steps",
        "repeats": args.repeats, "loadavg_before": load_before, "loadavg_after": load_after,
        "nproc": os.cpu_count(), "nice": os.nice(0),
        "threads": os.environ.get("RAYON_NUM_THREADS", "default"),
        "note": "wall-clock medians of interleaved runs on a possibly shared machine; model build excluded",
        "same_iterates": same, "summary": summary, "runs": runs,
    }, indent=1) + "\n")
    print(f"wrote {out_path}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
