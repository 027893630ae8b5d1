"""Regular-packing triaxial benchmark against Thornton (1979) (paper Table 2).

Equal rigid spheres in a regular array, frictionless walls, σ3 held on the four lateral walls
(force-controlled, coupling/triaxial/protocol.py), the top platen pushed down at constant speed. At the
onset of sliding every load-carrying contact slides with T = μN, and the peak stress ratio is

    σ1/σ3 = 2 tanθ tan(θ + φ),  tanφ = μ,

θ the inclination of the sliding contact normals to the plane normal to the load axis:

- ``fcc``: face-centred cubic loaded along a cube axis, θ = 45° → 2(1 + μ)/(1 − μ);
- ``rhombic``: face-centred cubic loaded along a body diagonal (close-packed hexagonal layers
  stacked ABC, each sphere seated in a three-sphere pocket), θ = arctan√2 →
  (4 + 2√2 μ)/(1 − √2 μ).

Derivation (also in tests/coupling/test_thornton.py): a contact of normal n = (cosθ cosα, cosθ sinα,
sinθ) transmits a force F at angle θ + φ to the horizontal in the vertical plane of n
(friction turns the normal force by φ), so by eq. 15 with d = 2R n,
σ_zz ∝ Σ F sin(θ+φ) 2R sinθ and σ_xx ∝ Σ F cos(θ+φ) 2R cosθ cos²α; the sliding contacts
of each sphere sit at azimuths α evenly spaced (4 in FCC, 3 in the rhombic array), so
Σ cos²α = n/2 and σ_zz/σ_xx = 2 tanθ tan(θ+φ). The contacts normal to the load axis
(θ = 0, in-layer) open under the wedging of the layer above and carry nothing.

Loading: load control (:func:`run_thornton`): σ3 on the lateral walls, σ1 on the platen ramped
up until the array slides. Measured ratio: the Christoffersen stress (eq. 15) of the interior
contacts (both grains at least 1.5 lattice spacings + R inside every wall), averaged over each
output interval; the peak is the largest interval value. The platen reaction at the onset of
sliding is reported too: wall stresses of a finite array carry an O(1/M) boundary term (edge
spheres have fewer contacts than the wall area they are credited with).
"""

from __future__ import annotations

import math
import time

import numpy as np

from geometry.checks import check_choice, check_range

__all__ = ["theory_ratio", "contact_inclination", "fcc_packing", "rhombic_packing", "run_thornton"]

PACKINGS = ("fcc", "rhombic")


def contact_inclination(packing: str) -> float:
    """θ (rad) of the sliding contacts to the plane normal to the load axis."""
    check_choice("--packing", packing, set(PACKINGS))
    return math.pi / 4.0 if packing == "fcc" else math.atan(math.sqrt(2.0))


def theory_ratio(packing: str, friction: float) -> float:
    """Peak σ1/σ3 = 2 tanθ tan(θ + atan μ) (Thornton 1979)."""
    check_range("--friction", friction, low=0.0, high=1.0 / math.sqrt(2.0), high_inclusive=False)
    th = contact_inclination(packing)
    return 2.0 * math.tan(th) * math.tan(th + math.atan(friction))


def fcc_packing(cells: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """FCC with cube axes along x, y, z: sites (i, j, k) ∈ [0, cells]³ with i + j + k even at
    R + (i, j, k)·√2 R (nearest neighbours 2R apart). Returns (centres (n,3), walls (6,))."""
    s = math.sqrt(2.0) * radius
    idx = np.array(
        [
            (i, j, k)
            for i in range(cells + 1)
            for j in range(cells + 1)
            for k in range(cells + 1)
            if (i + j + k) % 2 == 0
        ],
        dtype=np.float64,
    )
    pos = radius + idx * s
    top = 2.0 * radius + cells * s
    return pos, np.array([0.0, top, 0.0, top, 0.0, top])


def rhombic_packing(planes: int, layers: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """FCC loaded along a body diagonal: close-packed (111) layers stacked ABC, each sphere in a
    three-sphere pocket of the layer below (contact inclination arctan√2).

    Frame: z = [111]/√3, x = [1-10]/√2. The lateral walls are two pairs of vertical {110}
    planes, axes e_A = x and e_B = [01-1]/√2 = (−1/2, √3/2, 0) (a rhombic prism, 120° between
    the axes): {110} planes are mirror planes of the lattice, so a frictionless wall there
    stands in exactly for the missing neighbours (their contact forces on a boundary sphere
    add up to a force along the wall normal). ``planes``: lattice planes (spacing R) across
    each lateral pair; ``layers``: (111) layers (spacing 2R√(2/3)). Returns (centres (n,3),
    walls (6,) coordinates along the axes, axes (3,3)).
    """
    R = radius
    Q = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0], [1.0, 1.0, 1.0]])
    Q /= np.linalg.norm(Q, axis=1)[:, None]
    axes = np.array([[1.0, 0.0, 0.0], [-0.5, math.sqrt(3.0) / 2.0, 0.0], [0.0, 0.0, 1.0]])
    h = 2.0 * R * math.sqrt(2.0 / 3.0)
    span = int(math.ceil((planes + 2 * layers) * 1.5)) + 4
    rng_i = np.arange(-span, span + 1)
    I, J, K = np.meshgrid(rng_i, rng_i, rng_i, indexing="ij")
    idx = np.stack([I.ravel(), J.ravel(), K.ravel()], axis=1)
    idx = idx[(idx.sum(axis=1) % 2) == 0]
    pos = (idx * (math.sqrt(2.0) * R)) @ Q.T
    s = pos @ axes.T
    tol = 1e-9 * R
    keep = (
        (s[:, 0] > -tol)
        & (s[:, 0] < (planes - 1) * R + tol)
        & (s[:, 1] > -tol)
        & (s[:, 1] < (planes - 1) * R + tol)
        & (s[:, 2] > -tol)
        & (s[:, 2] < (layers - 1) * h + tol)
    )
    pos = pos[keep]
    s = s[keep]
    lo = s.min(axis=0) - R
    hi = s.max(axis=0) + R
    pos = pos - np.linalg.solve(axes, lo)
    walls = np.array([0.0, hi[0] - lo[0], 0.0, hi[1] - lo[1], 0.0, hi[2] - lo[2]])
    return pos, walls, axes


def hcp_packing(planes: int, layers: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Close-packed layers stacked AB (hexagonal close packing along c): every sphere in a
    three-sphere pocket of the layer below and above (inclination arctan√2), but, unlike ABC
    stacking, no inclined close-packed planes to slide on. Same frame, rhombic prism and
    return values as :func:`rhombic_packing` (walls ⊥ two close-packed directions at 120°,
    both mirror planes of the lattice)."""
    R = radius
    axes = np.array([[1.0, 0.0, 0.0], [-0.5, math.sqrt(3.0) / 2.0, 0.0], [0.0, 0.0, 1.0]])
    h = 2.0 * R * math.sqrt(2.0 / 3.0)
    n = 2 * planes + 4
    pts = []
    for layer in range(layers):
        ox, oy = (0.0, 0.0) if layer % 2 == 0 else (R, R / math.sqrt(3.0))
        for j in range(-n, n + 1):
            for i in range(-n, n + 1):
                pts.append((ox + 2.0 * R * i + (j % 2) * R, oy + math.sqrt(3.0) * R * j, layer * h))
    pos = np.array(pts)
    s = pos @ axes.T
    tol = 1e-9 * R
    keep = (s[:, 0] > -tol) & (s[:, 0] < (planes - 1) * R + tol) & (s[:, 1] > -tol) & (s[:, 1] < (planes - 1) * R + tol)
    pos = pos[keep]
    s = s[keep]
    lo = s.min(axis=0) - R
    hi = s.max(axis=0) + R
    pos = pos - np.linalg.solve(axes, lo)
    return pos, np.array([0.0, hi[0] - lo[0], 0.0, hi[1] - lo[1], 0.0, hi[2] - lo[2]]), axes


def _interior_ratio(sim, margin: float) -> float:
    """σ_zz/σ_xx (and σ_yy) of the grain–grain contacts with both centres ``margin`` inside the walls."""
    c = sim.contacts_numpy()
    pos, _ = sim.grain_poses()
    w = sim.wall_positions()
    coord = pos @ sim.wall_axes.T
    a = c["body_a"].astype(np.int64) - 6
    b = c["body_b"].astype(np.int64) - 6
    gg = (a >= 0) & (b >= 0)
    a, b, f = a[gg], b[gg], c["force"][gg].astype(np.float64)
    lo = np.array([w[0], w[2], w[4]]) + margin
    hi = np.array([w[1], w[3], w[5]]) - margin
    inside = np.all((coord >= lo) & (coord <= hi), axis=1)
    keep = inside[a] & inside[b]
    if not keep.any():
        return float("nan"), float("nan")
    d = pos[b[keep]] - pos[a[keep]]
    s = f[keep].T @ d
    return s[2, 2] / s[0, 0], s[2, 2] / s[1, 1]


def run_thornton(
    *,
    packing: str = "fcc",
    friction: float = 0.3,
    sigma3: float = 1.5e6,
    radius: float = 0.5e-3,
    size: int = 6,
    ramp_steps: int = 200,
    max_ratio: float | None = None,
    interval: int = 10,
    stop_strain: float = 0.01,
    symmetric: bool | None = None,
    stacking: str = "abc",
    iterations: int = 1000,
    tolerance: float = 1.0e-9,
    device: str = "cpu",
    lock_rotation: bool | None = None,
) -> dict:
    """Run the benchmark under load control and compare its peak σ1/σ3 with :func:`theory_ratio`.

    All four lateral walls carry σ3 (force-controlled, frictionless); the top platen is
    force-controlled too, its load ramped linearly from σ3 to ``max_ratio``·σ3 (default 1.25 ×
    theory) over ``ramp_steps`` steps of 1e-5 s; the run stops at ``stop_strain``. While the
    array can stand the load it stays still; once σ1/σ3 passes the sliding limit every
    inclined contact slides and the platen runs away. ``peak_ratio``: the largest
    interval-averaged interior contact-stress ratio σ_zz/σ_xx, σ_zz/σ_yy (mean of the two);
    it cannot exceed the theory while the contact inclinations are those of the array, and
    reaches it only if all inclined contacts reach the Coulomb limit together.
    ``onset_platen_ratio``: platen reaction stress over σ3 in the last interval before the
    platen moved (ε1 > 1e-4). ``size``: FCC cells per side (sites
    0..size) or, for ``rhombic``, 2·size + 1 lattice planes across each lateral pair and
    size + 2 layers. ``lock_rotation`` (default: True for ``rhombic``, False for ``fcc``) gives
    the spheres infinite rotational inertia: Thornton's limit is that of contacts that slide
    without the spheres rolling, and the rhombic array, unlike the FCC one, has a rolling
    mechanism that lets it fail below the sliding limit (free rotation: 5.7 % low at μ = 0.3;
    locked: 0.3 %).
    """
    from coupling.sim.simulation import Simulation
    from coupling.sim.scene import scene_from_dict
    from coupling.triaxial.specimen import Specimen

    check_choice("--packing", packing, set(PACKINGS))
    theory = theory_ratio(packing, friction)
    check_range("--size", size, low=3, high=40, integer=True)
    check_range("ramp_steps", ramp_steps, low=10, integer=True)
    top = 1.25 * theory if max_ratio is None else float(max_ratio)
    if symmetric is None:
        symmetric = packing == "rhombic"
    t0 = time.perf_counter()
    if packing == "fcc":
        pos, walls = fcc_packing(size, radius)
        axes = np.eye(3)
        spacing = math.sqrt(2.0) * radius
    else:
        check_choice("stacking", stacking, {"abc", "ab"})
        build = rhombic_packing if stacking == "abc" else hcp_packing
        pos, walls, axes = build(2 * size + 1, size + 2, radius)
        spacing = 2.0 * radius
    n = pos.shape[0]
    scene = scene_from_dict(
        {
            "name": f"thornton_{packing}",
            "effects": ["friction", "servo_walls"],
            "specimen": {"count": n, "diameter": 2.0 * radius},
            "material": {"friction": friction, "wall_friction": 0.0},
            "nscd": {"dt": 1.0e-5, "iterations": iterations, "tolerance": tolerance, "device": device},
            "triaxial": {"sigma3": sigma3, "b": 0.0, "wall_speed_limit": 1.0},
        }
    )
    sp = Specimen(positions=pos, diameters=np.full(n, 2.0 * radius), wall_position=walls)
    sim = Simulation.from_specimen(
        scene, sp, device=device, wall_axes=axes, platen_kinematic=False, symmetric_pairs=(symmetric, symmetric, False)
    )
    if lock_rotation is None:
        lock_rotation = packing == "rhombic"
    if lock_rotation:
        from nscd.model import BODY_DYNAMIC

        inv_inertia = sim.model.body_inv_inertia.numpy()
        inv_inertia[sim.model.body_flags.numpy() == BODY_DYNAMIC] = 0.0
        sim.model.body_inv_inertia.assign(inv_inertia)
    margin = 1.5 * spacing + radius
    H0 = float(sim.gaps()[2])
    rows = []
    acc = np.zeros(6)
    nacc = 0
    ratio_now = 1.0
    for k in range(ramp_steps):
        ratio_now = 1.0 + (top - 1.0) * (k + 1) / ramp_steps
        A = sim.wall_areas()
        sim.set_wall_loads(
            np.array([sigma3 * A[0], sigma3 * A[0], sigma3 * A[1], sigma3 * A[1], 0.0, ratio_now * sigma3 * A[2]])
        )
        sim.set_wall_velocities(np.zeros(6))
        sim.step()
        acc += sim.reaction / np.repeat(sim.wall_areas(), 2)
        nacc += 1
        if sim.step_index % interval == 0:
            s = acc / nacc
            acc[:] = 0.0
            nacc = 0
            rz = _interior_ratio(sim, margin)
            rows.append(
                {
                    "step": sim.step_index,
                    "applied_ratio": ratio_now,
                    "ratio_platen": s[5] / sigma3,
                    "ratio_wall": s[5] / (0.25 * s[:4].sum()),
                    "sigma_lateral": s[:4].tolist(),
                    "ratio_interior_x": rz[0],
                    "ratio_interior_y": rz[1],
                    "eps1": math.log(H0 / float(sim.gaps()[2])),
                }
            )
            if rows[-1]["eps1"] > stop_strain:
                break
    # σ_zz / mean(σ_xx, σ_yy) = 2 / (1/r_x + 1/r_y): bounded by 2 tanθ tan(θ+φ) for any azimuth spread
    interior = np.array([2.0 / (1.0 / r["ratio_interior_x"] + 1.0 / r["ratio_interior_y"]) for r in rows])
    peak = float(np.nanmax(interior))
    still = [r["ratio_platen"] for r in rows if r["eps1"] <= 1e-4]
    onset = float(still[-1]) if still else float("nan")
    return {
        "packing": packing,
        "friction": friction,
        "theory": theory,
        "peak_ratio": peak,
        "relative_error": abs(peak - theory) / theory,
        "onset_platen_ratio": onset,
        "onset_error": abs(onset - theory) / theory,
        "final_axial_strain": rows[-1]["eps1"],
        "contact_inclination_deg": math.degrees(contact_inclination(packing)),
        "spheres": n,
        "rotation_locked": bool(lock_rotation),
        "steps": int(sim.step_index),
        "wall_time_s": time.perf_counter() - t0,
        "series": rows,
    }
