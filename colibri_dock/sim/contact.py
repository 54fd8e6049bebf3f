"""Contact of the instrument with the eye and the trocar in a simulated trial (issue 14).

Everything is computed in the trocar frame (origin at the TEP, +Z the trocar axis out of the
eye; the eye moves rigidly with the trocar, so the globe is fixed there):

* the **globe**: a sphere of ``globe_diameter_mm`` (``configs/trocar_23g.yaml``) centred where
  :func:`colibri_core.eye.T_eye_trocar` puts the eye's origin;
* the **trocar**: solids of revolution about its axis, rectangles in ``(rho, z)``: the hub
  (``rho`` from the lumen radius to the hub radius, ``z`` from ``-hub_height`` to 0, its top face
  is the entry plane), the collar below it and the cannula tube below that;
* the **instrument** (``blender_assets/instrument_dims.py``, a solid of revolution about the tool
  +Z with its tip apex at the tool origin): the fine tip, the taper and the 23G shaft, sampled as
  spheres along its axis.

The **lumen** is free space: an instrument point whose axis lies inside the lumen's radius (at
or below its own radius above the entry plane), or any point below the entry plane once the tip
has entered through the lumen, is *in the lumen*. There, contact with the lumen wall is allowed
(the cannula and the eye give way): it is reported as the **lumen push**, how far the instrument
reaches past the lumen wall (``rho + r - lumen_radius``), and only a push beyond
``max_lumen_push_mm`` is a violation (the insertion is levering the eye, e.g. along a wrong axis).
Anywhere else, any overlap of the instrument with the globe or the trocar is a violation, with
its **penetration depth** (``r - signed distance``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blender_assets.instrument_dims import SHAFT_DIAMETER_MM, TAPER_LENGTH_MM, TIP_DIAMETER_MM, TIP_LENGTH_MM
from colibri_core.schemas import TrocarEyeConfig
from colibri_core.transforms import invert_T

CHECKS = {"globe": "eye_contact", "hub": "trocar_contact", "collar": "trocar_contact",
          "cannula": "trocar_contact", "lumen": "lumen_push"}


def instrument_spheres(shaft_mm: float = 30.0, tip_step_mm: float = 0.025,
                       shaft_step_mm: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Sphere centres (distance ``s`` behind the tip apex, along tool -Z) and radii covering the
    instrument: the fine tip (its hemispherical end included), the taper, ``shaft_mm`` of shaft."""
    rt, rs = TIP_DIAMETER_MM / 2, SHAFT_DIAMETER_MM / 2
    s_tip = np.arange(rt, TIP_LENGTH_MM, tip_step_mm)
    s_taper = np.arange(TIP_LENGTH_MM, TIP_LENGTH_MM + TAPER_LENGTH_MM, tip_step_mm)
    start = TIP_LENGTH_MM + TAPER_LENGTH_MM
    s_shaft = np.linspace(start, shaft_mm, int(np.ceil((shaft_mm - start) / shaft_step_mm)) + 1)
    r_taper = rt + (rs - rt) * (s_taper - TIP_LENGTH_MM) / TAPER_LENGTH_MM
    s = np.concatenate([s_tip, s_taper, s_shaft])
    r = np.concatenate([np.full(s_tip.size, rt), r_taper, np.full(s_shaft.size, rs)])
    return s, r


def segment_sphere_distance(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> float:
    """Smallest distance from ``centre`` to the segment a-b."""
    ab = b - a
    t = np.clip(((centre - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - centre))


def _box_sdf(rho: np.ndarray, z: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    """Signed distance in the ``(rho, z)`` half-plane to the rectangle ``(rho0, rho1, z0, z1)``
    (for a solid of revolution it is the 3D distance)."""
    r0, r1, z0, z1 = box
    qx = np.abs(rho - 0.5 * (r0 + r1)) - 0.5 * (r1 - r0)
    qz = np.abs(z - 0.5 * (z0 + z1)) - 0.5 * (z1 - z0)
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qz, 0.0))
    return outside + np.minimum(np.maximum(qx, qz), 0.0)


@dataclass
class ContactRecord:
    """What a trial's instrument touched (depths in mm; ``None``: never)."""

    max_penetration_mm: float = 0.0          # deepest overlap with the globe or the trocar outside the lumen
    body: str | None = None                  # the body of that deepest overlap
    first_t: float | None = None             # first contact (s after the start) ...
    first_stage: str | None = None           # ... in this planner stage ...
    first_body: str | None = None            # ... with this body
    max_lumen_push_mm: float = 0.0           # deepest reach past the lumen wall while in the lumen
    by_body: dict = field(default_factory=dict)   # body -> deepest overlap
    checks: list = field(default_factory=list)    # violations in the order they happened

    def to_json(self) -> dict:
        return dict(self.__dict__)


class ContactMonitor:
    """``update(t, T_trocar_tool, stage)`` once per cycle; ``record`` is the trial's result.

    ``max_lumen_push_mm``: the lumen push allowed before it counts as a violation;
    ``tolerance_mm``: overlaps up to this are not contacts."""

    def __init__(self, geometry: TrocarEyeConfig, T_eye_trocar: np.ndarray, max_lumen_push_mm: float = 0.5,
                 tolerance_mm: float = 0.0, shaft_mm: float = 30.0) -> None:
        g, eye = geometry.trocar, geometry.eye
        self.lumen_r = 0.5 * g.lumen_diameter_mm
        z_collar, z_cannula = -g.hub_height_mm, -g.hub_height_mm - g.collar_height_mm
        self.z_end = z_cannula - g.cannula_length_mm
        self.cannula_r = 0.5 * g.cannula_outer_diameter_mm
        self.bodies = {
            "hub": (self.lumen_r, 0.5 * g.hub_diameter_mm, z_collar, 0.0),
            "collar": (self.lumen_r, 0.5 * g.collar_diameter_mm, z_cannula, z_collar),
            "cannula": (0.5 * g.cannula_inner_diameter_mm, self.cannula_r, self.z_end, z_cannula),
        }
        self.globe_centre = invert_T(np.asarray(T_eye_trocar, float))[:3, 3]
        self.trocar_centre = np.array([0.0, 0.0, 0.5 * self.z_end])   # a sphere around all of the trocar
        self.trocar_radius = float(np.hypot(0.5 * g.collar_diameter_mm, 0.5 * self.z_end))
        self.globe_r = eye.globe_radius_mm
        self.max_lumen_push_mm = float(max_lumen_push_mm)
        self.tolerance_mm = float(tolerance_mm)
        self.s, self.r = instrument_spheres(shaft_mm)
        self.entered = False
        self._prev_tip: np.ndarray | None = None
        self.record = ContactRecord()

    def _track_entry(self, tip: np.ndarray) -> None:
        """``entered``: the tip crossed the entry plane from above inside the lumen radius and has
        not come back above it."""
        prev, self._prev_tip = self._prev_tip, tip
        if tip[2] > 0.0:
            self.entered = False
        elif prev is not None and prev[2] > 0.0:
            w = prev[2] / (prev[2] - tip[2])
            cross = prev + w * (tip - prev)
            self.entered = float(np.hypot(cross[0], cross[1])) < self.lumen_r

    def _far_from_everything(self, p: np.ndarray, d: np.ndarray) -> bool:
        """The instrument's axis segment keeps a margin from the globe and from a sphere around
        the trocar (the common case while approaching: the per-sphere check is skipped)."""
        a, b = p, p - d * self.s[-1]
        margin = float(self.r.max()) + 0.5
        return (segment_sphere_distance(a, b, self.globe_centre) > self.globe_r + margin
                and segment_sphere_distance(a, b, self.trocar_centre) > self.trocar_radius + margin)

    def depths(self, T_trocar_tool: np.ndarray) -> dict[str, float]:
        """Per body, the deepest overlap of the instrument (``lumen``: the lumen push) at this pose."""
        p, d = T_trocar_tool[:3, 3], T_trocar_tool[:3, 2]
        if self._far_from_everything(p, d):
            return {}
        x = p[None] - self.s[:, None] * d[None]
        rho, z, r = np.hypot(x[:, 0], x[:, 1]), x[:, 2], self.r
        in_lumen = (z <= r) & ((rho < self.lumen_r) | self.entered)
        out: dict[str, float] = {}
        if in_lumen.any():
            rl, zl, sl = rho[in_lumen], z[in_lumen], r[in_lumen]
            # below the entry plane: past the lumen wall; above it: into the rim (or the top face)
            push = np.where(zl <= 0.0, rl + sl - self.lumen_r, sl - np.hypot(np.maximum(self.lumen_r - rl, 0.0), zl))
            out["lumen"] = float(np.max(push))
        free = ~in_lumen
        for name, box in self.bodies.items():
            pen = r[free] - _box_sdf(rho[free], z[free], box)
            if pen.size:
                out[name] = float(pen.max())
        in_hole = (rho < self.cannula_r) & (z >= self.z_end)   # where the trocar, not tissue, is
        tissue = free & ~in_hole
        if tissue.any():
            out["globe"] = float(np.max(r[tissue] + self.globe_r - np.linalg.norm(x[tissue] - self.globe_centre,
                                                                                  axis=1)))
        return out

    def update(self, t: float, T_trocar_tool: np.ndarray, stage: str) -> list[str]:
        """Check one pose; returns the checks violated for the first time (eye_contact,
        trocar_contact, lumen_push)."""
        T = np.asarray(T_trocar_tool, float)
        self._track_entry(T[:3, 3].copy())
        rec, new = self.record, []
        for body, depth in self.depths(T).items():
            if body == "lumen":
                rec.max_lumen_push_mm = max(rec.max_lumen_push_mm, depth)
                hit = depth > self.max_lumen_push_mm
            else:
                hit = depth > self.tolerance_mm
            if not hit:
                continue
            rec.by_body[body] = max(rec.by_body.get(body, 0.0), depth)
            if body != "lumen" and depth > rec.max_penetration_mm:
                rec.max_penetration_mm, rec.body = depth, body
            if rec.first_t is None:
                rec.first_t, rec.first_stage, rec.first_body = float(t), stage, body
            if CHECKS[body] not in rec.checks:
                rec.checks.append(CHECKS[body])
                new.append(CHECKS[body])
        return new

    def clear_at(self, T_trocar_tool: np.ndarray) -> bool:
        """True when the instrument at this pose touches nothing (the lumen push aside)."""
        saved = self.entered
        self.entered = False
        try:
            return all(v <= self.tolerance_mm for k, v in self.depths(np.asarray(T_trocar_tool, float)).items()
                       if k != "lumen")
        finally:
            self.entered = saved
