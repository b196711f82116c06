"""Material files and presets: what ``viscera fit`` writes and every other command reads.

A material file is TOML, SI units, with the unit in every key name::

    format = "viscera-material"
    version = 1
    name = "liver"
    density_kg_m3 = 1000.0

    [hyperelastic]
    law = "reduced_polynomial"          # W = sum_i C_i0 (I1 - 3)^i  (+ volumetric part)
    coefficients_pa = [883.8, 1707.9, 1449.9, 2691.8, 1757.5]
    # bulk_modulus_pa = 1.7676e6        # optional: default DEFAULT_BULK_PER_SHEAR (1000) x mu = 2 C10
    volumetric = "simo_taylor"

    [viscoelastic]                      # optional: Fung QLV, G(t) = g_inf + sum_k g_k exp(-t/tau_k)
    g = [0.5054, 0.1485]
    tau_s = [0.5784, 6.8863]

    [fit]                               # optional provenance written by `viscera fit`

``law`` may also be ``"mooney_rivlin"`` (``c10_pa``, ``c01_pa``, ``bulk_modulus_pa``) or
``"neo_hookean"`` (compressible; ``young_pa`` and ``poisson``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import viscera as vc
from viscera.exceptions import MaterialFileError
from viscera.jsonvalue import to_json_value

FORMAT = "viscera-material"
VERSION = 1

#: The founding paper's human liver (C10..C50 in Pa; Prony terms g_k, tau_k in s), read from
#: the core, which owns them (``viscera.LIVER_COEFFICIENTS_PA``, ``viscera.LIVER_PRONY_TERMS``).
LIVER_COEFFICIENTS_PA = tuple(vc.LIVER_COEFFICIENTS_PA)
LIVER_G = tuple(g for g, _ in vc.LIVER_PRONY_TERMS)
LIVER_TAU_S = tuple(tau for _, tau in vc.LIVER_PRONY_TERMS)


@dataclass(frozen=True)
class MaterialSpec:
    """A material as data: the hyperelastic law, its parameters, an optional Prony series.

    Build the engine's objects with :meth:`material` and :meth:`prony`.
    """

    name: str
    law: str
    parameters: dict[str, Any]
    g: tuple[float, ...] = ()
    tau_s: tuple[float, ...] = ()
    density_kg_m3: float = 1000.0
    volumetric: str = "simo_taylor"
    fit: dict[str, Any] = field(default_factory=dict)

    def material(self) -> vc.Material:
        """The engine's hyperelastic law (raises ``viscera.MaterialError`` on invalid values)."""
        p = self.parameters
        try:
            if self.law == "reduced_polynomial":
                return vc.Material.reduced_polynomial(
                    list(p["coefficients_pa"]), kappa=p.get("bulk_modulus_pa"), volumetric=self.volumetric
                )
            if self.law == "mooney_rivlin":
                return vc.Material.mooney_rivlin(
                    p["c10_pa"], p["c01_pa"], p["bulk_modulus_pa"], volumetric=self.volumetric
                )
            if self.law == "neo_hookean":
                return vc.Material.neo_hookean_from_young_poisson(p["young_pa"], p["poisson"])
        except KeyError as e:
            raise MaterialFileError(f"material {self.name!r} ({self.law}) lacks the parameter {e.args[0]!r}") from None
        raise MaterialFileError(
            f"unknown hyperelastic law {self.law!r}; use reduced_polynomial, mooney_rivlin or neo_hookean"
        )

    def prony(self) -> vc.Prony | None:
        """The Prony series, or ``None`` for a purely elastic material."""
        if not self.g:
            return None
        return vc.Prony(list(zip(self.g, self.tau_s)))

    def to_dict(self) -> dict[str, Any]:
        """The TOML document as a dict (the inverse of :func:`from_dict`)."""
        d: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "name": self.name,
            "density_kg_m3": float(self.density_kg_m3),
            "hyperelastic": {"law": self.law, "volumetric": self.volumetric, **to_json_value(self.parameters, drop_none=True)},
        }
        if self.g:
            d["viscoelastic"] = {"g": [float(x) for x in self.g], "tau_s": [float(x) for x in self.tau_s]}
        if self.fit:
            d["fit"] = to_json_value(self.fit, drop_none=True)
        return d

    def save(self, path: str | Path) -> Path:
        """Writes the material file (atomically: a crash leaves the old file or the new one)."""
        import os

        import tomli_w

        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(tomli_w.dumps(self.to_dict()))
        os.replace(tmp, path)
        return path


def _numbers(value: Any, key: str, source: str) -> Any:
    """``value`` (a number or a list of numbers) as floats, or a MaterialFileError naming ``key``."""
    def one(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MaterialFileError(f"{source}: {key} must be a number in SI units, got {v!r} ({type(v).__name__}); "
                                    "write it without quotes, e.g. 883.8")
        return float(v)

    return [one(v) for v in value] if isinstance(value, (list, tuple)) else one(value)


def from_dict(d: dict[str, Any], source: str = "<dict>") -> MaterialSpec:
    """A :class:`MaterialSpec` from a parsed material document; checks format and version."""
    if d.get("format") != FORMAT:
        raise MaterialFileError(f"{source}: not a viscera material file (format = {d.get('format')!r}, expected {FORMAT!r})")
    if d.get("version") != VERSION:
        raise MaterialFileError(f"{source}: material file version {d.get('version')!r}; this viscera reads version {VERSION}")
    hyper = dict(d.get("hyperelastic") or {})
    law = hyper.pop("law", None)
    if law is None:
        raise MaterialFileError(f"{source}: [hyperelastic] needs a 'law'")
    volumetric = hyper.pop("volumetric", "simo_taylor")
    for key, value in hyper.items():
        hyper[key] = _numbers(value, f"[hyperelastic] {key}", source)
    visco = d.get("viscoelastic") or {}
    g = _numbers(list(visco.get("g", ())), "[viscoelastic] g", source)
    tau = _numbers(list(visco.get("tau_s", ())), "[viscoelastic] tau_s", source)
    _numbers(d.get("density_kg_m3", 1000.0), "density_kg_m3", source)
    if len(g) != len(tau):
        raise MaterialFileError(f"{source}: [viscoelastic] has {len(g)} g values but {len(tau)} tau_s values")
    spec = MaterialSpec(
        name=str(d.get("name", Path(source).stem)),
        law=law,
        parameters=hyper,
        g=tuple(float(x) for x in g),
        tau_s=tuple(float(x) for x in tau),
        density_kg_m3=float(d.get("density_kg_m3", 1000.0)),
        volumetric=volumetric,
        fit=dict(d.get("fit") or {}),
    )
    try:  # validate now, with the file named, rather than at first use
        spec.material()
        spec.prony()
    except vc.MaterialError as e:
        raise MaterialFileError(f"{source}: {e}") from None
    if not spec.density_kg_m3 > 0:
        raise MaterialFileError(f"{source}: density_kg_m3 must be positive, got {spec.density_kg_m3}")
    return spec


def load_material(path: str | Path) -> MaterialSpec:
    """Reads a material file (see the module docstring for its format)."""
    from viscera.tomlfile import read_toml

    path = Path(path)
    return from_dict(read_toml(path, "material file", MaterialFileError), str(path))


PRESETS = ("liver", "liver-elastic")


def preset(name: str) -> MaterialSpec:
    """A built-in material: ``"liver"`` (the paper's reduced polynomial and Prony series) or
    ``"liver-elastic"`` (the same without viscoelasticity)."""
    if name == "liver":
        return MaterialSpec("liver", "reduced_polynomial", {"coefficients_pa": list(LIVER_COEFFICIENTS_PA)},
                            g=LIVER_G, tau_s=LIVER_TAU_S)
    if name == "liver-elastic":
        return MaterialSpec("liver-elastic", "reduced_polynomial", {"coefficients_pa": list(LIVER_COEFFICIENTS_PA)})
    raise MaterialFileError(f"unknown material preset {name!r}; built-in presets: {', '.join(PRESETS)}")


def resolve(name_or_path: str | Path) -> MaterialSpec:
    """A preset by name, or else a material file by path."""
    if str(name_or_path) in PRESETS:
        return preset(str(name_or_path))
    return load_material(name_or_path)
