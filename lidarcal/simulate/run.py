"""The simulation itself: true physics with the true parameters, points stored as the system
computes them with the nominal ones.

Bias convention (docs/conventions.md Section 2, Habib Eq. 5-7): the system uses parameters
``x_used = x_true + delta``. The nominal (used) values are: boresight zero, lever arm
``lever_arm_m``, range correction zero, mirror scale 1. So the *true* sensor has

- lever arm ``lever_arm_m - (dX, dY, dZ)`` (laser frame: lateral-right, along-track, up);
- boresight rotated by ``-(dw, dphi, dk)`` about (lateral, along-track, up) axes, i.e. NGA
  M_PLA angles (roll, pitch, yaw) = ``(-dphi, -dw, +dk)`` (platform x forward, y right,
  z down: roll is about along-track, pitch about lateral, yaw about *down*);
- ranges that read ``dr`` too long (``r_obs = R_true + dr``);
- a mirror whose true angle is ``encoder / (1 + dS)`` (the used angle is ``(1 + dS)`` times
  the true one).

Each pulse is cast with the true trajectory, attitude and sensor (NGA Eq. 3 in the
local-level map frame, :func:`lidarcal.sensor.pointscanner.forward_local`); the stored point
is NGA Eq. 3 again with the observations (noisy range, encoder angle, recorded GNSS/INS
trajectory) and the nominal parameters.
"""
from __future__ import annotations

import datetime as _dt
import logging
import math

import numpy as np

from ..errors import InputError
from ..progress import sub_progress, tick
from ..sensor.pointscanner import Mounting
from . import raycast
from . import scene as sc
from .flight import make_line
from .forward import beam_and_origin, forward_points
from .presets import ARCSEC, DEFAULT_BIASES, ZERO_BIASES, expand_strip, preset

log = logging.getLogger(__name__)

BIAS_NAMES = ("dX", "dY", "dZ", "dw", "dphi", "dk", "dr", "dS")
_LEAP = [(_dt.datetime(2009, 1, 1), 15), (_dt.datetime(2012, 7, 1), 16), (_dt.datetime(2015, 7, 1), 17),
         (_dt.datetime(2017, 1, 1), 18)]

#: overrides that switch off every random error and the motion wander (for exact checks)
NOISE_FREE = {
    "attitude_wander_deg": [0.0, 0.0, 0.0], "path_wander_m": [0.0, 0.0],
    "gnss_sigma_m": [0.0, 0.0, 0.0], "ins_sigma_deg": [0.0, 0.0, 0.0],
    "range_sigma_m": 0.0, "footprint_range_jitter": 0.0, "intensity_noise": 0.0,
    "control_sigma_m": 0.0,
}


def gps_adjusted_time(utc_iso: str) -> float:
    """Adjusted standard GPS time (GPS seconds - 1e9) of a UTC instant (ISO 8601)."""
    utc = _dt.datetime.fromisoformat(utc_iso)
    leap = 14
    for when, n in _LEAP:
        if utc >= when:
            leap = n
    return (utc - _dt.datetime(1980, 1, 6)).total_seconds() + leap - 1e9


def resolve_settings(name: str, overrides=None) -> dict:
    """Preset ``name`` with ``overrides`` applied (unknown keys refused)."""
    if name not in ("bcit", "small"):
        raise InputError(f"unknown preset {name!r}; use 'bcit' or 'small'")
    s = preset(name)
    for key, value in (overrides or {}).items():
        if key not in s:
            raise InputError(f"unknown simulation setting {key!r}; known settings: {', '.join(sorted(s))}")
        s[key] = value
    s["strips"] = [expand_strip(sp, s) for sp in s["strips"]]
    ids = [sp["id"] for sp in s["strips"]]
    if len(set(ids)) != len(ids) or min(ids) < 1:
        raise InputError("strip ids must be distinct positive integers (they become point source ids)")
    return s


def resolve_biases(biases) -> dict:
    """Bias dict from None (preset defaults), 'zero', a dict or a JSON text/file."""
    import json
    from pathlib import Path

    if biases is None:
        return dict(DEFAULT_BIASES)
    if isinstance(biases, str):
        text = biases.strip()
        if text.lower() == "zero":
            return dict(ZERO_BIASES)
        if not text.startswith("{"):
            p = Path(text)
            if not p.is_file():
                raise InputError(f"--biases {text!r} is neither JSON, 'zero' nor an existing file")
            text = p.read_text()
        try:
            biases = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"--biases is not valid JSON ({exc}); e.g. '{{\"dr\": 0.1}}'") from None
    if not isinstance(biases, dict):
        raise InputError("biases must be a JSON object of name -> value, e.g. {\"dr\": 0.1}")
    out = dict(DEFAULT_BIASES)
    for k, v in biases.items():
        if k not in BIAS_NAMES:
            raise InputError(f"unknown bias {k!r}; known: {', '.join(BIAS_NAMES)} "
                             "(m for dX dY dZ dr, rad for dw dphi dk, unitless dS)")
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            raise InputError(f"bias {k} must be a number, got {v!r}") from None
        if isinstance(v, bool) or not np.isfinite(out[k]):
            raise InputError(f"bias {k} must be a finite number, got {v!r} (m for dX dY dZ dr, rad "
                             "for dw dphi dk, unitless dS)")
    return out


def habib_to_platform(v):
    """Laser-frame vector (lateral-right, along-track, up) -> NGA platform (fwd, right, down)."""
    a, b, c = v
    return np.array([b, a, -c], float)


def true_mounting(settings, biases) -> Mounting:
    lever_true = np.asarray(settings["lever_arm_m"], float) - np.array([biases["dX"], biases["dY"], biases["dZ"]])
    return Mounting(boresight=(-biases["dphi"], -biases["dw"], biases["dk"]),
                    r_ins=tuple(habib_to_platform(lever_true)))


def nominal_mounting(settings) -> Mounting:
    return Mounting(boresight=(0.0, 0.0, 0.0), r_ins=tuple(habib_to_platform(settings["lever_arm_m"])))


def _reflectance(cls, rng, table):
    rho = np.empty(cls.size)
    for code, name in sc.CLASS_NAMES.items():
        m = cls == code
        if m.any():
            mu, sd = table[name]
            rho[m] = mu + sd * rng.standard_normal(int(m.sum()))
    return np.clip(rho, 0.02, 0.98)


def simulate_strip(line, scene, settings, biases, rng, extinction, progress=None):
    """Simulate one flight line; returns a dict of per-point arrays (local map frame).

    Geometry: NGA Eq. 3 (local level) with the true sensor for the ray, with the observations
    and the nominal sensor for the stored point. Intensity: the radar equation for an extended
    Lambertian target (Habib Eq. 35-36, docs/conventions.md Section 5)::

        I = G * (P_t / P_t,ref) * f * rho * cos(theta) * (R_ref / R)^2 * eta(R) / eta(R_ref)

    with ``G = intensity_ref_dn``, ``f`` the share of the beam energy of the return,
    ``eta(R) = exp(-2 a R)`` (:mod:`lidarcal.atmosphere`, ``a`` from visibility, wavelength,
    temperature, pressure, humidity), times ``1 + intensity_noise * N(0, 1)``, rounded and
    clipped to uint16 (saturation at 65535). Range noise: ``range_sigma_m`` plus a footprint
    term ``footprint_range_jitter * R * divergence * tan(theta)`` (the beam's footprint spreads
    the echo on slopes).
    """
    true_m = true_mounting(settings, biases)
    nom_m = nominal_mounting(settings)
    n = line.n_pulses
    chunk = int(settings["chunk_pulses"])
    out = []
    xmin, ymin, xmax, ymax = scene.extent
    gamma = settings["beam_divergence_mrad"] * 1e-3
    r_ref = settings["intensity_ref_range_m"]
    eta_ref = math.exp(-2 * extinction * r_ref)
    pt = (line.prf / settings["pt_ref_prf_hz"]) ** (-settings["pt_prf_exponent"])
    # flat-ground guess is off by at most (relief + object height) * tan(max off-nadir) < 0.6 (...)
    margin = 0.6 * (scene.terrain_span + scene.zmax_objects) + 10.0
    for i0 in range(0, n, chunk):
        i1 = min(n, i0 + chunk)
        t = line.pulse_times(i0, i1)
        enc = line.encoder_angle(t)
        true_angle = enc / (1.0 + biases["dS"])
        pos, roll, pitch, yaw = line.true_state(t)
        D, origin = beam_and_origin(true_angle, roll, pitch, yaw, pos, true_m.boresight, true_m.r_ins)
        # skip pulses that surely land outside the area (flat-ground guess, generous margin)
        tg = (origin[:, 2] - scene.base) / -D[:, 2]
        gx, gy = origin[:, 0] + tg * D[:, 0], origin[:, 1] + tg * D[:, 1]
        near = (gx > xmin - margin) & (gx < xmax + margin) & (gy > ymin - margin) & (gy < ymax + margin)
        if not near.all():
            t, enc, D, origin = t[near], enc[near], D[near], origin[near]
        if t.size == 0:
            tick(progress, i1 / n, f"strip {line.strip_id}: {i1}/{n} pulses")
            continue
        surf = raycast.surface(scene, origin, D)
        ret = raycast.canopy_returns(scene, origin, D, surf, rng, settings["canopy_extinction_per_m"])
        p = ret["pulse"]
        R = ret["t"]
        xyz_true = origin[p] + R[:, None] * D[p]
        inside = ((xyz_true[:, 0] >= xmin) & (xyz_true[:, 0] <= xmax)
                  & (xyz_true[:, 1] >= ymin) & (xyz_true[:, 1] <= ymax))
        # keep whole pulses: a pulse is in when its last return is inside the area
        last = ret["return_number"] == ret["number_of_returns"]
        pulse_in = np.zeros(t.size, bool)
        pulse_in[p[last & inside]] = True
        keep = pulse_in[p]
        p, R, xyz_true = p[keep], R[keep], xyz_true[keep]
        sel = {k: v[keep] for k, v in ret.items()}
        inc = raycast.incidence(D[p], sel["normal"])
        # observations
        noise = np.zeros(R.size)
        if settings["range_sigma_m"] > 0:
            noise += settings["range_sigma_m"] * rng.standard_normal(R.size)
        if settings["footprint_range_jitter"] > 0:
            foot = R * gamma
            noise += settings["footprint_range_jitter"] * foot * np.minimum(np.tan(inc), 3.0) \
                * rng.standard_normal(R.size)
        r_obs = R + biases["dr"] + noise
        tp = t[p]
        pos_r, roll_r, pitch_r, head_r = line.recorded_state(tp)
        xyz = forward_points(r_obs, enc[p], roll_r, pitch_r, head_r, pos_r, nom_m.boresight, nom_m.r_ins)
        sdir, edge = line.scan_flags(tp)
        rho = _reflectance(sel["cls"], rng, settings["reflectance"])
        eta = np.exp(-2 * extinction * R)
        power = settings["intensity_ref_dn"] * pt * sel["fraction"] * rho * np.cos(inc) * (r_ref / R) ** 2 * eta / eta_ref
        if settings["intensity_noise"] > 0:
            power = power * (1.0 + settings["intensity_noise"] * rng.standard_normal(R.size))
        intensity = np.clip(np.round(power), 0, 65535).astype(np.uint16)
        out.append({
            "xyz": xyz, "xyz_true": xyz_true, "gps_time": tp, "scan_angle": np.degrees(enc[p]),
            "intensity": intensity, "return_number": sel["return_number"],
            "number_of_returns": sel["number_of_returns"], "classification": sel["cls"].astype(np.uint8),
            "scan_direction_flag": sdir, "edge_of_flight_line": edge,
            "reflectance": rho, "incidence": inc, "range": R, "fraction": sel["fraction"],
        })
        tick(progress, i1 / n, f"strip {line.strip_id}: {i1}/{n} pulses")
    if not out:
        raise InputError(f"strip {line.strip_id} does not cross the simulated area; check its center/length")
    return {k: np.concatenate([o[k] for o in out]) for k in out[0]}


def _rngs(seed):
    if isinstance(seed, bool) or int(seed) != seed or int(seed) < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4)]


def make_scene(settings: dict, seed: int, rng=None) -> sc.Scene:
    """The scene of a mission (the same one :func:`build` uses for this seed)."""
    rng = _rngs(seed)[0] if rng is None else rng
    return sc.build_scene(settings["extent"], rng, settings["n_buildings"], settings["n_trees"],
                          settings["n_control"], n_roads=settings["n_roads"], relief=settings["relief_m"],
                          base=settings["base_height_m"])


def build(settings: dict, biases: dict, seed: int, progress=None, on_strip=None, workers: int = 1):
    """Run the simulation: returns (scene, lines, strips, control, extra).

    With ``on_strip(k, line, strip)`` each strip is handed over as soon as it is simulated
    and not kept (``strips`` is then a list of None), which bounds the memory. ``workers`` > 1
    simulates strips in that many processes (same result).
    """
    from ..atmosphere import extinction_coefficient

    scene_rng, flight_rng, pulse_rng, ctrl_rng = _rngs(seed)
    scene = make_scene(settings, seed, scene_rng)
    if scene.plaza.shape[0] < settings["n_control"]:
        raise InputError(f"only {scene.plaza.shape[0]} of {settings['n_control']} control plazas fit in the "
                         "area; lower n_control or enlarge the extent")
    extinction = extinction_coefficient(settings["visibility_km"], settings["wavelength_um"],
                                        settings["temperature_c"], settings["pressure_kpa"],
                                        settings["humidity_pct"])
    t = gps_adjusted_time(settings["start_utc"])
    if settings["gps_time_type"] == "week":
        t = (t + 1e9) % 604800.0
        if t + sum(sp["length"] / sp["speed"] + 2 * settings["lead_s"] + settings["turn_s"]
                   for sp in settings["strips"]) > 604800.0:
            raise InputError("the mission crosses a GPS week boundary; choose another start_utc "
                             "or gps_time_type 'adjusted'")
    elif settings["gps_time_type"] != "adjusted":
        raise InputError("gps_time_type must be 'adjusted' or 'week'")
    lines = []
    for spec in settings["strips"]:
        line = make_line(spec, settings, scene.base, t, flight_rng)
        lines.append(line)
        t += line.duration + 2 * settings["lead_s"] + settings["turn_s"]
    total = sum(ln.n_pulses for ln in lines)
    # one random stream per strip: a strip's points do not depend on the other strips, on
    # their order or on how many processes simulate them
    seeds = pulse_rng.bit_generator.random_raw(len(lines))
    strip_rngs = [np.random.default_rng(int(sd)) for sd in seeds]
    strips = [None] * len(lines)

    def hand_over(k, st):
        if on_strip is not None:
            on_strip(k, lines[k], st)
            st = None
        strips[k] = st

    if workers > 1 and len(lines) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")     # safe with threads in the parent
        with ProcessPoolExecutor(max_workers=min(workers, len(lines)), mp_context=ctx) as pool:
            futs = [pool.submit(simulate_strip, ln, scene, settings, biases, r, extinction)
                    for ln, r in zip(lines, strip_rngs)]
            done = 0
            for k, f in enumerate(futs):                # in strip order: deterministic hand-over
                hand_over(k, f.result())
                done += lines[k].n_pulses
                tick(progress, 0.05 + 0.75 * done / total, f"strip {lines[k].strip_id}: simulated")
    else:
        done = 0
        for k, line in enumerate(lines):
            sub = sub_progress(progress, 0.05 + 0.75 * done / total,
                               0.05 + 0.75 * (done + line.n_pulses) / total)
            hand_over(k, simulate_strip(line, scene, settings, biases, strip_rngs[k], extinction, sub))
            done += line.n_pulses
    ctrl = scene.plaza[:, :3].copy()
    if settings["control_sigma_m"] > 0:
        ctrl_obs = ctrl.copy()
        ctrl_obs[:, 2] += settings["control_sigma_m"] * ctrl_rng.standard_normal(ctrl.shape[0])
    else:
        ctrl_obs = ctrl.copy()
    return scene, lines, strips, (ctrl, ctrl_obs), {"extinction_per_m": extinction}


def biases_display(biases: dict) -> dict:
    """Biases in report units: arc-seconds for the boresight angles."""
    return {k: (v / ARCSEC if k in ("dw", "dphi", "dk") else v) for k, v in biases.items()}
