"""Fitting the paper's liver material back from synthetic tests (what `viscera fit` does).

The founding paper's liver law (reduced polynomial C10..C50 = 0.8838, 1.7079, 1.4499, 2.6918,
1.7575 kPa; Prony g = 0.5054, 0.1485, tau = 0.5784, 6.8863 s; Nava et al. 2008) generates two
synthetic tests with the engine's homogeneous incompressible model, plus 1% Gaussian noise (seed 5):

* a uniaxial curve, stretch 0.7..1.4, loaded much faster than tau1 (the instantaneous response);
* a ramp-and-hold relaxation test, a 0.2 s ramp to 20% stretch held for 60 s.

Both are written as CSV (units in the header), read back and fitted jointly with 5 polynomial and
2 Prony terms. The fitted curves match the data to the noise level; mu = 2 C10 and the Prony series
are recovered closely, the higher C_i0 much less so (they are correlated: the table says so).

Run: ``python examples/05_fit_material.py [--out FOLDER]`` (default: a temporary folder). The
CSVs in examples/data/ were made with ``--out examples/data``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from viscera.fitting import FitResult, RelaxationData, fit, predict, read_relaxation_csv, read_uniaxial_csv
from viscera.fitting.homogeneous import uniaxial_nominal_stress
from viscera.materials import LIVER_COEFFICIENTS_PA, LIVER_G, LIVER_TAU_S

SEED = 5
NOISE = 0.01  # standard deviation as a fraction of each curve's RMS stress


def make_data(folder: Path, seed: int = SEED) -> tuple[Path, Path]:
    """Writes liver_uniaxial.csv and liver_relaxation.csv (synthetic, noisy) into ``folder``."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    header = (f"# synthetic data: the paper's liver law (viscera.materials LIVER_*) + {100 * NOISE:g}% Gaussian noise, "
              f"seed {seed}, made by examples/05_fit_material.py")

    lam = np.linspace(0.7, 1.4, 57)
    p = uniaxial_nominal_stress(lam, LIVER_COEFFICIENTS_PA)
    p_noisy = p + NOISE * np.sqrt(np.mean(p**2)) * rng.standard_normal(lam.size)
    uni = folder / "liver_uniaxial.csv"
    uni.write_text(header + "\n# instantaneous response (loaded much faster than tau1)\nstretch,nominal_stress_pa\n"
                   + "".join(f"{a:.6f},{b:.4f}\n" for a, b in zip(lam, p_noisy)))

    t = np.concatenate([np.linspace(0.0, 0.2, 9), np.linspace(0.25, 2.0, 36), np.linspace(2.2, 60.0, 290)])
    ramp = RelaxationData.ramp_hold(t, np.zeros(t.size), 1.2, 0.2)
    s = predict(ramp, LIVER_COEFFICIENTS_PA, LIVER_G, LIVER_TAU_S)
    s_noisy = s + NOISE * np.sqrt(np.mean(s**2)) * rng.standard_normal(t.size)
    rel = folder / "liver_relaxation.csv"
    rel.write_text(header + "\n# ramp to stretch 1.2 over 0.2 s, then held\ntime_s,stretch,nominal_stress_pa\n"
                   + "".join(f"{a:.4f},{b:.6f},{c:.4f}\n" for a, b, c in zip(t, ramp.stretch, s_noisy)))
    return uni, rel


def main(argv: list[str] | None = None) -> FitResult:
    """Makes the CSVs, fits them, prints the table; returns the fit."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the CSV files (default: a temporary folder)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        uni, rel = make_data(folder)
        import warnings

        with warnings.catch_warnings():  # the identifiability note is part of the printed table
            warnings.simplefilter("ignore", UserWarning)
            result = fit(uniaxial=read_uniaxial_csv(uni), relaxation=read_relaxation_csv(rel), n_terms=5, n_prony=2)
    print(result.format())
    truth = [*LIVER_COEFFICIENTS_PA, *LIVER_G, *LIVER_TAU_S]
    print("\nparameter   paper      fitted     inside 95% CI")
    for est, true in zip(result.parameters, truth):
        print(f"{est.name:<10} {true:<10.5g} {est.value:<10.5g} {est.ci_low <= true <= est.ci_high}")
    return result


if __name__ == "__main__":
    main()
