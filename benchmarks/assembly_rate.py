"""Assembly rate: energy + internal force + tangent per second, per core, tet4 and T4ANP.

Problem
-------
The liver-shaped mesh of :mod:`liver_mesh` (``liver_like_mesh()``: 4385 nodes, 21049 linear
tetrahedra; ``--mesh phantom`` uses the default liver phantom, level 0, instead) with the liver
law of the founding paper (reduced polynomial Yeoh-5, Nava et al. 2008, kappa = 1000 mu,
Simo-Taylor volumetric energy), at a smooth displacement field of a few percent strain.

Method
------
The Rust example ``crates/viscera-core/examples/assembly_rate.rs`` (built here with
``cargo build --release``) builds the model on a rayon pool of 1 and of 2 threads and repeats the
full evaluation (energy, internal force, tangent values on the model's sparsity pattern, the
matrix zeroed each time) for ``--seconds`` of wall time each; it reports the median time per
evaluation (the threads forced on with ``VISCERA_ASSEMBLY_PARALLEL=always``, so the 2-thread row
measures the parallel pass even where the solver's tuner would pick one thread), then once more on 2
threads without the override (``auto_rows``: which mode the thread rule chose, pass by pass, and its
median against the forced 1-thread one). T4ANP is measured twice: ``tet4anp`` forms the full condensed tangent, ``tet4anp_solver`` the
form the Newton solver uses (the node-patch coupling kept factored for the augmented solve).
Rates are tets per second; "per core" divides by the thread count; the parallel
efficiency is rate(2 threads) / (2 rate(1 thread)). The machine's load average is recorded: on a
shared machine the wall-clock numbers are indicative only; the instruction counts per tet under
``valgrind --tool=callgrind`` of the same example (one thread, 12 minus 2 evaluations) are
repeatable and recorded too (``--no-callgrind`` skips them).

Usage: ``python benchmarks/assembly_rate.py [--seconds 2] [--threads 1,2] [--mesh liver_like|phantom]
[--no-callgrind] [--out benchmarks/results/assembly_rate.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

#: the example binary cargo builds
EXAMPLE = REPO / "target" / "release" / "examples" / "assembly_rate"


def write_mesh(path: Path, points: np.ndarray, tets: np.ndarray, fixed: np.ndarray) -> None:
    """Writes the text mesh format of the Rust examples (counts, points [m], tets, fixed nodes)."""
    with path.open("w") as f:
        f.write(f"{len(points)} {len(tets)}\n")
        np.savetxt(f, points, fmt="%.17g")
        np.savetxt(f, tets, fmt="%d")
        f.write(f"{len(fixed)}\n")
        np.savetxt(f, np.asarray(fixed)[None, :], fmt="%d")


def load_mesh(which: str) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """Name, points [m], tets and fixed nodes of the benchmark mesh."""
    if which == "phantom":
        from viscera.rom.problem import OrganProblem

        p = OrganProblem.default_liver(0)
        return "liver phantom level 0", np.asarray(p.mesh.points), np.asarray(p.mesh.tets), np.asarray(p.fixed)
    from liver_mesh import fixed_region, liver_like_mesh

    pts, tets = liver_like_mesh()
    return "liver_like_mesh()", pts, tets, np.flatnonzero(fixed_region(pts))


#: the element formulations of the example (T4ANP twice: condensed tangent, and the solver's form)
ELEMENTS = ("tet4", "tet4anp", "tet4anp_solver")


def memset_instructions(cg_out: Path) -> int:
    """Instructions callgrind counted in libc's memset (0 if callgrind_annotate is missing)."""
    import shutil

    if shutil.which("callgrind_annotate") is None:
        return 0
    run = subprocess.run(["callgrind_annotate", "--threshold=100", str(cg_out)], capture_output=True, text=True)
    return sum(int(line.split()[0].replace(",", "")) for line in run.stdout.splitlines()
               if "__memset" in line and line.strip()[:1].isdigit())


def instructions_per_tet(mesh_file: Path, n_tets: int) -> tuple[dict[str, float], dict[str, float]]:
    """Instructions per tet per evaluation of each element (callgrind, one thread), and the same
    without libc's memset (the matrix zeroing: valgrind counts every byte of its ``rep stosb`` as
    one instruction, so its count says little about its time); ({}, {}) without valgrind."""
    import re
    import shutil

    if shutil.which("valgrind") is None:
        return {}, {}
    counts: dict[str, float] = {}
    no_memset: dict[str, float] = {}
    for element in ELEMENTS:
        total, memset = [], []
        for n in (2, 12):
            with tempfile.TemporaryDirectory(prefix="viscera-callgrind-") as tmp:
                run = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/cg.out",
                                      str(EXAMPLE), str(mesh_file), "--threads", "1", "--elements", element,
                                      "--iterations", str(n)], capture_output=True, text=True, check=True)
                memset.append(memset_instructions(Path(tmp) / "cg.out"))
            total.append(int(re.search(r"Collected : (\d+)", run.stderr).group(1)))
        counts[element] = (total[1] - total[0]) / 10 / n_tets
        no_memset[element] = (total[1] - total[0] - (memset[1] - memset[0])) / 10 / n_tets
    return counts, no_memset


def main(argv: list[str] | None = None) -> int:
    """Builds and runs the example, prints the table and writes the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="wall time per configuration [s]")
    ap.add_argument("--threads", default="1,2", help="thread counts [count, comma-separated]")
    ap.add_argument("--mesh", choices=("liver_like", "phantom"), default="liver_like", help="benchmark mesh")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "assembly_rate.json", help="JSON output file")
    ap.add_argument("--no-callgrind", action="store_true",
                    help="skip the instruction counts (valgrind --tool=callgrind, 2 and 12 evaluations)")
    args = ap.parse_args(argv)

    env = dict(os.environ, VISCERA_ASSEMBLY_PARALLEL="always")
    subprocess.run(["cargo", "build", "--release", "-p", "viscera-core", "--example", "assembly_rate"],
                   cwd=REPO, check=True)
    name, pts, tets, fixed = load_mesh(args.mesh)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="viscera-assembly-rate-") as tmp:
        mesh_file = Path(tmp) / "mesh.txt"
        write_mesh(mesh_file, pts, tets, fixed)
        out = subprocess.run([str(EXAMPLE), str(mesh_file), "--threads", args.threads,
                              "--seconds", str(args.seconds)], capture_output=True, text=True, check=True, env=env)
        # The thread rule as the solver uses it (no override): on a rayon pool of 2 threads the
        # element pass runs on 2 threads or on 1, whichever has measured faster lately.
        auto_env = {k: v for k, v in os.environ.items() if k != "VISCERA_ASSEMBLY_PARALLEL"}
        auto_out = subprocess.run([str(EXAMPLE), str(mesh_file), "--threads", "2", "--seconds", str(args.seconds),
                                   "--elements", "tet4,tet4anp_solver"],
                                  capture_output=True, text=True, check=True, env=auto_env)
        counts, no_memset = ({}, {}) if args.no_callgrind else instructions_per_tet(mesh_file, len(tets))
    load_after = os.getloadavg()
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    auto_rows = [json.loads(line) for line in auto_out.stdout.splitlines() if line.startswith("{")]
    for r in auto_rows:
        r.pop("seconds", None)
    for r in rows:
        one = next(x for x in rows if x["element"] == r["element"] and x["threads"] == 1)
        r["parallel_efficiency"] = r["tets_per_s"] / (r["threads"] * one["tets_per_s"])
        r.pop("seconds_per_evaluation", None)
    tet4_1 = next(r for r in rows if r["element"] == "tet4" and r["threads"] == 1)
    for r in rows:
        r["time_vs_tet4_same_threads"] = r["median_s"] / next(
            x["median_s"] for x in rows if x["element"] == "tet4" and x["threads"] == r["threads"])

    print(f"assembly (energy + force + tangent), Yeoh-5 liver law, {name}: {len(pts)} nodes, "
          f"{len(tets)} tets; load average {load_before[0]:.1f} before, {load_after[0]:.1f} after "
          f"({os.cpu_count()} CPUs)")
    print(f"{'element':<14} {'threads':>7} {'median ms':>10} {'M tets/s':>9} {'M tets/s/core':>14} "
          f"{'par. eff.':>9} {'nnz':>9} {'vs tet4':>8}")
    for r in rows:
        print(f"{r['element']:<14} {r['threads']:>7} {1e3 * r['median_s']:>10.2f} {r['tets_per_s'] / 1e6:>9.2f} "
              f"{r['tets_per_s_per_thread'] / 1e6:>14.2f} {r['parallel_efficiency']:>9.2f} {r['nnz']:>9} "
              f"{r['time_vs_tet4_same_threads']:>7.2f}x")
    print(f"tet4, 1 thread: {tet4_1['tets_per_s_per_thread'] / 1e6:.2f} M tets/s per core (median), "
          f"{len(tets) / tet4_1['min_s'] / 1e6:.2f} M tets/s (fastest evaluation, the least disturbed by the load)")
    for element, n in counts.items():
        print(f"{element}: {n:,.0f} instructions per tet per evaluation, {no_memset[element]:,.0f} without the "
              "memset of the matrix (callgrind, 1 thread; independent of the load)")
    print("thread rule (no override, 2-thread pool): the element pass runs on 2 threads or 1, whichever "
          "measured faster lately (the slower mode re-measured every 16th pass)")
    for r in auto_rows:
        one = next(x for x in rows if x["element"] == r["element"] and x["threads"] == 1)
        two = next((x for x in rows if x["element"] == r["element"] and x["threads"] == 2), None)
        r["thread_choice"] = (f"{r['parallel_passes']} of {r['evaluations']} passes on 2 threads, "
                              f"the rest on 1")
        r["time_vs_forced_1_thread"] = r["median_s"] / one["median_s"]
        forced2 = f", forced 2 threads {1e3 * two['median_s']:.2f} ms" if two else ""
        print(f"  {r['element']:<14} {1e3 * r['median_s']:>8.2f} ms median ({r['thread_choice']}); forced 1 thread "
              f"{1e3 * one['median_s']:.2f} ms{forced2}")
    anp = next((r for r in rows if r["element"] == "tet4anp_solver" and r["threads"] == 1), None)
    if anp is not None and "tet4" in counts and "tet4anp_solver" in counts:
        print(f"T4ANP as the solver evaluates it / tet4: {anp['time_vs_tet4_same_threads']:.2f}x (median time), "
              f"{counts['tet4anp_solver'] / counts['tet4']:.2f}x (instructions)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "benchmark": "assembly_rate", "mesh": name, "n_nodes": len(pts), "n_tets": len(tets),
        "material": "reduced polynomial Yeoh-5 (liver), Simo-Taylor U(J)", "seconds_per_configuration": args.seconds,
        "loadavg_before": load_before, "loadavg_after": load_after, "nproc": os.cpu_count(),
        "note": "wall-clock medians on a possibly shared machine; re-run on an idle one for the record",
        "instructions_per_tet": counts,
        "instructions_per_tet_without_memset": no_memset,
        "instructions_note": "callgrind, one thread: (instructions of 12 evaluations - of 2) / 10 / n_tets, "
                             "so model building is excluded; does not depend on the machine load. "
                             "'without_memset' leaves out libc's memset (zeroing the matrix values), whose "
                             "rep stosb valgrind counts once per byte. tet4anp: the full condensed tangent "
                             "(Model::assemble_into); tet4anp_solver: as the Newton solver evaluates it, "
                             "the node-patch coupling kept factored (Model::assemble_solver_form_into)",
        "rows": rows,
        "thread_rule_note": "rows forced with VISCERA_ASSEMBLY_PARALLEL=always; auto_rows: no override, a pool of "
                            "2 threads, the measured rule (moving average of the time per element of each mode, "
                            "the faster used, the other re-measured every 16th pass) choosing per pass",
        "auto_rows": auto_rows,
    }, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
