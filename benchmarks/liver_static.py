"""Speed benchmark: static sag of a liver under its own weight, viscera against peer solvers.

Problem
-------
The liver-shaped mesh of :mod:`liver_mesh` (``liver_like_mesh()``: 4385 nodes, 21049 linear
tetrahedra, about 0.20 m x 0.15 m x 0.10 m, 1.3 litres), all three displacement components fixed
on one region (``fixed_region(points)``: the 285 nodes of a 2 cm cap at the right-lobe end,
x min), loaded by its own weight along -z.  Material: the compressible neo-Hookean solid

    W(F) = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2,     I1 = F : F,  J = det F,

with E = 5000 Pa and nu = 0.3 (mu = E / (2 (1 + nu)) = 1923.08 Pa,
lambda = E nu / ((1 + nu)(1 - 2 nu)) = 2884.62 Pa); dead body force rho g per reference volume,
rho = 1000 kg/m^3, g = 9.81 m/s^2 (the consistent P1 load, V_e rho g / 4 per node).  Total
Lagrangian P1 tetrahedra (viscera ``element="tet4"``, one-point rule, exact for P1), quasi-static
equilibrium in 10 equal load increments, each solved by full Newton (tangent reassembled and
refactorised every iteration; no line search).  This is a large-deformation problem: the weight
is 12.97 N and the largest nodal displacement about 24 cm (the table's "max |u|", the largest
Euclidean norm of a nodal displacement).

Solvers
-------
* viscera (this repository): Rust assembly, faer sparse Cholesky (symbolic factorisation reused;
  nested-dissection or AMD ordering, whichever predicts fewer flops).
* scikit-fem 12.0.2 (``peers/skfem_neohookean.py``): vectorised NumPy assembly, SuperLU.
* SfePy 2026.3 (``peers/sfepy_neohookean.py``): updated-Lagrangian user-function term with the
  exact push-forward (same discrete equations for P1), SuperLU; only if installed
  (``requirements/bench.txt``, installed by ``make bench``), otherwise "SfePy: not installed".

Convergence criterion
---------------------
The peers stop a load step when ||R_free||_2 <= tol ||F_ext,free(full load)||_2.  viscera's own
test is relative to max(||f_ext||, ||f_int||) over all dofs of the current step (reactions
included), a different reference.  With ``--criterion peer`` (default) viscera is given the
peers' test exactly: ``rtol=1e-14`` (its minimum, adding ~1e-14 N) and
``atol = tol ||F_ext,free(full load)||_2``.  With ``--criterion native`` viscera uses
``rtol=tol``.  Both use ``--tol`` (default 1e-10).  Newton iterations (= linear solves) per step
are reported for every solver, and all residual histories are written to the JSON, normalised
the same way (||R_free|| / ||F_ext,free(full load)||).

Checks
------
The displacement fields of the peers are compared with viscera's: relative L2 difference
||u_peer - u_viscera|| / ||u_viscera|| over all nodes, and the largest nodal difference [mm].  PASS
if the relative L2 difference is <= 1e-6; the exit code is 1 if any check FAILs (2 if a peer
that is installed raised an error).  As a cross-check, the residual of every solution is also
evaluated with viscera's assembly (``Model.assemble``) and an independent NumPy load vector.

Timings
-------
Wall-clock seconds (``time.perf_counter``).  viscera: model build (``Mesh`` + ``Model``) and
solve (``Solver.static``) timed separately on a fresh Model/State/Solver in each of ``--repeats``
runs; assembly / factorisation / linear-solve split from ``Solver.timings``.  Peers: their own
timers (setup, assembly, factorisation + solve, total), ``--peer-repeats`` runs each.  The table
shows medians.  The machine may be shared: the load average before and after is recorded, and
the numbers are only indicative of the machine state at the time of the run.  The mesh is built
once, outside all timings.

Usage::

    .venv/bin/python benchmarks/liver_static.py [--repeats 5] [--peer-repeats 1]
        [--peers skfem,sfepy | none] [--steps 10] [--out benchmarks/results/liver_static.json]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import hashlib
import importlib
import inspect
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from liver_mesh import fixed_region, liver_like_mesh  # noqa: E402

import viscera as vc  # noqa: E402

#: the benchmark mesh's default grid spacing [m] (4385 nodes, 21049 tets)
DEFAULT_H: float = inspect.signature(liver_like_mesh).parameters["h"].default

# Problem data (SI units).
YOUNG = 5000.0  # Pa
POISSON = 0.3
RHO = 1000.0  # kg/m^3
GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s^2
MU = YOUNG / (2.0 * (1.0 + POISSON))
LAM = YOUNG * POISSON / ((1.0 + POISSON) * (1.0 - 2.0 * POISSON))

#: pass/fail limit of the relative L2 displacement difference to viscera
REL_L2_LIMIT = 1e-6

PEERS = ("skfem", "sfepy")
#: the numeric Cholesky threads viscera runs with (``VISCERA_FACTOR_THREADS``; default unset =
#: sequential or faer's parallel path, whichever measures faster, re-measured as the load
#: changes): see ``docs/performance.md``; the fill-reducing ordering is reported per run
_FACTOR_THREADS = os.environ.get("VISCERA_FACTOR_THREADS", "").strip()
FACTORISATION = ("threads by measurement (faer Par::Seq or parallel supernodal)" if _FACTOR_THREADS == ""
                 else "sequential (faer Par::Seq)" if _FACTOR_THREADS == "1"
                 else f"faer parallel supernodal, VISCERA_FACTOR_THREADS={_FACTOR_THREADS}")

PEER_LABEL = {"viscera": "viscera", "viscera_factor_each": "viscera, factor/it",
              "skfem": "scikit-fem", "sfepy": "SfePy"}


# --------------------------------------------------------------------------------------------
# small helpers


def log(msg: str) -> None:
    print(msg, flush=True)


def median(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def jsonable(x: Any) -> Any:
    """Recursively convert NumPy scalars/arrays (and tuples) for json.dump."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _cmd(args: list[str]) -> str | None:
    try:
        out = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    return str(getattr(mod, "__version__", "unknown"))


def machine_info() -> dict[str, Any]:
    """CPU, memory, versions, git state; the load average is added by the caller."""
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gib = round(int(line.split()[1]) / 2**20, 2)
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    core = vc._core.__file__
    status = _cmd(["git", "status", "--porcelain", "--untracked-files=no"])
    return {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "hostname": platform.node(),
        "platform": platform.platform(),
        "cpu_model": cpu,
        "nproc": os.cpu_count(),
        "nproc_usable": usable,
        "mem_total_gib": mem_gib,
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "scikit_fem": _version("skfem"),
        "sfepy": _version("sfepy"),
        "viscera": vc.__version__,
        "viscera_extension": core,
        "viscera_extension_mtime_utc": _dt.datetime.fromtimestamp(
            os.path.getmtime(core), _dt.timezone.utc).isoformat(timespec="seconds"),
        "viscera_extension_sha256": hashlib.sha256(Path(core).read_bytes()).hexdigest(),
        "git_commit": _cmd(["git", "rev-parse", "HEAD"]),
        "git_dirty": bool(status) if status is not None else None,
        "git_modified": status.splitlines() if status else [],
        "thread_env": {k: os.environ[k] for k in
                       ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                        "MKL_NUM_THREADS", "VISCERA_FACTOR_THREADS", "VISCERA_ASSEMBLY_PARALLEL",
                        "VISCERA_ORDERING")
                       if k in os.environ},
        "factorisation": FACTORISATION,
    }


def consistent_load(points: np.ndarray, tets: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Nodal loads [n, 3] of the dead body force b [N/m^3]: V_e b / 4 to each node (exact, P1)."""
    p = points[tets]
    vol = np.linalg.det(p[:, 1:] - p[:, :1]) / 6.0
    f = np.zeros_like(points)
    for k in range(4):
        np.add.at(f, tets[:, k], (vol / 4.0)[:, None] * b[None, :])
    return f


class Problem:
    """Mesh, boundary conditions and derived reference quantities, built once."""

    def __init__(self, h: float) -> None:
        self.h = h
        t0 = time.perf_counter()
        self.points, self.tets = liver_like_mesh(h=h)
        self.mesh_seconds = time.perf_counter() - t0
        self.fixed_mask = fixed_region(self.points)
        self.fixed = np.flatnonzero(self.fixed_mask)
        self.body_force = RHO * GRAVITY
        self.f_ext = consistent_load(self.points, self.tets, self.body_force)
        self.free_mask = ~self.fixed_mask
        #: ||F_ext,free(full load)||_2 [N], the peers' residual reference
        self.f_ref = float(np.linalg.norm(self.f_ext[self.free_mask]))
        self._check_model: Any = None

    def describe(self) -> dict[str, Any]:
        return {
            "mesh": f"liver_like_mesh(h={self.h:g}) (default h: {self.h == DEFAULT_H})",
            "n_nodes": len(self.points), "n_tets": len(self.tets),
            "n_fixed_nodes": int(self.fixed.size), "n_dofs": 3 * len(self.points),
            "n_free_dofs": 3 * int(self.free_mask.sum()),
            "mesh_build_seconds": self.mesh_seconds,
            "material": "compressible neo-Hookean W = mu/2 (I1-3) - mu ln J + lam/2 (ln J)^2",
            "young_pa": YOUNG, "poisson": POISSON, "mu_pa": MU, "lambda_pa": LAM,
            "rho_kg_m3": RHO, "gravity_m_s2": GRAVITY.tolist(),
            "total_weight_n": float(-self.f_ext[:, 2].sum()),
            "f_ext_free_norm_n": self.f_ref,
        }

    def residual_check(self, u: np.ndarray) -> float:
        """||f_int(u) - f_ext||_free / ||F_ext,free||, f_int from viscera's assembly."""
        if self._check_model is None:
            self._check_model = build_viscera_model(self)
        fi = np.asarray(self._check_model.assemble(u, tangent=False)["internal_force"])
        r = (fi - self.f_ext)[self.free_mask]
        return float(np.linalg.norm(r)) / self.f_ref


# --------------------------------------------------------------------------------------------
# viscera


def viscera_material() -> Any:
    return vc.Material.neo_hookean_from_young_poisson(YOUNG, POISSON)


def build_viscera_model(pb: Problem) -> Any:
    return vc.Model(vc.Mesh(pb.points, pb.tets), viscera_material(), element="tet4",
                    fixed=pb.fixed.tolist(),
                    loads=[vc.Load.gravity(RHO, GRAVITY.tolist())])


def viscera_solver_kwargs(args: argparse.Namespace, pb: Problem) -> dict[str, Any]:
    if args.criterion == "peer":
        return {"rtol": 1e-14, "atol": args.tol * pb.f_ref, "line_search": args.line_search,
                "max_iterations": args.max_iter}
    return {"rtol": args.tol, "atol": 0.0, "line_search": args.line_search,
            "max_iterations": args.max_iter}


def run_viscera(pb: Problem, args: argparse.Namespace, reuse_factor: bool = True) -> tuple[list[dict], np.ndarray]:
    """``--repeats`` solves from scratch; ``reuse_factor=False`` is the like-for-like mode (an f64
    Cholesky factorisation of every tangent, as the peers' direct solves)."""
    kw = dict(viscera_solver_kwargs(args, pb), reuse_factor=reuse_factor)
    runs: list[dict[str, Any]] = []
    u_first = u = None
    for i in range(args.repeats):
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        model = build_viscera_model(pb)
        t1 = time.perf_counter()
        state = model.new_state()
        solver = vc.Solver(**kw)
        steps = solver.static(model, state, n_steps=args.steps)
        t2 = time.perf_counter()
        u = np.asarray(state.displacement)
        tim = dict(solver.timings)
        tim.update(solver.factor_info)
        iters = [int(s["iterations"]) for s in steps]
        rec = {
            "build": t1 - t0, "solve": t2 - t1, "total": t2 - t0,
            "assembly": tim["assembly"], "factorisation": tim["factorisation"],
            "linear_solve": tim["solve"], "factor_solve": tim["factorisation"] + tim["solve"],
            "factorisations": tim["factorisations"], "lu_fallbacks": tim["lu_fallbacks"],
            "assembly_passes": tim["assembly_passes"],
            "assembly_parallel_passes": tim["assembly_parallel_passes"],
            "ordering": tim["ordering"], "factor_entries": tim["factor_entries"],
            "factor_flops": tim["factor_flops"],
            "iterations": iters,
            "residuals": [[float(r) / pb.f_ref for r in s["residuals"]] for s in steps],
            "max_u_mm": 1e3 * float(np.linalg.norm(u, axis=1).max()),
            "loadavg_before": load0,
        }
        if u_first is None:
            u_first = u.copy()
        rec["max_diff_to_run0_mm"] = 1e3 * float(np.linalg.norm(u - u_first, axis=1).max())
        runs.append(rec)
        log(f"  viscera{'' if reuse_factor else ' (factor per iteration)'} run {i + 1}/{args.repeats}: build {rec['build']:.3f} s, "
            f"solve {rec['solve']:.3f} s (assembly {rec['assembly']:.2f}, factorisation "
            f"{rec['factorisation']:.2f}, solve {rec['linear_solve']:.2f}; "
            f"{tim['factorisations']} factorisations; element passes on several threads: "
            f"{tim['assembly_parallel_passes']}/{tim['assembly_passes']}), its/step {_its(iters)}, "
            f"max |u| {rec['max_u_mm']:.3f} mm")
    assert u is not None
    return runs, u


def _its(iters: list[int]) -> str:
    return " ".join(str(i) for i in iters) + f" (sum {sum(iters)})"


# --------------------------------------------------------------------------------------------
# peers, with per-step progress lines


class StepPrinter:
    """Prints one line per completed load step of a peer run."""

    def __init__(self, label: str, n_steps: int, f_ref: float) -> None:
        self.label, self.n_steps, self.f_ref = label, n_steps, f_ref
        self.t0 = time.perf_counter()
        self.done = 0

    def step(self, k: int, iterations: int | None, rel_residual: float | None) -> None:
        its = "?" if iterations is None else str(iterations)
        res = "" if rel_residual is None else f", |R|/|F| = {rel_residual:.2e}"
        log(f"    {self.label} step {k}/{self.n_steps}: {its} Newton its{res}, "
            f"{time.perf_counter() - self.t0:.1f} s elapsed")
        self.done = max(self.done, k)

    def catch_up(self, iterations: list[int], residuals: list[list[float]]) -> None:
        """Report the steps recorded in the peer's lists that were not reported yet."""
        for k in range(self.done, min(len(iterations), len(residuals))):
            self.step(k + 1, iterations[k], residuals[k][-1] if residuals[k] else None)


@contextlib.contextmanager
def skfem_progress(printer: StepPrinter):
    """``solve_skfem`` has no step hook: wrap ``skfem.solve`` (which it imports at call time)
    and read the step lists of the calling frame at each linear solve.  Display only."""
    import skfem

    orig = skfem.solve

    def solve(*a, **kw):
        try:
            loc = sys._getframe(1).f_locals
            its, res = loc.get("iterations"), loc.get("residuals")
            if isinstance(its, list) and isinstance(res, list):
                printer.catch_up(its, res)
        except Exception:  # noqa: BLE001 - progress display must never break the run
            pass
        return orig(*a, **kw)

    skfem.solve = solve
    try:
        yield
    finally:
        skfem.solve = orig


@contextlib.contextmanager
def sfepy_progress(printer: StepPrinter):
    """Wrap ``Problem.solve`` so that the step hook of ``solve_sfepy`` also prints a line."""
    from sfepy.discrete import Problem as SfProblem

    orig = SfProblem.solve

    def solve(self, *a, step_hook=None, **kw):
        def hook(problem, ts, variables):
            out = step_hook(problem, ts, variables) if step_hook is not None else None
            if ts.step > 0:
                n_iter = err = None
                try:
                    st = problem.get_solver().nls.status
                    n_iter, err = int(st.n_iter), float(st.err) / printer.f_ref
                except Exception:  # noqa: BLE001 - display only
                    pass
                printer.step(int(ts.step), n_iter, err)
            return out

        return orig(self, *a, step_hook=hook, **kw)

    SfProblem.solve = solve
    try:
        yield
    finally:
        SfProblem.solve = orig


def peer_available(name: str) -> str | None:
    """None if the peer can run, else the reason."""
    if name == "skfem":
        return None if _version("skfem") else "not installed"
    if name == "sfepy":
        from peers.sfepy_neohookean import sfepy_available

        if not sfepy_available():
            return "not installed"
        # Import SfePy's term modules now, outside the timings, and without the console noise
        # of its optional back-ends ("install jax and jaxlib to use terms_jax.py!").
        try:
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                importlib.import_module("sfepy.discrete")
                importlib.import_module("sfepy.terms")
        except Exception as exc:  # noqa: BLE001 - a broken install counts as absent
            return f"not installed (import failed: {type(exc).__name__}: {exc})"
        return None
    return "unknown peer"


def run_peer(name: str, pb: Problem, args: argparse.Namespace) -> tuple[list[dict], np.ndarray]:
    if name == "skfem":
        from peers.skfem_neohookean import solve_skfem as fn
        progress: Callable = skfem_progress
    else:
        from peers.sfepy_neohookean import solve_sfepy as fn
        progress = sfepy_progress
    runs: list[dict[str, Any]] = []
    u = None
    for i in range(args.peer_repeats):
        log(f"  {PEER_LABEL[name]} run {i + 1}/{args.peer_repeats} ...")
        load0 = os.getloadavg()
        printer = StepPrinter(PEER_LABEL[name], args.steps, pb.f_ref)
        with progress(printer):
            res = fn(pb.points, pb.tets, MU, LAM, pb.fixed, pb.body_force,
                     n_steps=args.steps, tol=args.tol, max_iter=args.max_iter)
        printer.catch_up(res["iterations"], res["residuals"])
        u = np.asarray(res["u"])
        tim = res["timings"]
        rec = {
            "setup": tim["setup"], "assembly": tim["assembly"], "factor_solve": tim["solve"],
            "total": tim["total"], "cpu_total": tim.get("cpu_total"),
            "iterations": [int(k) for k in res["iterations"]],
            "residuals": [[float(r) for r in s] for s in res["residuals"]],
            "max_u_mm": 1e3 * float(np.linalg.norm(u, axis=1).max()),
            "halvings": res.get("halvings"),
            "criterion": res.get("criterion"), "linear_solver": res.get("linear_solver"),
            "formulation": res.get("formulation", "total Lagrangian"),
            "loadavg_before": load0,
        }
        runs.append(rec)
        log(f"  {PEER_LABEL[name]} run {i + 1}: total {rec['total']:.2f} s (setup "
            f"{rec['setup']:.2f}, assembly {rec['assembly']:.2f}, factor+solve "
            f"{rec['factor_solve']:.2f}), its/step {_its(rec['iterations'])}, "
            f"max |u| {rec['max_u_mm']:.3f} mm")
    assert u is not None
    return runs, u


# --------------------------------------------------------------------------------------------
# comparison, table


def compare(u: np.ndarray, u_ref: np.ndarray) -> dict[str, float]:
    d = u - u_ref
    return {"rel_l2": float(np.linalg.norm(d) / np.linalg.norm(u_ref)),
            "max_nodal_diff_mm": 1e3 * float(np.linalg.norm(d, axis=1).max())}


def summarise(runs: list[dict], keys: list[str]) -> dict[str, float]:
    return {k: median([r[k] for r in runs]) for k in keys}


def fmt_table(rows: list[list[str]], header: list[str]) -> str:
    w = [max(len(header[j]), *(len(r[j]) for r in rows)) for j in range(len(header))]
    line = lambda cells: "  ".join(c.ljust(w[j]) if j == 0 else c.rjust(w[j])  # noqa: E731
                                   for j, c in enumerate(cells))
    return "\n".join(s.rstrip() for s in [line(header), "  ".join("-" * x for x in w),
                                            *(line(r) for r in rows)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="viscera runs (fresh model each)")
    ap.add_argument("--peer-repeats", type=int, default=1, help="runs of each peer")
    ap.add_argument("--peers", default="skfem,sfepy",
                    help="comma-separated subset of skfem,sfepy, or 'none'")
    ap.add_argument("--steps", type=int, default=10, help="equal load increments")
    ap.add_argument("--tol", type=float, default=1e-10, help="relative residual tolerance")
    ap.add_argument("--criterion", choices=("peer", "native"), default="peer",
                    help="viscera's convergence test: the peers' (atol = tol |F_ext,free|) "
                         "or its own (rtol = tol)")
    ap.add_argument("--line-search", action="store_true",
                    help="enable viscera's line search (off: full Newton like the peers)")
    ap.add_argument("--max-iter", type=int, default=30, help="Newton iterations per step")
    ap.add_argument("--mesh-h", type=float, default=DEFAULT_H,
                    help="mesh grid spacing [m] (only for quick tests: changes the problem)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "liver_static.json",
                    help="JSON output file")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.peer_repeats < 1 or args.steps < 1:
        ap.error("--repeats, --peer-repeats and --steps must be at least 1")
    peers = [] if args.peers.strip().lower() == "none" else \
        [p.strip().lower() for p in args.peers.split(",") if p.strip()]
    bad = [p for p in peers if p not in PEERS]
    if bad:
        ap.error(f"unknown peer(s) {bad}; choose from {','.join(PEERS)} or 'none'")

    machine = machine_info()
    machine["loadavg_before"] = os.getloadavg()
    log(f"machine: {machine['cpu_model']}, {machine['nproc']} CPUs "
        f"({machine['nproc_usable']} usable), load average {machine['loadavg_before']}")
    log(f"versions: python {machine['python']}, numpy {machine['numpy']}, scipy "
        f"{machine['scipy']}, viscera {machine['viscera']} (git {machine['git_commit']}"
        f"{', dirty' if machine['git_dirty'] else ''}), scikit-fem {machine['scikit_fem']}, "
        f"sfepy {machine['sfepy']}")

    pb = Problem(args.mesh_h)
    prob = pb.describe()
    log(f"mesh: {prob['n_nodes']} nodes, {prob['n_tets']} tets, {prob['n_fixed_nodes']} fixed "
        f"nodes, {prob['n_free_dofs']} free dofs (built in {pb.mesh_seconds:.2f} s); weight "
        f"{prob['total_weight_n']:.3f} N, |F_ext,free| = {pb.f_ref:.4e} N")
    mat = viscera_material()
    if not (np.isclose(mat.shear_modulus, MU, rtol=1e-12)
            and np.isclose(mat.bulk_modulus, LAM + 2.0 * MU / 3.0, rtol=1e-12)):
        raise SystemExit(f"viscera's Lame parameters differ from the peers': {mat}")
    kw = viscera_solver_kwargs(args, pb)
    kw_s = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in kw.items())
    log(f"criterion: {args.criterion} (viscera Solver({kw_s}); peers |R_free| <= "
        f"{args.tol:g} |F_ext,free|), {args.steps} load steps")

    results: dict[str, Any] = {}
    fields: dict[str, np.ndarray] = {}
    status: dict[str, str] = {}

    log(f"viscera: {args.repeats} runs")
    v_runs, fields["viscera"] = run_viscera(pb, args)
    results["viscera"] = {
        "runs": v_runs,
        "median": summarise(v_runs, ["build", "solve", "total", "assembly", "factorisation",
                                     "linear_solve", "factor_solve"]),
        "solver_kwargs": kw, "element": "tet4",
        "linear_solver": "faer sparse Cholesky (symbolic analysis reused); an earlier f32 factor reused as "
                         "preconditioner of CG while that converges fast, else a new f32 factor refined by CG",
        "formulation": "total Lagrangian",
    }
    status["viscera"] = "ok"

    log(f"viscera, like-for-like (a double-precision factorisation per Newton iteration, no factor "
        f"reuse): {args.repeats} runs")
    l_runs, fields["viscera_factor_each"] = run_viscera(pb, args, reuse_factor=False)
    results["viscera_factor_each"] = {
        "runs": l_runs,
        "median": summarise(l_runs, ["build", "solve", "total", "assembly", "factorisation",
                                     "linear_solve", "factor_solve"]),
        "solver_kwargs": dict(kw, reuse_factor=False), "element": "tet4",
        "linear_solver": "faer sparse Cholesky in f64, factorised at every Newton iteration",
        "formulation": "total Lagrangian",
    }
    status["viscera_factor_each"] = "ok"

    exit_code = 0
    for name in peers:
        why = peer_available(name)
        if why is not None:
            status[name] = why
            log(f"{PEER_LABEL[name]}: {why}")
            continue
        log(f"{PEER_LABEL[name]}: {args.peer_repeats} run(s)")
        try:
            p_runs, fields[name] = run_peer(name, pb, args)
        except Exception as exc:  # noqa: BLE001 - report and carry on with the others
            status[name] = f"failed: {type(exc).__name__}: {exc}"
            log(f"{PEER_LABEL[name]}: {status[name]}")
            exit_code = max(exit_code, 2)
            continue
        status[name] = "ok"
        results[name] = {"runs": p_runs,
                         "median": summarise(p_runs, ["setup", "assembly", "factor_solve",
                                                      "total"])}
    machine["loadavg_after"] = os.getloadavg()

    # Agreement with viscera, residual cross-check in viscera's discretisation.
    checks: dict[str, Any] = {}
    u_v = fields["viscera"]
    for name, u in fields.items():
        res = pb.residual_check(u)
        results[name]["residual_in_viscera_assembly"] = res
        if name == "viscera":
            continue
        c = compare(u, u_v)
        c["passed"] = c["rel_l2"] <= REL_L2_LIMIT
        it_v = results["viscera"]["runs"][-1]["iterations"]
        it_p = results[name]["runs"][-1]["iterations"]
        c["iteration_steps_differing"] = [k + 1 for k, (a, b) in enumerate(zip(it_v, it_p))
                                          if a != b]
        checks[f"{name}_vs_viscera"] = c
    if "skfem" in fields and "sfepy" in fields:
        checks["sfepy_vs_skfem"] = compare(fields["sfepy"], fields["skfem"])

    # Table.
    t_v = results["viscera"]["median"]["total"]
    header = ["solver", "runs", "total s", "build/setup s", "assembly s", "factor+solve s",
              "Newton its/step", "max |u| mm", "peer/viscera"]
    rows = []
    for name in ["viscera", "viscera_factor_each", *peers]:
        label = PEER_LABEL[name]
        if status.get(name) != "ok":
            rows.append([f"{label}: {status.get(name, 'not run')}"] + [""] * (len(header) - 1))
            continue
        r, m = results[name], results[name]["median"]
        last = r["runs"][-1]
        rows.append([
            label, str(len(r["runs"])), f"{m['total']:.3f}",
            f"{m['build' if name.startswith('viscera') else 'setup']:.3f}",
            f"{m['assembly']:.3f}",
            f"{m['factor_solve']:.3f}",
            _its(last["iterations"]),
            f"{last['max_u_mm']:.3f}",
            "1" if name == "viscera" else f"{m['total'] / t_v:.1f}x",
        ])
        if name == "viscera_factor_each":
            rows[-1][-1] = f"{m['total'] / t_v:.2f}x"
    table = fmt_table(rows, header)
    log("")
    log(f"Liver sag under gravity: {prob['n_nodes']} nodes, {prob['n_tets']} tets, tet4, "
        f"{args.steps} load steps, tol {args.tol:g} ({args.criterion} criterion); medians, "
        f"wall seconds")
    log(table)
    m = results["viscera"]["median"]
    log(f"viscera split (median): factorisation {m['factorisation']:.3f} s, linear solve "
        f"{m['linear_solve']:.3f} s, model build {m['build']:.3f} s; run-to-run max |du| "
        f"{max(r['max_diff_to_run0_mm'] for r in v_runs):.2e} mm")
    m2 = results["viscera_factor_each"]["median"]
    log("Linear algebra differs: the peers factorise (SuperLU) at every Newton iteration; viscera reuses "
        "an earlier single-precision Cholesky factor as the preconditioner of conjugate gradients while "
        "that converges fast (each solve still to |r| <= 1e-10 |b|).")
    like = ", ".join(f"{PEER_LABEL[n]} {results[n]['median']['total'] / m2['total']:.1f}x"
                     for n in peers if status.get(n) == "ok")
    log(f"Like-for-like (viscera factorising in f64 at every iteration): {m2['total']:.3f} s"
        + (f"; peers/that: {like}" if like else ""))
    par = [(r["assembly_parallel_passes"], r["assembly_passes"]) for r in v_runs]
    log(f"threads: rayon {os.environ.get('RAYON_NUM_THREADS', 'default')} of {os.cpu_count()} CPUs; element "
        f"passes run on several threads (chosen by measurement, the rest on one): "
        + ", ".join(f"{a}/{b}" for a, b in par))
    orderings = sorted({r["ordering"] for r in v_runs})
    log(f"factorisation: {FACTORISATION}; fill-reducing ordering {', '.join(orderings)} (the fewer predicted "
        f"flops of AMD and nested dissection): {v_runs[0]['factor_entries']:,} factor entries, "
        f"{v_runs[0]['factor_flops']:.3g} flops per factorisation")
    log(f"load average before {tuple(machine['loadavg_before'])}, after "
        f"{tuple(machine['loadavg_after'])}; {machine['nproc']} CPUs")
    log("")
    cross = ", ".join(f"{PEER_LABEL[n]} {results[n]['residual_in_viscera_assembly']:.2e}"
                      for n in fields)
    log(f"Residual of each solution in viscera's assembly, |f_int(u) - f_ext|_free / "
        f"|F_ext,free|: {cross}")
    if not checks:
        log("Agreement check: no peer solution to compare with")
    for key, c in checks.items():
        a, b = key.split("_vs_")
        if "passed" in c:
            verdict = "PASS" if c["passed"] else "FAIL"
            if not c["passed"]:
                exit_code = max(exit_code, 1)
            extra = ""
            if c["iteration_steps_differing"]:
                extra = f"; Newton iterations differ in steps {c['iteration_steps_differing']}"
            log(f"{verdict}: {PEER_LABEL[a]} vs {PEER_LABEL[b]}: rel L2 difference "
                f"{c['rel_l2']:.2e} (limit {REL_L2_LIMIT:g}), max nodal difference "
                f"{c['max_nodal_diff_mm']:.2e} mm{extra}")
        else:
            log(f"info: {PEER_LABEL[a]} vs {PEER_LABEL[b]}: rel L2 difference {c['rel_l2']:.2e}, "
                f"max nodal difference {c['max_nodal_diff_mm']:.2e} mm")

    out = {
        "benchmark": "liver_static",
        "description": __doc__.split("\n")[0],
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "peers_requested": peers,
        "status": status,
        "machine": machine,
        "problem": prob,
        "results": results,
        "checks": checks,
        "rel_l2_limit": REL_L2_LIMIT,
        "table": table,
        "exit_code": exit_code,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(jsonable(out), indent=1) + "\n")
    log(f"wrote {args.out}")
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
