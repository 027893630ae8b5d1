"""Measurements of a triaxial specimen (host side, float64 numpy).

Sign convention: compression positive. Principal stresses of the true triaxial test are the
wall stresses: σ1 on the z platens, σ2 on the y walls, σ3 on the x walls.

- p' = (σ1 + σ2 + σ3)/3 (eq. 9); q = sqrt(((σ1−σ2)² + (σ2−σ3)² + (σ1−σ3)²)/2) (eq. 10);
  η = q/p'; φ_m = asin((σ1−σ3)/(σ1+σ3)); b = (σ2−σ3)/(σ1−σ3) (eq. 8).
- ε1 = ln(H0/H) (eq. 11), εv = ln(V0/V) (contraction positive); with fines removed from the
  simulation (solid volume V_f) the corrected εv = ln(V0/(V + V_f)).
- contact stress σ_ij = (1/V) Σ_c f_i d_j (eq. 15, Christoffersen et al. 1981), f the force on
  body b of the contact, d the branch vector from a's centre (or from the contact point for a
  wall) to b's centre.
- inertia number I = ε̇ d / sqrt(p0/ρ) (eq. 7).
- unbalanced force ratio of a grain |Σ f| / mean |f_c| over its contacts (and of the system:
  the mean over grains with contacts), as the paper defines it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "stress_invariants",
    "b_value",
    "friction_angle",
    "axial_strain",
    "volumetric_strain",
    "volumetric_strain_fines_corrected",
    "void_ratio",
    "contact_stress",
    "coordination_number",
    "mechanical_coordination_number",
    "inertia_number",
    "unbalanced_force_ratio",
]


def stress_invariants(s1: float, s2: float, s3: float) -> dict:
    """p' (eq. 9), q (eq. 10), η = q/p', φ_m (rad), b (eq. 8) from the principal stresses (Pa)."""
    p = (s1 + s2 + s3) / 3.0
    q = math.sqrt(0.5 * ((s1 - s2) ** 2 + (s2 - s3) ** 2 + (s1 - s3) ** 2))
    return {
        "p": p,
        "q": q,
        "eta": q / p if p != 0 else float("nan"),
        "phi_m": friction_angle(s1, s3),
        "b": b_value(s1, s2, s3),
    }


def b_value(s1: float, s2: float, s3: float) -> float:
    """b = (σ2 − σ3)/(σ1 − σ3) (eq. 8); NaN when σ1 = σ3."""
    d = s1 - s3
    return (s2 - s3) / d if d != 0 else float("nan")


def friction_angle(s1: float, s3: float) -> float:
    """Mobilised friction angle φ_m = asin((σ1 − σ3)/(σ1 + σ3)) in radians."""
    s = s1 + s3
    if s <= 0:
        return float("nan")
    return math.asin(max(-1.0, min(1.0, (s1 - s3) / s)))


def axial_strain(H0: float, H: float) -> float:
    """ε1 = ln(H0/H) (eq. 11), compression positive."""
    return math.log(H0 / H)


def volumetric_strain(V0: float, V: float) -> float:
    """εv = ln(V0/V), contraction positive."""
    return math.log(V0 / V)


def volumetric_strain_fines_corrected(V0: float, V: float, fines_volume: float) -> float:
    """εv = ln(V0 / (V + V_f)), contraction positive: the volumetric strain of a specimen whose
    fines (solid volume V_f, m³, removed from the simulation since V0) were put back.

    A removed fine takes its solid volume out of the skeleton, which closes over the space it
    leaves: ln(V0/V) counts that loss of solid as contraction. Adding V_f back to the box
    volume counts only the change of the pore space and of the remaining solid
    (docs/coupling.md, "Volumetric strain and fines")."""
    return math.log(V0 / (V + fines_volume))


def void_ratio(box_volume: float, solid_volume: float) -> float:
    """e = (V − V_s)/V_s."""
    return (box_volume - solid_volume) / solid_volume


def contact_stress(volume: float, force_on_b: np.ndarray, branch: np.ndarray) -> np.ndarray:
    """Christoffersen stress σ_ij = (1/V) Σ_c f_i d_j (eq. 15), 3×3, compression positive.

    ``force_on_b`` (n,3): contact force on body b (N); ``branch`` (n,3): vector from body a's
    centre (the contact point when a is a wall) to body b's centre (m); ``volume`` (m³).
    """
    f = np.asarray(force_on_b, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(branch, dtype=np.float64).reshape(-1, 3)
    return f.T @ d / float(volume)


def coordination_number(
    n_grains: int,
    body_a: np.ndarray,
    body_b: np.ndarray,
    is_grain: np.ndarray,
    force_norm: np.ndarray | None = None,
    *,
    force_floor: float = 0.0,
) -> float:
    """Z = 2 N_c / N_p over grain–grain contacts carrying force > ``force_floor`` (N)."""
    a = np.asarray(body_a)
    b = np.asarray(body_b)
    mask = is_grain[a] & is_grain[b]
    if force_norm is not None:
        mask &= np.asarray(force_norm) > force_floor
    return 2.0 * int(mask.sum()) / max(int(n_grains), 1)


def mechanical_coordination_number(
    n_bodies: int, body_a, body_b, is_grain, force_norm, *, force_floor: float = 0.0
) -> float:
    """Z_m = 2 N_c / N_p without rattlers (grains with 0 or 1 force-carrying contacts).

    The one definition of the project (``coupling.post.analysis.mechanical_coordination`` with
    ``count_walls=True`` on the same contacts gives the same number; Fig. 13 plots this
    series): one contact per touching pair (several manifold points of two convex bodies are
    one contact), wall contacts count towards a grain's contact number (they hold it), only
    grain–grain contacts enter N_c; removal of rattlers is iterated until none is left.
    """
    a = np.asarray(body_a)
    b = np.asarray(body_b)
    live = np.asarray(force_norm) > force_floor
    a, b = a[live], b[live]
    if a.size:  # one contact per body pair
        pairs = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1), axis=0)
        a, b = pairs[:, 0], pairs[:, 1]
    active = np.asarray(is_grain, dtype=bool).copy()
    while True:
        keep = (active[a] | ~is_grain[a]) & (active[b] | ~is_grain[b])
        cnt = np.bincount(a[keep], minlength=n_bodies) + np.bincount(b[keep], minlength=n_bodies)
        rattler = active & (cnt < 2)
        if not rattler.any():
            break
        active &= ~rattler
    gg = active[a] & active[b] & is_grain[a] & is_grain[b]
    npart = int(active.sum())
    return 2.0 * int(gg.sum()) / npart if npart else 0.0


def inertia_number(strain_rate: float, diameter: float, pressure: float, density: float) -> float:
    """I = ε̇ d / sqrt(p0/ρ) (eq. 7); ε̇ (1/s), d (m), p0 (Pa), ρ (kg/m³)."""
    return strain_rate * diameter / math.sqrt(pressure / density)


def unbalanced_force_ratio(
    n_bodies: int, body_a, body_b, force_on_b, is_grain, *, external=None, load_floor: float = 0.01
):
    """Per-body |Σ_c f_c + f_ext| / mean_c |f_c| and the system value (mean over loaded grains).

    Returns ``(per_body (n_bodies,), system float)``; see :func:`unbalanced_ratio_from_sums`
    for which contacts and grains count.
    """
    a = np.asarray(body_a)
    b = np.asarray(body_b)
    f = np.asarray(force_on_b, dtype=np.float64).reshape(-1, 3)
    net = np.zeros((n_bodies, 3))
    np.add.at(net, b, f)
    np.add.at(net, a, -f)
    if external is not None:
        net += np.asarray(external, dtype=np.float64).reshape(n_bodies, 3)
    fn = np.linalg.norm(f, axis=1)
    act = fn > 0.0
    mag = np.bincount(a, weights=fn, minlength=n_bodies) + np.bincount(b, weights=fn, minlength=n_bodies)
    cnt = np.bincount(a[act], minlength=n_bodies) + np.bincount(b[act], minlength=n_bodies)
    return unbalanced_ratio_from_sums(net, mag, cnt, is_grain, load_floor=load_floor)


def unbalanced_ratio_from_sums(net, force_sum, active_count, is_grain, *, load_floor: float = 0.01):
    """Unbalanced force ratios from per-body sums: ``net`` (n, 3) Σ f (+ f_ext), ``force_sum``
    (n,) Σ |f_c| and ``active_count`` (n,) the number of contacts carrying force.

    ratio_i = |net_i| / (force_sum_i / active_count_i). Only contacts with |f| > 0 count:
    speculative contacts of the NSCD list (a gap inside the collision margin, zero impulse)
    are no contacts, and counting them would lower the mean contact force and inflate the
    ratio (by 2–3× in a sheared 150-grain specimen). The system value averages the grains
    whose mean contact force is at least ``load_floor`` times the average over all grains in
    contact: rattlers resting on one contact with a vanishing force (ratio 1 by definition)
    carry no load and are left out, as are bodies without contacts (ratio 0).
    """
    net = np.asarray(net, dtype=np.float64).reshape(-1, 3)
    mag = np.asarray(force_sum, dtype=np.float64)
    cnt = np.asarray(active_count)
    loaded = (cnt > 0) & (mag > 0)
    ratio = np.zeros(len(mag))
    ratio[loaded] = np.linalg.norm(net[loaded], axis=1) / (mag[loaded] / cnt[loaded])
    sel = loaded & np.asarray(is_grain, dtype=bool)
    if sel.any():
        meanf = mag[sel] / cnt[sel]
        sel[np.nonzero(sel)[0][meanf < load_floor * meanf.mean()]] = False
    system = float(ratio[sel].mean()) if sel.any() else 0.0
    return ratio, system


def core_void_ratio(positions, radii, lo, hi, *, inset: float, points_per_axis: int = 60) -> float:
    """Void ratio of the core of a box, away from the wall layers (m; sampled, eq.-free).

    The box [lo, hi] is shrunk by ``inset`` (m) on every face; the solid fraction φ of the core
    is the share of a regular grid of ``points_per_axis``³ sample points inside a sphere
    (sampling error ~ 1/points_per_axis^1.5); e = 1/φ − 1. Near rigid walls a monodisperse
    packing is looser (the first layer of grains sits flat against the wall), so the whole-box
    void ratio of a small specimen overstates the void ratio of its interior.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    a = np.asarray(lo, dtype=np.float64) + inset
    b = np.asarray(hi, dtype=np.float64) - inset
    if np.any(b <= a):
        return float("nan")
    axes = [a[i] + (np.arange(points_per_axis) + 0.5) * (b[i] - a[i]) / points_per_axis for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    k = min(8, p.shape[0])
    d, j = cKDTree(p).query(grid, k=k)
    d = d.reshape(grid.shape[0], k)
    j = j.reshape(grid.shape[0], k)
    inside = np.any(d < r[j], axis=1)
    phi = float(inside.mean())
    return 1.0 / phi - 1.0 if phi > 0 else float("inf")
