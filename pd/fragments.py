"""Fragments of broken grains: connected components of the intact-bond graph.

A point whose damage φ = 1 − Σμw/Σw reaches ``crushed_damage`` is comminuted material
(it has lost most of its family; at the lattice scale it is powder) and is not linked to its
neighbours, so it falls into the fines. Labels come from min-label propagation in a Warp kernel (:mod:`pd.fragments_kernels`),
iterated until no label changes. Components are then grouped per grain on the host; pieces
with volume < ``fines_fraction`` (default 3 %) of the parent's PD volume are *fines*: counted
and their volume recorded, never dropped, so Σ fragment volumes + fines volume = grain volume.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from pd import fragments_kernels as FK

__all__ = ["fragment_labels", "find_fragments", "GrainFragments", "component_summary", "ComponentSummary"]


def _device_labels(
    model, state, selected, *, crushed_damage: float = 1.0, max_sweeps: int = 100000, counts: dict | None = None
):
    """Component labels (device int32 array) of the points of the grains with ``selected[g]`` ≠ 0
    (device int32 per grain); the other points keep label_i = i. Sweeps go in blocks of 4 per host
    read of their flags (pd.fragments_kernels.propagate_labels_kernel). ``counts``: its "sweeps"
    (that ran) and "reads" are increased by this labelling's."""
    d = model.device
    n = model.point_count
    block = 4  # sweeps per host read of the flags
    labels = wp.empty(n, dtype=wp.int32, device=d)
    start = np.zeros(block + 1, dtype=np.int32)
    start[0] = 1
    changed = wp.array(start, dtype=wp.int32, device=d)  # changed[s]: sweep s of the block lowered a label
    wp.launch(FK.init_labels_kernel, dim=n, inputs=[], outputs=[labels], device=d)
    for _ in range(max_sweeps):
        for s in range(1, block + 1):
            wp.launch(
                FK.propagate_labels_kernel,
                dim=n,
                inputs=[
                    model.bond_slot_stride,
                    model.bond_point_stride,
                    model.bond_slot_count,
                    model.point_grain,
                    model.bond_neighbor,
                    selected,
                    float(crushed_damage),
                    state.bond_intact,
                    state.damage,
                    s,
                ],
                outputs=[labels, changed],
                device=d,
            )
        flags = changed.numpy()
        worked = int(np.argmin(flags[1:])) + 1 if not flags[1:].all() else block  # sweeps that ran
        if counts is not None:
            counts["sweeps"] = counts.get("sweeps", 0) + worked
            counts["reads"] = counts.get("reads", 0) + 1
        if not flags[block]:
            break
        changed.assign(start)
    else:  # pragma: no cover - bounded by the graph diameter
        raise RuntimeError("fragment label propagation did not converge")
    return labels


def fragment_labels(model, state, *, crushed_damage: float = 1.0, max_sweeps: int = 100000) -> np.ndarray:
    """Per-point component label (int32, the smallest point index of its component).

    Points with damage φ ≥ ``crushed_damage`` (1.0 = off) count as comminuted: they are not
    linked to anything and so end up as fines."""
    every = wp.array(np.ones(model.grain_count, dtype=np.int32), dtype=wp.int32, device=model.device)
    return _device_labels(model, state, every, crushed_damage=crushed_damage, max_sweeps=max_sweeps).numpy()


@dataclass
class ComponentSummary:
    """Per grain, from one labelling on the device (:func:`component_summary`): only G-sized
    counts come to the host; a grain's point mask only when asked for."""

    major_count: np.ndarray  #: (G,) major components per grain (0 for grains not asked for)
    minor_points: np.ndarray  #: (G,) points outside the major components
    point_major: "wp.array"  #: (P,) uint8 on the device: 1 = in a major component
    model: object
    sweeps: int = 0  #: label propagation sweeps that ran (those after a sweep that changed nothing exit at once)

    def major_masks(self, grains) -> dict:
        """{g: bool mask over grain g's points (in a major component)} (one device read)."""
        grains = [int(g) for g in grains]
        if not grains:
            return {}
        major = self.point_major.numpy()
        return {g: major[self.model.grain_slice(g)] != 0 for g in grains}


def component_summary(
    model, state, grains, *, fines_fraction: float = 0.03, crushed_damage: float = 1.0
) -> ComponentSummary:
    """Major components (≥ ``fines_fraction`` of the grain's points, the rule of
    :func:`find_fragments`) of ``grains`` on the device: label propagation over those grains'
    points only, component sizes and per-grain counts by atomics; the host reads 2·G integers."""
    d = model.device
    G = model.grain_count
    sel = np.zeros(G, dtype=np.int32)
    sel[np.asarray(list(grains), dtype=np.int64)] = 1
    selected = wp.array(sel, dtype=wp.int32, device=d)
    tally = {}
    labels = _device_labels(model, state, selected, crushed_damage=crushed_damage, counts=tally)
    counts = np.diff(np.asarray(model.host_grain_point_start, dtype=np.int64))
    # smallest major component in points: ceil(f · n) (one volume h³ per point of a grain)
    need = np.maximum(np.ceil(fines_fraction * counts * (1.0 - 1e-12)), 0).astype(np.int32)
    n = model.point_count
    size = wp.zeros(n, dtype=wp.int32, device=d)
    wp.launch(FK.component_size_kernel, dim=n, inputs=[model.point_grain, selected, labels], outputs=[size], device=d)
    point_major = wp.zeros(n, dtype=wp.uint8, device=d)
    major_count = wp.zeros(G, dtype=wp.int32, device=d)
    minor_points = wp.zeros(G, dtype=wp.int32, device=d)
    wp.launch(
        FK.component_major_kernel,
        dim=n,
        inputs=[model.point_grain, selected, wp.array(need, dtype=wp.int32, device=d), labels, size],
        outputs=[point_major, major_count, minor_points],
        device=d,
    )
    return ComponentSummary(
        major_count=major_count.numpy().astype(np.int64),
        minor_points=minor_points.numpy().astype(np.int64),
        point_major=point_major,
        model=model,
        sweeps=int(tally["sweeps"]),
    )


@dataclass
class GrainFragments:
    """Components of one grain, sorted by volume (largest first)."""

    grain: int
    grain_volume: float  # Σ V_i of the grain (m³)
    point_fragment: np.ndarray  # per point of the grain: fragment index (0 = largest), or −1 for fines
    point_component: np.ndarray  # per point: component index (all components, 0 = largest)
    component_volumes: np.ndarray  # all components (m³), descending
    fragment_volumes: np.ndarray  # components ≥ fines_fraction · grain_volume (m³)
    fines_volume: float  # Σ of the smaller components (m³)
    fines_count: int

    @property
    def n_fragments(self) -> int:
        return int(len(self.fragment_volumes))

    @property
    def fines_fraction(self) -> float:
        return self.fines_volume / self.grain_volume

    def fragment_points(self, k: int, model) -> np.ndarray:
        """Reference positions (m) of fragment k's points."""
        sl = model.grain_slice(self.grain)
        return model.host_point_x[sl][self.point_fragment == k]


def _reattach(
    model, state, g: int, comp: np.ndarray, nmaj: int, cut: np.ndarray, intact: np.ndarray, rounds: int = 8
) -> np.ndarray:
    """Fragment index per point of grain g after comminuted points (``cut``) join the major
    fragment (comp < nmaj) they hold the most intact bonds to; repeated ``rounds`` times so a
    chain of comminuted points follows the one that joined; the others stay −1 (fines)."""
    src, dst, slot = _local_bonds(model, g)
    keep = cut[src] & (intact[slot] != 0)
    src, dst = src[keep], dst[keep]
    frag = np.where((comp < nmaj) & ~cut, comp, -1)
    for _ in range(rounds):
        e = (frag[src] < 0) & (frag[dst] >= 0)
        if not e.any():
            break
        votes = np.zeros((len(frag), nmaj), dtype=np.int32)
        np.add.at(votes, (src[e], frag[dst[e]]), 1)
        take = (frag < 0) & (votes.max(axis=1) > 0)
        frag[take] = np.argmax(votes[take], axis=1)  # ties: the larger fragment (lower index)
    return frag


def _local_bonds(model, g: int):
    """(src, dst) local point indices and flat slot index of grain g's bonds (not cached per
    grain: a batch holds many grains of one topology)."""
    sl = model.grain_slice(g)
    blk = model._topologies[model._grain_topology[g]].slots
    k, i = np.nonzero(blk >= 0)
    return i.astype(np.int64), blk[k, i].astype(np.int64), model.slot_index(k, sl.start + i)


def find_fragments(
    model, state, *, fines_fraction: float = 0.03, crushed_damage: float = 1.0, labels=None
) -> list[GrainFragments]:
    """Fragments of every grain of ``model`` in ``state`` (see :func:`fragment_labels`).

    With ``crushed_damage`` < 1, points whose damage reaches it (crack-band material that has
    lost most of its family) are cut out of the graph, so a crack band that still holds a few
    bonds does not join the pieces on either side; the major components of what remains are the
    fragments, and each cut point then joins the fragment it holds the most intact bonds to
    (crack-band material stays on a crack face). Cut points bonded to no fragment, and the minor
    components, are the fines."""
    if labels is None:
        labels = fragment_labels(model, state, crushed_damage=crushed_damage)
    damage = state.damage.numpy() if crushed_damage < 1.0 else None
    intact = None
    out = []
    for g in range(model.grain_count):
        sl = model.grain_slice(g)
        lab = labels[sl]
        vol = model.host_point_volume[sl]
        uniq, inv = np.unique(lab, return_inverse=True)
        cvol = np.bincount(inv, weights=vol, minlength=len(uniq))
        order = np.argsort(-cvol, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        comp = rank[inv]
        cvol = cvol[order]
        gvol = float(vol.sum())
        major = cvol >= fines_fraction * gvol
        nmaj = int(major.sum())  # sorted descending → majors are the first nmaj
        frag = np.where(comp < nmaj, comp, -1)
        cut = damage[sl] >= crushed_damage if damage is not None and nmaj > 0 else None
        if cut is not None and cut.any():
            if intact is None:
                intact = state.bond_intact.numpy()
            frag = _reattach(model, state, g, comp, nmaj, cut, intact)
            fvol = np.bincount(frag[frag >= 0], weights=vol[frag >= 0], minlength=nmaj)
            forder = np.argsort(-fvol, kind="stable")
            frank = np.empty_like(forder)
            frank[forder] = np.arange(nmaj)
            frag = np.where(frag >= 0, frank[np.maximum(frag, 0)], -1)
            fines = frag < 0
            pieces, piece = np.unique(lab[fines], return_inverse=True)  # a cut point is its own label
            comp = frag.copy()
            comp[fines] = nmaj + piece
            cvol = np.bincount(comp, weights=vol, minlength=nmaj + len(pieces))
            fvol, fines_volume, fines_count = fvol[forder].copy(), float(vol[fines].sum()), int(len(pieces))
        else:
            fvol, fines_volume, fines_count = cvol[:nmaj].copy(), float(cvol[nmaj:].sum()), int(len(cvol) - nmaj)
        out.append(
            GrainFragments(
                grain=g,
                grain_volume=gvol,
                point_fragment=frag,
                point_component=comp,
                component_volumes=cvol,
                fragment_volumes=fvol,
                fines_volume=fines_volume,
                fines_count=fines_count,
            )
        )
    return out
