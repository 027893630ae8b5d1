"""Analysis measures of the paper, as pure numpy functions on record arrays.

Nothing here re-runs physics: every function takes arrays read from run records (time
series, body snapshots, contact snapshots, breakage events) and returns numbers. Equation
numbers refer to ``shared/reference/001_*.txt`` (Shi, Zhu & Zhao, "the paper"); the
Weibull fit is eq. 1-3 of ``002_*``, the mass-based fractal law eq. 2-3 of ``003_*``, the
friction utilisation ratio is from ``004_*``. SI units throughout (m, N, Pa, rad);
stresses are compression-positive, strains contraction-positive (eq. 11-12).

Only numpy (and nothing heavier) is imported so every module can use this one cheaply.

Contact conventions used by the contact functions: a contact ``c`` joins bodies ``a[c]``
and ``b[c]``; ``normal[c]`` is the unit normal pointing from ``a`` to ``b``; ``force[c]``
is the force exerted by ``a`` on ``b`` (N, so a compressive contact has
``force . normal > 0``); ``branch[c]`` is the vector from the centre of ``a`` to the
centre of ``b`` (m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "mean_stress",
    "deviatoric_stress",
    "stress_ratio",
    "mobilised_friction_angle",
    "friction_angle_of_run",
    "sheared_rows",
    "dilatancy_rate",
    "sieve_size",
    "equivalent_diameter",
    "grading_curve",
    "number_exceeding",
    "fractal_dimension_number",
    "fractal_dimension_mass",
    "breakage_potential",
    "hardin_breakage",
    "cumulative_distribution",
    "events_per_strain_increment",
    "breakage_ratio",
    "crushing_probability",
    "merge_contact_points",
    "contact_counts",
    "remove_rattlers",
    "mechanical_coordination",
    "mean_coordination_by_group",
    "strong_weak_networks",
    "NetworkShares",
    "network_membership",
    "fabric_tensor",
    "deviatoric_anisotropy",
    "anisotropy_magnitude",
    "fabric_anisotropy",
    "force_fabric_anisotropy",
    "contact_stress",
    "contact_groups",
    "stress_decomposition",
    "fabric_decomposition",
    "projected_deviator",
    "tensor_invariants",
    "rose_diagram",
    "friction_utilisation",
    "weibull_fit",
    "WeibullFit",
    "GROUPS",
]

#: the four contact groups of eq. 19: original/child x strong/weak
GROUPS = ("os", "ow", "cs", "cw")


# ---------------------------------------------------------------------------
# Stress and strain measures (eq. 8-12)
# ---------------------------------------------------------------------------


def mean_stress(sigma1, sigma2, sigma3):
    """Mean effective stress p' = (σ1 + σ2 + σ3)/3 (eq. 9), Pa."""
    return (np.asarray(sigma1, float) + np.asarray(sigma2, float) + np.asarray(sigma3, float)) / 3.0


def deviatoric_stress(sigma1, sigma2, sigma3):
    """Deviator stress q = sqrt(((σ1−σ2)² + (σ2−σ3)² + (σ1−σ3)²)/2) (eq. 10), Pa."""
    s1, s2, s3 = (np.asarray(s, float) for s in (sigma1, sigma2, sigma3))
    return np.sqrt(((s1 - s2) ** 2 + (s2 - s3) ** 2 + (s1 - s3) ** 2) / 2.0)


def stress_ratio(sigma1, sigma2, sigma3):
    """Stress ratio η = q/p' (eq. 9-10), dimensionless."""
    return deviatoric_stress(sigma1, sigma2, sigma3) / mean_stress(sigma1, sigma2, sigma3)


def mobilised_friction_angle(sigma1, sigma3):
    """Mobilised friction angle φ_m = asin((σ1 − σ3)/(σ1 + σ3)), rad (paper, Introduction)."""
    s1 = np.asarray(sigma1, float)
    s3 = np.asarray(sigma3, float)
    return np.arcsin((s1 - s3) / (s1 + s3))


def sheared_rows(held, n):
    """Boolean mask of the ``n`` series rows that enter strength measures (φ_m, η, peaks, the
    mean after 40 %): every row but those recorded while the platen was held (``held``: the
    records' ``/series/held`` flag, nonzero for an interval with a held step, the relaxation
    after a breakage exchange; None: no row held)."""
    if held is None:
        return np.ones(int(n), dtype=bool)
    h = np.asarray(held, float).reshape(-1)
    if h.size != int(n):
        raise ValueError(f"held has {h.size} rows, the series {int(n)}")
    return ~(np.nan_to_num(h, nan=0.0) > 0)


def friction_angle_of_run(axial_strain, sigma1, sigma3, *, mode="auto", after_strain=0.40, peak_drop=0.02, held=None):
    """φ_m of one run as the paper reports it (Fig. 3), rad, and the rule used.

    ``mode="peak"``: the peak of φ_m. ``mode="mean_after"``: the mean of φ_m over
    ε1 ≥ ``after_strain`` (the paper's choice at 6 and 12 MPa, where no peak shows).
    ``mode="auto"``: the peak if it occurs before ``after_strain`` and φ_m then softens by
    more than ``peak_drop`` (relative) on average after ``after_strain``; otherwise the mean
    after ``after_strain``; a run that never reaches ``after_strain`` falls back to the peak.
    Rows recorded while the platen was held (``held``, :func:`sheared_rows`) take no part.
    Returns ``(phi_m, rule)`` with ``rule`` in {"peak", "mean_after"}.
    """
    if mode not in ("auto", "peak", "mean_after"):
        raise ValueError(f"mode = {mode!r} is not one of ['auto', 'mean_after', 'peak']")
    eps = np.asarray(axial_strain, float)
    phi = mobilised_friction_angle(sigma1, sigma3)
    ok = np.isfinite(phi) & sheared_rows(held, eps.size)
    eps, phi = eps[ok], phi[ok]
    if eps.size == 0:
        return float("nan"), "peak"
    late = eps >= after_strain
    i_peak = int(np.argmax(phi))
    if mode == "peak" or not late.any():
        return float(phi[i_peak]), "peak"
    late_mean = float(phi[late].mean())
    if mode == "mean_after":
        return late_mean, "mean_after"
    if eps[i_peak] < after_strain and late_mean < (1.0 - peak_drop) * phi[i_peak]:
        return float(phi[i_peak]), "peak"
    return late_mean, "mean_after"


def dilatancy_rate(axial_strain, volumetric_strain, *, window=0.01):
    """Dilatancy rate dεv/dε1 (Fig. 5c) by a local least-squares slope.

    At each sample the slope of εv against ε1 is fitted over the samples with
    |ε1 − ε1_i| ≤ window/2 (at least the two neighbours). Contraction positive, so a
    dilating sample has dεv/dε1 < 0.
    """
    e1 = np.asarray(axial_strain, float)
    ev = np.asarray(volumetric_strain, float)
    n = e1.size
    rate = np.full(n, np.nan)
    if n < 2:
        return rate
    for i in range(n):
        sel = np.abs(e1 - e1[i]) <= 0.5 * window
        idx = np.flatnonzero(sel)
        lo, hi = min(idx.min(), max(i - 1, 0)), max(idx.max(), min(i + 1, n - 1))
        x = e1[lo : hi + 1]
        y = ev[lo : hi + 1]
        dx = x - x.mean()
        den = float(dx @ dx)
        if den > 0.0:
            rate[i] = float(dx @ (y - y.mean())) / den
    return rate


# ---------------------------------------------------------------------------
# Grading: PSD, fractal dimension, Hardin's breakage index (Fig. 6-7)
# ---------------------------------------------------------------------------


def sieve_size(principal_sizes, *, axis="intermediate"):
    """Size of each grain from its three principal-axis extents (m), the paper's PSD size.

    ``axis="intermediate"`` (default) takes the middle extent, the dimension that decides
    whether a grain passes a square sieve; ``"major"``/``"minor"`` take the largest/smallest.
    """
    ps = np.sort(np.atleast_2d(np.asarray(principal_sizes, float)), axis=1)
    col = {"minor": 0, "intermediate": 1, "major": 2}
    if axis not in col:
        raise ValueError(f"axis = {axis!r} is not one of {sorted(col)!r}")
    return ps[:, col[axis]]


def equivalent_diameter(volume):
    """Diameter of the sphere of the same volume, d = (6V/π)^(1/3), m."""
    return np.cbrt(6.0 * np.asarray(volume, float) / np.pi)


def grading_curve(sizes, volumes, *, fines_volume=0.0):
    """Particle size distribution by mass: sorted sizes and fraction finer (0-1).

    ``fines_volume`` (m³) is material removed as fines (below every listed size); it
    counts in the total so mass is conserved. Returns ``(d_sorted, fraction_finer)`` where
    ``fraction_finer[k]`` is the mass fraction with size ≤ ``d_sorted[k]``.
    """
    d = np.asarray(sizes, float)
    v = np.asarray(volumes, float)
    order = np.argsort(d, kind="stable")
    d, v = d[order], v[order]
    total = v.sum() + float(fines_volume)
    return d, (float(fines_volume) + np.cumsum(v)) / total


def number_exceeding(sizes, thresholds):
    """N(d > d0): how many grains are strictly larger than each threshold d0."""
    d = np.sort(np.asarray(sizes, float))
    t = np.asarray(thresholds, float)
    return d.size - np.searchsorted(d, t, side="right")


def _loglog_slope(x, y, weights=None):
    """Least-squares line of log y on log x (optional per-point weights on the residual)."""
    lx, ly = np.log(x), np.log(y)
    w = np.ones_like(lx) if weights is None else np.sqrt(np.asarray(weights, float))
    a = np.vstack([lx, np.ones_like(lx)]).T * w[:, None]
    (slope, intercept), *_ = np.linalg.lstsq(a, ly * w, rcond=None)
    return float(slope), float(intercept)


def fractal_dimension_number(sizes, *, d_min=None, d_max=None, min_count=50, n_points=30):
    """Fractal dimension D from N(d > d0) = k d0^(−D) (Fig. 6; 003 eq. 1), number based.

    The slope of log N(d > d0) against log d0 is fitted over ``n_points`` log-spaced d0
    between ``d_min`` (default: the smallest size) and ``d_max`` (default: the largest d0
    that still has ``min_count`` grains above it). Each point is weighted by N (the
    Poisson variance of log N is 1/N), so the sparse coarse tail does not dominate.
    Returns ``(D, k, d0, N)``, the last two being the fitted points.
    """
    d = np.asarray(sizes, float)
    d = d[d > 0]
    if d.size < 2:
        raise ValueError("fractal_dimension_number needs at least two positive sizes")
    ds = np.sort(d)
    lo = ds[0] if d_min is None else float(d_min)
    if d_max is None:
        hi = ds[max(ds.size - min_count - 1, 0)]
    else:
        hi = float(d_max)
    if not hi > lo:
        raise ValueError(f"fit range d_min={lo!r} .. d_max={hi!r} is empty")
    d0 = np.geomspace(lo, hi, n_points)
    n = number_exceeding(ds, d0)
    keep = n > 0
    slope, intercept = _loglog_slope(d0[keep], n[keep], weights=n[keep])
    return -slope, float(np.exp(intercept)), d0[keep], n[keep]


def fractal_dimension_mass(sizes, volumes, *, r_large=None, d_min=None, n_points=30):
    """Fractal dimension from M(R < r)/M_T = (r/r_L)^(3−D) (003 eq. 2-3), mass based.

    The slope m of log(M(R<r)/M_T) against log r is fitted over ``n_points`` log-spaced r
    between ``d_min`` (default: the smallest size) and ``r_large`` (default: the largest
    size); D = 3 − m. Returns ``(D, r, fraction)``.
    """
    d = np.asarray(sizes, float)
    v = np.asarray(volumes, float)
    ds, frac = grading_curve(d, v)
    lo = ds[0] if d_min is None else float(d_min)
    hi = ds[-1] if r_large is None else float(r_large)
    r = np.geomspace(lo, hi, n_points)
    idx = np.searchsorted(ds, r, side="right") - 1
    f = np.where(idx >= 0, frac[np.clip(idx, 0, None)], 0.0)
    keep = f > 0
    slope, _ = _loglog_slope(r[keep], f[keep])
    return 3.0 - slope, r[keep], f[keep]


def breakage_potential(sizes, volumes, *, cutoff=0.074e-3, fines_volume=0.0, fines_size=0.0):
    """Hardin's (1985) breakage potential B_p = Σ f_i max(0, log10(d_i/cutoff)).

    f_i is the mass fraction of grain i (same density: volume fraction). The default
    cut-off is Hardin's 0.074 mm (No. 200 sieve): a 1 mm mono-disperse sample has
    B_p = log10(1/0.074) = 1.131. Fines removed from the simulation (``fines_volume``,
    m³) count in the total mass at size ``fines_size`` (default 0: below the cut-off, no
    potential left), so mass is conserved.
    """
    d = np.asarray(sizes, float)
    v = np.asarray(volumes, float)
    total = v.sum() + float(fines_volume)
    pot = np.log10(np.maximum(d, cutoff) / cutoff)
    pot_fines = np.log10(max(float(fines_size), cutoff) / cutoff)
    return float((v @ pot + float(fines_volume) * pot_fines) / total)


def hardin_breakage(
    initial_sizes, initial_volumes, sizes, volumes, *, cutoff=0.074e-3, fines_volume=0.0, fines_size=0.0
):
    """Hardin's relative breakage B_r = B_t/B_p, B_t = B_p(initial) − B_p(current) (Fig. 7).

    Zero for an unchanged grading; 1 when everything is below the cut-off. See
    :func:`breakage_potential` for the cut-off and the treatment of fines.
    """
    bp0 = breakage_potential(initial_sizes, initial_volumes, cutoff=cutoff)
    bp = breakage_potential(sizes, volumes, cutoff=cutoff, fines_volume=fines_volume, fines_size=fines_size)
    return (bp0 - bp) / bp0


def cumulative_distribution(values):
    """Empirical cumulative distribution (Fig. 8): sorted values and F = k/N, k = 1..N."""
    x = np.sort(np.asarray(values, float))
    return x, np.arange(1, x.size + 1) / max(x.size, 1)


# ---------------------------------------------------------------------------
# Breakage statistics (Fig. 9, 10, 12)
# ---------------------------------------------------------------------------


def _strain_edges(strain, increment, end=None):
    top = float(np.max(strain)) if end is None and np.size(strain) else float(end or 0.0)
    n = max(int(np.ceil(top / increment - 1e-12)), 1)
    return np.arange(n + 1) * increment


def events_per_strain_increment(event_strain, *, increment=0.02, end=None):
    """Crushing rate: number of crushing events per strain increment (Fig. 9).

    Returns ``(bin_centres, counts, edges)`` for bins [k·inc, (k+1)·inc) from 0 to ``end``
    (default: the last event strain).
    """
    s = np.asarray(event_strain, float)
    edges = _strain_edges(s, increment, end)
    counts, _ = np.histogram(s, bins=edges)
    return 0.5 * (edges[1:] + edges[:-1]), counts, edges


def breakage_ratio(event_strain, children_per_event, *, increment=0.02, end=None):
    """Breakage ratio per increment = new child grains / broken grains (Fig. 12).

    ``children_per_event`` counts the child bodies of each event (fines excluded, as in the
    paper). Increments without events give NaN. Returns ``(bin_centres, ratio, edges)``.
    """
    s = np.asarray(event_strain, float)
    c = np.asarray(children_per_event, float)
    edges = _strain_edges(s, increment, end)
    broken, _ = np.histogram(s, bins=edges)
    children, _ = np.histogram(s, bins=edges, weights=c)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(broken > 0, children / np.maximum(broken, 1), np.nan)
    return 0.5 * (edges[1:] + edges[:-1]), ratio, edges


def crushing_probability(
    event_strain, event_parent_size, snapshot_strain, snapshot_sizes, *, size_edges, increment=0.02, end=None
):
    """Crushing probability per size group and strain increment (Fig. 10a).

    Broken grains of the group in the increment / grains of the group existing at the
    start of the increment (taken from the latest snapshot at or before the start; the
    first snapshot if none is earlier). ``snapshot_sizes`` is a list of per-body size
    arrays, one per snapshot strain. Returns ``(bin_centres, probability[n_inc, n_group],
    edges)``; groups with no grains give NaN.
    """
    es = np.asarray(event_strain, float)
    ed = np.asarray(event_parent_size, float)
    ss = np.asarray(snapshot_strain, float)
    edges = _strain_edges(es, increment, end)
    sedges = np.asarray(size_edges, float)
    ng = sedges.size - 1
    prob = np.full((edges.size - 1, ng), np.nan)
    for k in range(edges.size - 1):
        last = k == edges.size - 2  # the last bin includes its right edge, as np.histogram does
        sel = (es >= edges[k]) & ((es <= edges[k + 1]) if last else (es < edges[k + 1]))
        broken, _ = np.histogram(ed[sel], bins=sedges)
        earlier = np.flatnonzero(ss <= edges[k] + 1e-12)
        j = int(earlier[-1]) if earlier.size else int(np.argmin(ss))
        existing, _ = np.histogram(np.asarray(snapshot_sizes[j], float), bins=sedges)
        with np.errstate(invalid="ignore", divide="ignore"):
            prob[k] = np.where(existing > 0, broken / np.maximum(existing, 1), np.nan)
    return 0.5 * (edges[1:] + edges[:-1]), prob, edges


# ---------------------------------------------------------------------------
# Contact network: coordination, strong/weak networks (Fig. 10b, 13-15)
# ---------------------------------------------------------------------------


def merge_contact_points(body_a, body_b, normal, force, point=None):
    """Merge the points of a contact manifold into one contact per body pair.

    NSCD gives up to several points per touching pair; coordination and network measures
    count pairs. Forces are summed; the normal is the unit sum of the point normals weighted
    by their normal forces (plain mean where all are zero); the point is the
    normal-force-weighted mean. Pairs are ordered so that ``a < b`` (normal and force
    flipped where a point had ``a > b``). Returns ``(a, b, normal, force, point)``.
    """
    a = np.asarray(body_a, np.int64)
    b = np.asarray(body_b, np.int64)
    n = np.asarray(normal, float).reshape(-1, 3)
    f = np.asarray(force, float).reshape(-1, 3)
    flip = a > b
    sgn = np.where(flip, -1.0, 1.0)[:, None]
    lo, hi = np.where(flip, b, a), np.where(flip, a, b)
    n, f = n * sgn, f * sgn
    if lo.size == 0:
        p0 = np.zeros((0, 3)) if point is not None else None
        return lo, hi, n, f, p0
    pairs, inv = np.unique(np.stack([lo, hi], axis=1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    m = pairs.shape[0]
    fn = np.maximum(np.einsum("ij,ij->i", f, n), 0.0)
    f_sum = np.zeros((m, 3))
    np.add.at(f_sum, inv, f)
    w_sum = np.zeros(m)
    np.add.at(w_sum, inv, fn)
    n_w = np.zeros((m, 3))
    np.add.at(n_w, inv, n * fn[:, None])
    n_plain = np.zeros((m, 3))
    np.add.at(n_plain, inv, n)
    n_out = np.where((w_sum > 0)[:, None], n_w, n_plain)
    n_out /= np.linalg.norm(n_out, axis=1, keepdims=True)
    p_out = None
    if point is not None:
        p = np.asarray(point, float).reshape(-1, 3)
        cnt = np.zeros(m)
        np.add.at(cnt, inv, 1.0)
        p_w = np.zeros((m, 3))
        np.add.at(p_w, inv, p * fn[:, None])
        p_plain = np.zeros((m, 3))
        np.add.at(p_plain, inv, p)
        p_out = np.where((w_sum > 0)[:, None], p_w / np.maximum(w_sum, 1e-300)[:, None], p_plain / cnt[:, None])
    return pairs[:, 0], pairs[:, 1], n_out, f_sum, p_out


def contact_counts(body_ids, body_a, body_b):
    """Number of contacts of each body in ``body_ids`` (contacts with other ids count once)."""
    ids = np.asarray(body_ids, np.int64)
    order = np.argsort(ids)
    counts = np.zeros(ids.size, np.int64)
    if ids.size == 0:
        return counts
    for col in (np.asarray(body_a, np.int64), np.asarray(body_b, np.int64)):
        pos = np.searchsorted(ids[order], col)
        pos = np.clip(pos, 0, ids.size - 1)
        hit = ids[order][pos] == col
        np.add.at(counts, order[pos[hit]], 1)
    return counts


def remove_rattlers(body_ids, body_a, body_b, *, min_contacts=2, count_walls=False):
    """Iteratively drop rattlers, bodies with fewer than ``min_contacts`` contacts (eq. 14).

    Contacts between two listed bodies count; with ``count_walls`` a contact with an id
    not listed (a wall) also counts towards the listed body's contact number (it holds the
    grain), otherwise it is ignored. Removing a rattler removes its contacts, which can make
    a neighbour a rattler, so the removal repeats until nothing changes. Returns
    ``(kept_mask over body_ids, kept_contact_mask over contacts)``; the contact mask marks
    grain-grain contacts between kept bodies.
    """
    ids = np.asarray(body_ids, np.int64)
    a = np.asarray(body_a, np.int64)
    b = np.asarray(body_b, np.int64)
    kept = np.ones(ids.size, bool)
    a_in, b_in = np.isin(a, ids), np.isin(b, ids)
    live = a_in & b_in & (a != b)
    wall_a = a_in & ~b_in  # contacts of a listed body with a wall
    wall_b = b_in & ~a_in
    n_wall = (
        (
            contact_counts(ids, a[wall_a], np.full(int(wall_a.sum()), -1))
            + contact_counts(ids, np.full(int(wall_b.sum()), -1), b[wall_b])
        )
        if count_walls
        else 0
    )
    while True:
        counts = contact_counts(ids, a[live], b[live]) + n_wall
        drop = kept & (counts < min_contacts)
        if not drop.any():
            break
        kept &= ~drop
        alive_ids = ids[kept]
        live &= np.isin(a, alive_ids) & np.isin(b, alive_ids)
    return kept, live


def mechanical_coordination(body_ids, body_a, body_b, *, count_walls=False):
    """Mechanical coordination number Z_m = 2 N_c / N_p without rattlers (eq. 14, Fig. 13).

    ``body_a, body_b`` list one contact per touching pair (merge manifold points first,
    keep only force-carrying contacts). Rattlers (0 or 1 contact) are removed iteratively;
    N_c counts grain-grain contacts between the remaining N_p grains. ``count_walls``: see
    :func:`remove_rattlers`. The run's ``Zm`` series and Fig. 13 use ``count_walls=True``
    (a wall contact holds a grain: coupling.triaxial.measure.mechanical_coordination_number).
    Returns ``(Z_m, N_c, N_p)``; Z_m is NaN when no body remains.
    """
    kept, live = remove_rattlers(body_ids, body_a, body_b, count_walls=count_walls)
    nc = int(live.sum())
    npart = int(kept.sum())
    return (2.0 * nc / npart if npart else float("nan")), nc, npart


def mean_coordination_by_group(body_ids, sizes, body_a, body_b, *, size_edges):
    """Average contact number of the grains in each size group (Fig. 10b).

    All grains count (rattlers included); contacts with non-grain ids (walls) are ignored.
    Returns an array over groups (NaN for an empty group).
    """
    ids = np.asarray(body_ids, np.int64)
    a = np.asarray(body_a, np.int64)
    b = np.asarray(body_b, np.int64)
    grain = np.isin(a, ids) & np.isin(b, ids)
    counts = contact_counts(ids, a[grain], b[grain]).astype(float)
    sedges = np.asarray(size_edges, float)
    g = np.digitize(np.asarray(sizes, float), sedges) - 1
    out = np.full(sedges.size - 1, np.nan)
    for k in range(out.size):
        sel = g == k
        if sel.any():
            out[k] = counts[sel].mean()
    return out


@dataclass(frozen=True)
class NetworkShares:
    """Strong/weak network statistics of one contact snapshot (Fig. 14-15).

    Strong contacts carry a normal force above the mean ``mean_force`` (N).
    ``particles`` counts grains in contact by type: "os" original grains in the strong
    network (touching at least one strong contact), "ow" original grains only in weak
    contacts, "cs"/"cw" the same for child grains; ``particles_total`` = N_T.
    """

    mean_force: float
    strong_share: float
    weak_share: float
    strong_mean_force: float
    weak_mean_force: float
    n_contacts: int
    particles: dict
    particles_total: int


def strong_weak_networks(normal_force, body_a=None, body_b=None, *, original_ids=None, child_ids=None):
    """Mean contact force, strong (f_n > mean) and weak networks (Fig. 14, 15a).

    ``normal_force`` (N) per contact. With ``body_a/body_b`` and the id sets of original and
    child grains, the grains in contact are also classed into os/ow/cs/cw
    (:class:`NetworkShares`).
    """
    fn = np.asarray(normal_force, float)
    nc = fn.size
    if nc == 0:
        nan = float("nan")
        return NetworkShares(nan, nan, nan, nan, nan, 0, {g: 0 for g in GROUPS}, 0)
    mean = float(fn.mean())
    strong = fn > mean
    parts = {g: 0 for g in GROUPS}
    total = 0
    if body_a is not None and original_ids is not None and child_ids is not None:
        a = np.asarray(body_a, np.int64)
        b = np.asarray(body_b, np.int64)
        orig = np.asarray(original_ids, np.int64)
        child = np.asarray(child_ids, np.int64)
        touching = np.unique(np.concatenate([a, b]))
        in_strong = np.unique(np.concatenate([a[strong], b[strong]]))
        for ids, tag in ((orig, "o"), (child, "c")):
            t = np.intersect1d(ids, touching)
            s = np.isin(t, in_strong)
            parts[tag + "s"] = int(s.sum())
            parts[tag + "w"] = int((~s).sum())
            total += t.size
    return NetworkShares(
        mean_force=mean,
        strong_share=float(strong.mean()),
        weak_share=float(1.0 - strong.mean()),
        strong_mean_force=float(fn[strong].mean()) if strong.any() else float("nan"),
        weak_mean_force=float(fn[~strong].mean()) if (~strong).any() else float("nan"),
        n_contacts=nc,
        particles=parts,
        particles_total=total,
    )


def network_membership(body_ids, body_a, body_b, normal_force):
    """Per-body network membership (Fig. 15b): ``(in_contact, in_strong)`` boolean masks.

    A body is in the strong network when it carries at least one contact whose normal
    force exceeds the mean over all listed contacts.
    """
    ids = np.asarray(body_ids, np.int64)
    a = np.asarray(body_a, np.int64)
    b = np.asarray(body_b, np.int64)
    fn = np.asarray(normal_force, float)
    strong = fn > fn.mean() if fn.size else np.zeros(0, bool)
    in_contact = np.isin(ids, np.concatenate([a, b]))
    in_strong = np.isin(ids, np.concatenate([a[strong], b[strong]]))
    return in_contact, in_strong


# ---------------------------------------------------------------------------
# Fabric and stress tensors (eq. 15-19, Fig. 16-18)
# ---------------------------------------------------------------------------


def fabric_tensor(normals, *, weights=None, count=None):
    """Fabric tensor Φ_ij = (1/N_c) Σ_c w_c n_i n_j (eq. 16); w = 1 unless given.

    ``count`` replaces N_c in the normalisation (used for group contributions that sum to
    the whole).
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    w = np.ones(n.shape[0]) if weights is None else np.asarray(weights, float)
    denom = n.shape[0] if count is None else count
    if denom == 0:
        return np.full((3, 3), np.nan)
    return np.einsum("c,ci,cj->ij", w, n, n) / denom


def deviatoric_anisotropy(phi, *, trace=None):
    """a_ij = (15/2) Φ'_ij with Φ' = Φ − (tr/3) I (eq. 18). ``trace`` defaults to tr Φ."""
    phi = np.asarray(phi, float)
    tr = np.trace(phi) if trace is None else trace
    return 7.5 * (phi - tr / 3.0 * np.eye(3))


def anisotropy_magnitude(a):
    """A = sqrt(3/2 a_ij a_ij) (eq. 18)."""
    a = np.asarray(a, float)
    return float(np.sqrt(1.5 * np.sum(a * a)))


def fabric_anisotropy(normals):
    """Degree of contact normal anisotropy A_c (eq. 16-18, Fig. 18); 0 for isotropy.

    For normals distributed as E(n) = (1 + a_ij n_i n_j)/(4π) with a deviatoric, the
    fabric is Φ = I/3 + (2/15) a, so this returns sqrt(3/2 a:a). For finite isotropic
    samples of N normals, E[A_c²] = 56.25/N.
    """
    return anisotropy_magnitude(deviatoric_anisotropy(fabric_tensor(normals)))


def force_fabric_anisotropy(normals, normal_force):
    """Force analogue of A_c: the fabric weighted by normal force, Φ^f = Σ f_n n n / Σ f_n.

    a^f = (15/2) Φ^f' and A_f = sqrt(3/2 a^f:a^f) (eq. 18 with force weights); combines
    normal and force anisotropy (to first order A_f ≈ A_c + A_n).
    """
    fn = np.asarray(normal_force, float)
    phi = fabric_tensor(normals, weights=fn / fn.mean())
    return anisotropy_magnitude(deviatoric_anisotropy(phi))


def contact_stress(force, branch, volume):
    """Average stress from contacts σ_ij = (1/V) Σ_c f_i^c d_j^c (eq. 15), Pa.

    ``force`` (N, force of a on b), ``branch`` (m, centre of a to centre of b), ``volume``
    (m³, of the assembly). Compression positive. Not symmetrised.
    """
    f = np.asarray(force, float).reshape(-1, 3)
    d = np.asarray(branch, float).reshape(-1, 3)
    return np.einsum("ci,cj->ij", f, d) / float(volume)


def tensor_invariants(sigma):
    """p' = σ_kk/3 and q = sqrt(3/2 σ'_ij σ'_ij) of a stress tensor (eq. 17)."""
    s = 0.5 * (np.asarray(sigma, float) + np.asarray(sigma, float).T)
    p = np.trace(s) / 3.0
    dev = s - p * np.eye(3)
    return float(p), float(np.sqrt(1.5 * np.sum(dev * dev)))


def contact_groups(body_a, body_b, normal_force, original_ids, *, mean_force=None):
    """Group label of each contact for eq. 19: "os", "ow", "cs", "cw".

    "o*": both bodies are original grains (unbroken, from the initial packing); "c*": at
    least one is a child grain (anything not in ``original_ids``: the caller passes only
    grain-grain contacts). "*s": normal force above the mean (``mean_force``, default the
    mean of ``normal_force``), "*w" otherwise.
    """
    fn = np.asarray(normal_force, float)
    mean = float(fn.mean()) if mean_force is None else float(mean_force)
    orig = np.asarray(original_ids, np.int64)
    both_orig = np.isin(np.asarray(body_a, np.int64), orig) & np.isin(np.asarray(body_b, np.int64), orig)
    strong = fn > mean
    labels = np.empty(fn.size, dtype="<U2")
    labels[both_orig & strong] = "os"
    labels[both_orig & ~strong] = "ow"
    labels[~both_orig & strong] = "cs"
    labels[~both_orig & ~strong] = "cw"
    return labels


def stress_decomposition(force, branch, volume, labels):
    """σ = σ_os + σ_ow + σ_cs + σ_cw (eq. 19): eq. 15 summed over each contact group.

    Returns a dict group → 3×3 tensor (Pa) and "total"; the groups sum to the total.
    """
    f = np.asarray(force, float).reshape(-1, 3)
    d = np.asarray(branch, float).reshape(-1, 3)
    out = {g: contact_stress(f[labels == g], d[labels == g], volume) for g in GROUPS}
    out["total"] = contact_stress(f, d, volume)
    return out


def fabric_decomposition(normals, labels):
    """Fabric contributions of the contact groups, Φ_g = (1/N_c) Σ_{c∈g} n n (Fig. 18b).

    Normalised by the total N_c so that Σ_g Φ_g = Φ; ``a_g = (15/2)(Φ_g − tr Φ_g/3 I)``
    then sums to a. Returns dict group → (Φ_g, a_g, own A_c of the group alone).
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    out = {}
    for g in GROUPS:
        sel = labels == g
        phi_g = fabric_tensor(n[sel], count=n.shape[0])
        a_g = deviatoric_anisotropy(phi_g)
        own = fabric_anisotropy(n[sel]) if sel.any() else float("nan")
        out[g] = (phi_g, a_g, own)
    return out


def projected_deviator(part, total, *, scale=1.5):
    """Additive share of a part tensor in the magnitude of the total's deviator.

    X_g = scale · (part' : total') / |total| with |total| = sqrt(scale · total':total'),
    so Σ_g X_g = |total| when the parts sum to the total. With scale = 3/2 this splits
    q = sqrt(3/2 σ':σ') (eq. 17) into q_os + q_ow + q_cs + q_cw (Fig. 17a) and, applied
    to a_g, A_c into A_c^os ... A_c^cw (Fig. 18b).
    """
    p = 0.5 * (np.asarray(part, float) + np.asarray(part, float).T)
    t = 0.5 * (np.asarray(total, float) + np.asarray(total, float).T)
    pd_ = p - np.trace(p) / 3.0 * np.eye(3)
    td = t - np.trace(t) / 3.0 * np.eye(3)
    mag = np.sqrt(scale * np.sum(td * td))
    return float(scale * np.sum(pd_ * td) / mag) if mag > 0 else 0.0


def rose_diagram(normals, normal_force=None, *, n_polar=12, n_azimuth=24):
    """3D rose-diagram data of contact normals and forces (Fig. 16).

    Directions are binned on the unit sphere in equal-area cells (uniform in cos θ and in
    azimuth); each contact counts in both n and −n. Returns a dict with ``cos_theta_edges``,
    ``azimuth_edges``, ``density`` (fraction of contacts per cell / isotropic fraction, 1
    everywhere for isotropy) and ``mean_force`` (mean normal force in the cell / mean over
    all contacts, NaN in empty cells; only when ``normal_force`` is given).
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    both = np.concatenate([n, -n])
    ct_edges = np.linspace(-1.0, 1.0, n_polar + 1)
    az_edges = np.linspace(-np.pi, np.pi, n_azimuth + 1)
    ct = np.clip(both[:, 2], -1.0, 1.0)
    az = np.arctan2(both[:, 1], both[:, 0])
    counts, _, _ = np.histogram2d(ct, az, bins=[ct_edges, az_edges])
    cells = n_polar * n_azimuth
    out = {
        "cos_theta_edges": ct_edges,
        "azimuth_edges": az_edges,
        "density": counts / both.shape[0] * cells if both.shape[0] else counts,
    }
    if normal_force is not None:
        fn = np.asarray(normal_force, float)
        fb = np.concatenate([fn, fn])
        fsum, _, _ = np.histogram2d(ct, az, bins=[ct_edges, az_edges], weights=fb)
        with np.errstate(invalid="ignore", divide="ignore"):
            out["mean_force"] = np.where(counts > 0, fsum / np.maximum(counts, 1), np.nan) / fn.mean()
    return out


def friction_utilisation(force, normal, friction):
    """Friction utilisation ratio |F_t|/(μ F_n) per contact (004, Fig. 12 there).

    ``force`` (N), unit ``normal``, ``friction`` μ (scalar or per contact). Contacts with
    F_n ≤ 0 or μ = 0 give NaN. Values lie in [0, 1] for a solution inside the Coulomb cone.
    """
    f = np.asarray(force, float).reshape(-1, 3)
    n = np.asarray(normal, float).reshape(-1, 3)
    fn = np.einsum("ij,ij->i", f, n)
    ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
    mu = np.broadcast_to(np.asarray(friction, float), fn.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((fn > 0) & (mu > 0), ft / (mu * fn), np.nan)


# ---------------------------------------------------------------------------
# Weibull statistics (002 eq. 1-3)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class WeibullFit:
    """Weibull fit P_s = exp(−(σ/σ0)^m): modulus ``m``, characteristic ``sigma0`` (Pa)."""

    m: float
    sigma0: float
    sigma_sorted: np.ndarray
    survival: np.ndarray


def weibull_fit(strengths):
    """Weibull modulus and σ0 by mean rank (002 eq. 1-3).

    Strengths sorted ascending get P_s,i = 1 − i/(N+1); a least-squares line of
    ln ln(1/P_s) against ln σ has slope m and intercept −m ln σ0.
    """
    s = np.sort(np.asarray(strengths, float))
    n = s.size
    if n < 2:
        raise ValueError("weibull_fit needs at least two strengths")
    ps = 1.0 - np.arange(1, n + 1) / (n + 1.0)
    y = np.log(np.log(1.0 / ps))
    x = np.log(s)
    a = np.vstack([x, np.ones_like(x)]).T
    (m, c), *_ = np.linalg.lstsq(a, y, rcond=None)
    return WeibullFit(m=float(m), sigma0=float(np.exp(-c / m)), sigma_sorted=s, survival=ps)
