"""Held-out accuracy of the design-protocol reduced liver: whole surface vs a training region,
single-node vs probe loads, with and without the linear enrichment (docs/reduction.md).

    python benchmarks/rom_accuracy.py [--level 0] [--out benchmarks/results/rom_accuracy.json]

Builds one model per configuration with ``build_reduced_model`` (serial creep/levels off, a local
cluster for the training solves) at the reproduce budget (12 + 3 cases, 4 increments) and records
the held-out mean relative L2 error (initial K and best candidate) and the stage timings.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from viscera.rom.build import BuildConfig, build_reduced_model
from viscera.rom.problem import OrganProblem

CONFIGS = {
    "whole surface (former default)": dict(region=None, enrich_nodes=0),
    "region": dict(enrich_nodes=0),
    "region + enrichment 48": dict(),
    "region + enrichment all": dict(enrich_nodes="all"),
    "region, probe 6 mm + enrichment 48": dict(probe_radius_m=0.006),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--modes", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--out", default="benchmarks/results/rom_accuracy.json", metavar="PATH",
                    help="results JSON [path] (default: benchmarks/results/rom_accuracy.json)")
    args = ap.parse_args()
    problem = OrganProblem.default_liver(args.level)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name, extra in CONFIGS.items():
            for r in args.modes:
                cfg = BuildConfig(level=args.level, n_cases=12, validation_cases=3, n_increments=4, n_modes=r,
                                  creep_nodes=0, levels_n=(), **extra)
                t = time.perf_counter()
                tag = name.replace(" ", "_").replace(",", "").replace("+", "p")
                _, res = build_reduced_model(cfg, f"{d}/{tag}.zarr", f"{d}/{tag}-{r}.vrom", progress=False,
                                             problem=problem)
                tab = {row["name"]: row for row in res["stiffness_table"]}
                rows.append({"config": name, "modes": r, "initial_l2_pct": tab["initial"]["l2_error_pct"],
                             "best_l2_pct": res["stiffness_table"][0]["l2_error_pct"], "best": res["stiffness"],
                             "seconds": time.perf_counter() - t, "timings_s": res["timings_s"]})
                print(json.dumps(rows[-1]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"level": args.level, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
