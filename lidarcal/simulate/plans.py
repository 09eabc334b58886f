"""Flight plans, terrains and GNSS/INS error regimes that span real acquisitions.

:func:`span_settings` returns simulation settings (overrides of the ``small`` preset, see
:mod:`.presets`) for a mission built from

- a **plan** (:data:`PLANS`): ``habib`` (Habib et al. 2011 Section 2.2: co-located opposite
  pairs at two heights plus a same-direction pair with lateral offset), ``opposite`` (only
  co-located opposite pairs), ``crossing`` (only crossing lines), ``offset_opposite``
  (laterally offset opposite pairs), ``diagonal`` (an offset opposite pair, a crossing line and
  a diagonal one), ``one_height`` (the Habib plan flown at one height);
- a flying ``height`` (m above ground; the second height of a plan is half of it, at least
  150 m) and a line ``length`` (m);
- a **terrain** (:data:`TERRAINS`): ``buildings`` (flat with buildings), ``hills``, ``forest``;
- a **crab** angle (heading minus track, deg) and a **pitch offset** (deg);
- GNSS/INS errors: first-order Gauss-Markov, ``gnss_sigma_m`` (horizontal, vertical) with
  correlation time ``gnss_tau_s``, ``ins_sigma_arcsec`` (roll/pitch, heading) with ``ins_tau_s``.

Every strip has ``density`` pulses/m^2 (0.5 by default: small missions that still hold the
roof planes the planimetric biases need)
for the robustness matrix (benchmarks/robustness_calibration.py); the scene covers all strips. The presets are unchanged: nothing here is used unless asked for.
"""
from __future__ import annotations

import math

from ..errors import InputError

PLANS = ("habib", "opposite", "crossing", "offset_opposite", "diagonal", "one_height")
TERRAINS = {
    # relief (m), buildings and trees per km^2
    "buildings": (10.0, 250.0, 150.0),
    "hills": (40.0, 60.0, 300.0),
    "forest": (10.0, 60.0, 3000.0),
}


def _lines(plan: str, height: float, length: float, swath_of):
    """(heading_deg, height, lateral offset m, along offset m) of every line of ``plan``."""
    h1 = float(height)
    h2 = max(150.0, 0.5 * h1)
    s1, s2 = swath_of(h1), swath_of(h2)
    if plan == "habib":
        return [(0.0, h1, 0.0), (180.0, h1, 0.0), (0.0, h2, 0.0), (180.0, h2, 0.0),
                (0.0, h2, 0.5 * s2)]
    if plan == "opposite":
        return [(0.0, h1, 0.0), (180.0, h1, 0.0), (0.0, h2, 0.0), (180.0, h2, 0.0)]
    if plan == "crossing":
        return [(0.0, h1, 0.0), (90.0, h1, 0.0), (45.0, h2, 0.0), (135.0, h2, 0.0)]
    if plan == "offset_opposite":
        return [(0.0, h1, -0.25 * s1), (180.0, h1, 0.25 * s1), (0.0, h2, -0.25 * s2),
                (180.0, h2, 0.25 * s2)]
    if plan == "diagonal":
        return [(0.0, h1, -0.25 * s1), (180.0, h1, 0.25 * s1), (90.0, h2, 0.0), (45.0, h1, 0.0)]
    if plan == "one_height":
        return [(0.0, h1, 0.0), (180.0, h1, 0.0), (0.0, h1, 0.5 * s1)]
    raise InputError(f"unknown flight plan {plan!r}; choose from {', '.join(PLANS)}")


def span_settings(plan: str = "habib", height: float = 600.0, length: float = 400.0,
                  terrain: str = "buildings", crab_deg: float = 0.0, pitch_offset_deg: float = 0.0,
                  gnss_sigma_m=(0.02, 0.03), gnss_tau_s: float = 30.0, ins_sigma_arcsec=(5.4, 10.8),
                  ins_tau_s: float = 60.0, density: float = 0.5, speed: float = 60.0,
                  fov_deg: float = 50.0, n_control: int = 12) -> dict:
    """Settings (overrides of the ``small`` preset) of one mission of the span (module docstring).

    Lines are centred on the scene; a line's lateral offset is to the right of heading 0 (east).
    Crab angles alternate in sign between lines (wind from one side, lines flown both ways).
    """
    if terrain not in TERRAINS:
        raise InputError(f"unknown terrain {terrain!r}; choose from {', '.join(TERRAINS)}")
    if not (100.0 <= float(height) <= 6000.0 and 100.0 <= float(length) <= 20_000.0):
        raise InputError("height must be 100-6000 m and length 100-20000 m")
    half = math.radians(fov_deg / 2.0)

    def swath_of(h):
        return 2.0 * h * math.tan(half)

    lines = _lines(plan, height, length, swath_of)
    # the scene: the bounding box of every line's footprint (plus a margin), lines centred
    corners = []
    for hd, h, off in lines:
        k = math.radians(hd)
        d, r = (math.sin(k), math.cos(k)), (math.cos(k), -math.sin(k))
        sgn = 1.0 if hd < 90.0 or hd >= 270.0 else -1.0
        for a in (-0.5 * float(length), 0.5 * float(length)):
            for b in (sgn * off - 0.5 * swath_of(h), sgn * off + 0.5 * swath_of(h)):
                corners.append((a * d[0] + b * r[0], a * d[1] + b * r[1]))
    wx = 2.0 * max(abs(c[0]) for c in corners) + 40.0
    wy = 2.0 * max(abs(c[1]) for c in corners) + 40.0
    cx, cy = wx / 2.0, wy / 2.0
    strips = []
    for i, (hd, h, off) in enumerate(lines):
        k = math.radians(hd)
        right = (math.cos(k), -math.sin(k))     # right of a line flown at grid heading hd
        # the lateral offset is measured to the east for heading 0 (and mirrored for 180)
        sgn = 1.0 if hd < 90.0 or hd >= 270.0 else -1.0
        c = [cx + sgn * off * right[0], cy + sgn * off * right[1]]
        dens = float(density)
        strips.append({"id": i + 1, "center": c, "heading_deg": hd, "length": float(length),
                       "height": float(h), "speed": float(speed), "density": round(dens, 4),
                       "crab_deg": float(crab_deg) * (1.0 if i % 2 == 0 else -1.0)})
    relief, bld, trees = TERRAINS[terrain]
    km2 = wx * wy / 1e6
    gs = (float(gnss_sigma_m[0]), float(gnss_sigma_m[0]), float(gnss_sigma_m[1]))
    rp, hd = (float(v) / 3600.0 for v in ins_sigma_arcsec)
    return {
        "extent": [0.0, 0.0, wx, wy], "relief_m": relief,
        "n_buildings": int(round(bld * km2)), "n_trees": int(round(trees * km2)),
        "n_control": int(n_control), "fov_deg": float(fov_deg),
        "pitch_offset_deg": float(pitch_offset_deg), "crab_deg": 0.0,
        "gnss_sigma_m": list(gs), "gnss_tau_s": float(gnss_tau_s),
        "ins_sigma_deg": [rp, rp, hd], "ins_tau_s": float(ins_tau_s),
        "lead_s": 4.0, "turn_s": 60.0, "extension_m": 30.0, "strips": strips,
    }
