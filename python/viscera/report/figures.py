"""The figures of ``viscera reproduce``, one function per figure of the founding paper.

Every function takes plain arrays in SI units (metres, newtons, seconds), converts to the report's
units (mm, N, s) itself, writes one PNG and returns its path. Figures are built on
``matplotlib.figure.Figure`` without pyplot: no global state, no display, safe in worker threads and
under ``filterwarnings = error``.

=======  ==========================================  ==========================================
figure   function                                    content
=======  ==========================================  ==========================================
2        :func:`creep_curve`                         creep of the loaded node, 1 N held
3        :func:`eigenvalue_spectrum`                 Karhunen-Loeve eigenvalues (log scale)
4, 5     :func:`surface_fields`                      |u| on the boundary surface, side by side
6        :func:`neighbour_creep`                     |u(t)| of the loaded node and ROI neighbours
7        :func:`half_load`                           half load: full vs linear vs interpolated
=======  ==========================================  ==========================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Curve",
    "SurfacePanel",
    "creep_curve",
    "eigenvalue_spectrum",
    "surface_fields",
    "neighbour_creep",
    "half_load",
]

#: Resolution of every PNG [dots per inch]: sharp on screen, ~100-200 kB per figure.
DPI = 130

_MM = 1e3  # m -> mm


@dataclass(frozen=True)
class Curve:
    """One line of a time plot: ``values`` [m] (or dimensionless, as the figure says) at ``times_s``."""

    label: str
    times_s: NDArray[np.float64]
    values: NDArray[np.float64]
    style: str = "-"


@dataclass(frozen=True)
class SurfacePanel:
    """One panel of :func:`surface_fields`: a nodal field ``(n, 3)`` [m] and its title; ``kind``
    ``"displacement"`` (shared |u| colour bar) or ``"error"`` (a difference of two fields, drawn on
    the undeformed surface with its own colour bar |e| [mm])."""

    title: str
    displacement_m: NDArray[np.float64]
    kind: str = "displacement"  # or "error": drawn on its own colour scale, labelled as an error magnitude


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained")


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight", pad_inches=0.05)
    return path


def _finite(name: str, a: NDArray, ndim: int | None = None) -> NDArray[np.float64]:
    a = np.asarray(a, dtype=np.float64)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries: the run that produced it diverged")
    return a


def _check_curve(c: Curve) -> tuple[NDArray, NDArray]:
    t = _finite(f"times of '{c.label}'", c.times_s, 1)
    v = _finite(f"values of '{c.label}'", c.values, 1)
    if t.shape != v.shape:
        raise ValueError(f"curve '{c.label}': {t.size} times but {v.size} values")
    return t, v


def creep_curve(path: str | Path, times_s: NDArray, full_m: NDArray, *, force_n: float, node: int,
                reduced_m: NDArray | None = None, hold_s: float | None = None,
                g_inf: float | None = None, paper_mm: float | None = None) -> Path:
    """Figure 2: the loaded node's displacement magnitude [mm] under a held force, over time [s].

    Args:
        times_s: ``(T,)`` sample times [s].
        full_m: ``(T,)`` |u| of the loaded node in the full viscoelastic model [m].
        force_n: the force magnitude [N] (for the title).
        node: the loaded node's index (for the title).
        reduced_m: ``(T,)`` the reduced model's creep replay at the same times [m], if any.
        hold_s: end of the force plateau [s], marked with a vertical line.
        g_inf: the long-term relaxation modulus fraction; if given, the linear-viscoelastic limit
            ``u(0+) / g_inf`` is drawn as a dashed line (the ratio a small load would approach).
        paper_mm: the paper's displacement under the same force [mm], marked at t = 0+ (its Figure 2).
    """
    curves = [Curve("full model (viscoelastic FEM)", times_s, full_m)]
    if reduced_m is not None:
        curves.append(Curve("reduced model + creep replay", times_s, reduced_m, "--"))
    fig = _figure(6.0, 3.8)
    ax = fig.add_subplot()
    for c in curves:
        t, v = _check_curve(c)
        ax.plot(t, v * _MM, c.style, lw=2, label=c.label)
    t, v = _check_curve(curves[0])
    if g_inf is not None and v.size > 1:
        u0 = v[np.flatnonzero(t > 0)[0]] if np.any(t > 0) else v[0]
        ax.axhline(u0 / g_inf * _MM, color="0.5", ls=":", lw=1,
                   label=f"linear limit $u(0^+)/g_\\infty$ ($g_\\infty$ = {g_inf:.4f})")
    if hold_s is not None:
        ax.axvline(hold_s, color="0.6", lw=1, ls="-.", label=f"force held until {hold_s:g} s")
    if paper_mm is not None:
        ax.plot([0.0], [paper_mm], "s", color="0.35", ms=7, label=f"paper: {paper_mm:g} mm (its CT liver)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|u| of loaded node [mm]")
    ax.set_title(f"Creep under {force_n:g} N at node {node}")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def eigenvalue_spectrum(path: str | Path, spectra: Sequence[tuple[str, NDArray, int]],
                        paper: Sequence[float] | None = None, max_modes: int = 16) -> Path:
    """Figure 3: Karhunen-Loeve eigenvalues of ``C = Q^T Q / N``, each spectrum divided by its
    largest eigenvalue, on a log scale (the paper gives no unit, so shapes are compared).

    Args:
        spectra: one ``(label, eigenvalues [m^2] descending, retained modes K)`` per snapshot set;
            the retained modes are drawn filled, the rest hollow, and the three largest
            eigenvalues of the first set are annotated in mm^2 (the paper quotes those).
        paper: the paper's eigenvalues (8e5, 352, 0.21), drawn beside ours as grey squares.
        max_modes: only the first ``max_modes`` eigenvalues of each spectrum are drawn (the
            leading decay is what the paper quotes).
    """
    if not spectra:
        raise ValueError("eigenvalue_spectrum needs at least one spectrum")
    fig = _figure(6.0, 3.8)
    ax = fig.add_subplot()
    for s, (label, eigenvalues_m2, n_modes) in enumerate(spectra):
        lam = _finite(f"eigenvalues of '{label}'", eigenvalues_m2, 1) * _MM**2
        if lam.size == 0:
            raise ValueError(f"'{label}' has no eigenvalues to plot")
        if not 1 <= n_modes <= lam.size:
            raise ValueError(f"'{label}': n_modes = {n_modes} must be in [1, {lam.size}] (the number of eigenvalues)")
        lam = np.maximum(lam, np.finfo(float).tiny)  # a log axis cannot show round-off zeros
        raw = lam
        lam = lam[:max_modes] / lam[0]
        n_modes = min(n_modes, lam.size)
        k = np.arange(1, lam.size + 1)
        colour = f"C{s % 10}"
        ax.semilogy(k, lam, "-", color=colour, alpha=0.6)
        ax.semilogy(k[:n_modes], lam[:n_modes], "o", ms=6, color=colour, label=f"{label}, K = {n_modes}")
        if n_modes < lam.size:
            ax.semilogy(k[n_modes:], lam[n_modes:], "o", ms=5, mfc="none", color=colour)
        if s == 0:
            for i in range(min(3, lam.size)):
                ax.annotate(f"{raw[i]:.3g} mm$^2$", (k[i], lam[i]), textcoords="offset points", xytext=(6, 4),
                            fontsize=8)
    if paper is not None and len(paper) > 0:
        pv = _finite("paper eigenvalues", np.asarray(paper, dtype=float), 1)
        kp = np.arange(1, pv.size + 1)
        ax.semilogy(kp, pv / pv[0], "s--", color="0.4", ms=9, mfc="none", mew=1.5,
                    label="paper (" + ", ".join(f"{v:.3g}" for v in pv) + ")")
    ax.set_xlabel("mode k")
    ax.set_ylabel(r"$\lambda_k / \lambda_1$")
    ax.set_title("Karhunen-Loeve eigenvalue spectrum")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _box_aspect(ax, pts: NDArray, zoom: float = 1.25) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo).max()
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0), zoom=zoom)


def surface_fields(path: str | Path, points_m: NDArray, triangles: NDArray, panels: Sequence[SurfacePanel], *,
                   title: str, loaded_node: int | None = None, force_m: NDArray | None = None,
                   view: tuple[float, float] = (28.0, -60.0), deformation_scale: float = 1.0,
                   vmax_mm: float | None = None, focus_node: int | None = None, focus_radius_m: float = 0.06) -> Path:
    """Figures 4 and 5: |u| [mm] on the boundary surface, several fields side by side.

    Displacement panels are drawn on the deformed surface (``x + deformation_scale * u``) from the
    same view, with one colour scale (0 to the largest |u| of those panels, or ``vmax_mm``) and one
    colour bar |u| [mm]. Error panels (``kind="error"``) are drawn on the undeformed surface with
    their own scale and colour bar |e| [mm], so that an error is never read as a displacement.
    Each panel is cropped to the organ (or, with ``focus_node``, to the surface within
    ``focus_radius_m`` of that node) and the figure is cropped to its content.

    Args:
        points_m: ``(n, 3)`` reference node coordinates [m].
        triangles: ``(f, 3)`` boundary triangles (node indices).
        panels: the fields to show, left to right.
        title: the figure title.
        loaded_node: marked with a black dot, and the force direction with an arrow.
        force_m: ``(3,)`` the force vector [N] at ``loaded_node`` (only its direction is drawn).
        view: (elevation, azimuth) [degrees] of the camera.
        deformation_scale: displacement magnification of the drawn geometry (1 = true scale).
        vmax_mm: upper end of the displacement colour scale [mm]; default the largest |u| of the
            displacement panels.
        focus_node: crop every panel to the triangles within ``focus_radius_m`` [m] of this node.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    x = _finite("points", points_m, 2)
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 3 or tri.size == 0:
        raise ValueError(f"triangles must have shape (f, 3) with f > 0, got {tri.shape}")
    if tri.min() < 0 or tri.max() >= x.shape[0]:
        raise ValueError(f"triangles refer to nodes outside 0..{x.shape[0] - 1}")
    if not panels:
        raise ValueError("surface_fields needs at least one panel")
    fields = []
    for p in panels:
        if p.kind not in ("displacement", "error"):
            raise ValueError(f"panel '{p.title}': kind {p.kind!r} must be 'displacement' or 'error'")
        u = _finite(f"field of panel '{p.title}'", p.displacement_m, 2)
        if u.shape != x.shape:
            raise ValueError(f"panel '{p.title}': displacement shape {u.shape} != points shape {x.shape}")
        fields.append(u)
    if focus_node is not None:
        near = np.linalg.norm(x[tri].mean(axis=1) - x[int(focus_node)], axis=1) <= focus_radius_m
        if near.any():
            tri = tri[near]
    mags = [np.linalg.norm(u, axis=1) * _MM for u in fields]
    surf = np.unique(tri)
    disp = [m for p, m in zip(panels, mags) if p.kind == "displacement"]
    errs = [m for p, m in zip(panels, mags) if p.kind == "error"]
    top = vmax_mm if vmax_mm is not None else max([float(m[surf].max()) for m in disp] or [1.0])
    norm = Normalize(0.0, top if top > 0 else 1.0)
    etop = max([float(m[surf].max()) for m in errs] or [1.0])
    enorm = Normalize(0.0, etop if etop > 0 else 1.0)
    cmap, ecmap = colormaps["viridis"], colormaps["magma"]

    fig = _figure(5.6 * len(panels) + 1.2, 5.6)
    axes, eaxes = [], []
    for i, (p, u, m) in enumerate(zip(panels, fields, mags)):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        is_err = p.kind == "error"
        y = x if is_err else x + deformation_scale * u
        face_mag = m[tri].mean(axis=1)
        colours = (ecmap(enorm(face_mag)) if is_err else cmap(norm(face_mag)))
        poly = Poly3DCollection(y[tri], facecolors=colours, edgecolors=(0, 0, 0, 0.08), linewidths=0.2)
        ax.add_collection3d(poly)
        _box_aspect(ax, y[surf], zoom=1.45)
        ax.view_init(elev=view[0], azim=view[1])
        ax.set_axis_off()
        label = "max |e|" if is_err else "max |u|"
        ax.set_title(f"{p.title}\n{label} = {m[surf].max():.3g} mm", fontsize=12)
        if loaded_node is not None:
            q = y[loaded_node]
            ax.scatter([q[0]], [q[1]], [q[2]], color="k", s=18, depthshade=False)
            if force_m is not None and np.linalg.norm(force_m) > 0 and not is_err:
                d = np.asarray(force_m, dtype=float) / np.linalg.norm(force_m)
                span = float((y[surf].max(axis=0) - y[surf].min(axis=0)).max())
                s = q - 0.18 * span * d
                ax.quiver(s[0], s[1], s[2], *(0.16 * span * d), color="r", linewidth=1.5)
        (eaxes if is_err else axes).append(ax)
    fig.suptitle(title, fontsize=12)
    if axes:
        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, shrink=0.7, label="|u| [mm]")
    if eaxes:
        fig.colorbar(ScalarMappable(norm=enorm, cmap=ecmap), ax=eaxes, shrink=0.7,
                     label="error magnitude |u_r - u_f| [mm]")
    return _save(fig, path)


def neighbour_creep(path: str | Path, curves: Sequence[Curve], *, ratio_curves: Sequence[Curve] = (),
                    ylabel: str = "|u(t)| [mm]", title: str = "Creep of the loaded node N and its ROI neighbours",
                    reference: float | None = None, reference_label: str = "") -> Path:
    """Figure 6: creep of the loaded node N and its neighbours N1, N2, ...

    Args:
        curves: displacement magnitudes [m] over time, one :class:`Curve` per node and model (the
            paper's Figure 6 shows these); curves that share a label prefix before " (" share a
            colour.
        ratio_curves: optional creep ratios ``u(t)/u(0+)`` (dimensionless) for a second panel.
        reference: a horizontal line on the ratio panel (e.g. ``1 / g_inf``).
    """
    if not curves:
        raise ValueError("neighbour_creep needs at least one curve")
    fig = _figure(11.0 if ratio_curves else 6.4, 4.2)
    axs = fig.subplots(1, 2) if ratio_curves else [fig.add_subplot()]
    colours: dict[str, str] = {}

    def draw(ax, cs, scale):
        for c in cs:
            t, v = _check_curve(c)
            key = c.label.split(" (")[0]
            colour = colours.setdefault(key, f"C{len(colours) % 10}")
            ax.plot(t, v * scale, c.style, color=colour, lw=1.6, label=c.label)
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)

    draw(axs[0], curves, _MM)
    axs[0].set_ylabel(ylabel)
    axs[0].set_ylim(bottom=0.0)
    axs[0].set_title(title, fontsize=10)
    axs[0].legend(fontsize=7, ncol=2, loc="lower right")
    if ratio_curves:
        draw(axs[1], ratio_curves, 1.0)
        if reference is not None:
            axs[1].axhline(reference, color="0.5", ls=":", lw=1, label=reference_label or f"{reference:.3g}")
        axs[1].set_ylabel("|u(t)| / |u(0+)|")
        axs[1].set_title("creep ratios", fontsize=10)
        axs[1].legend(fontsize=7, ncol=2, loc="lower right")
    return _save(fig, path)


def half_load(path: str | Path, curves: Sequence[Curve], *, force_n: float, unit_force_n: float,
              bars: dict[str, float], bars_label: str = "|u| [mm]",
              paper_bars: dict[str, float] | None = None) -> Path:
    """Figure 7: the loaded node under a fraction of the training force.

    Left: |u(t)| [mm] of the full viscoelastic model and of the reduced model's estimates (linear
    scaling of the unit-force response, interpolation between stored load levels). Right: bars of
    ``bars`` (label -> |u| [m]), e.g. the elastic values at t = 0+ as in the paper's
    5.28 / 2.7 / 2.25 / 2.1 mm comparison; ``paper_bars`` (same form) are drawn in grey beside
    them, the paper's values of the same quantities in the same order.
    """
    if not curves:
        raise ValueError("half_load needs at least one curve")
    if not bars:
        raise ValueError("half_load needs the values for the bar chart")
    fig = _figure(9.0, 3.8)
    ax, bx = fig.subplots(1, 2, width_ratios=(1.5, 1.0))
    for i, c in enumerate(curves):
        t, v = _check_curve(c)
        ax.plot(t, v * _MM, c.style, color=f"C{i}", lw=1.8, label=c.label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|u| of loaded node [mm]")
    ax.set_title(f"{force_n:g} N (training force {unit_force_n:g} N)", fontsize=10)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    labels = list(bars)
    vals = _finite("bar values", np.array([bars[k] for k in labels], dtype=float), 1)
    pos = np.arange(len(labels))
    width = 0.4 if paper_bars else 0.8
    groups = [(vals, pos - (width / 2 if paper_bars else 0.0), [f"C{(i + 3) % 10}" for i in range(len(labels))],
               "ours")]
    if paper_bars:
        pv = _finite("paper bar values", np.array(list(paper_bars.values()), dtype=float), 1)
        if pv.size != vals.size:
            raise ValueError(f"{pv.size} paper bars for {vals.size} bars of ours: give the same quantities")
        groups.append((pv, pos + width / 2, ["0.65"] * pv.size, "paper"))
    for v_, x_, col, lab in groups:
        rects = bx.bar(x_, v_ * _MM, width=width, color=col, label=lab)
        for b, v in zip(rects, v_):
            bx.annotate(f"{v * _MM:.3g}", (b.get_x() + b.get_width() / 2, b.get_height()), ha="center",
                        va="bottom", fontsize=7)
    if paper_bars:
        bx.legend(fontsize=7)
    bx.set_xticks(pos, labels, rotation=25, ha="right", fontsize=7)
    bx.set_ylabel(bars_label)
    bx.grid(True, axis="y", alpha=0.3)
    return _save(fig, path)
