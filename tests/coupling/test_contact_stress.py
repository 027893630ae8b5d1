"""The device-summed Christoffersen stress (eq. 15) equals the host formula on a loaded packing."""

from __future__ import annotations

import numpy as np

from coupling.sim.simulation import Simulation
from coupling.sim.scene import scene_from_dict
from coupling.triaxial.specimen import loose_specimen
from coupling.triaxial.protocol import NWALLS, ConsolidationProtocol, contact_stress_device
from coupling.triaxial import measure as M


def test_device_contact_stress_matches_host(device):
    scene = scene_from_dict(
        {
            "name": "cs",
            "seed": 2,
            "specimen": {"count": 60, "min_consolidation_steps": 100},
            "nscd": {"iterations": 100, "device": device},
            "triaxial": {"sigma3": 1.5e6, "b": 0.5},
        }
    )
    loose = loose_specimen(scene)
    sim = Simulation.from_specimen(scene, loose, device=device, platen_kinematic=False)
    proto = ConsolidationProtocol(scene, sim)
    for _ in range(150):
        proto.before_step()
        sim.step()
        proto.after_step()
    c = sim.contacts_numpy()
    pos, _ = sim.grain_poses()
    X = np.zeros((sim.model.body_count, 3))
    X[NWALLS:] = pos
    a, b = c["body_a"].astype(np.int64), c["body_b"].astype(np.int64)
    f, p = c["force"].astype(np.float64), c["point"].astype(np.float64)
    ga, gb = a >= NWALLS, b >= NWALLS
    host = M.contact_stress(
        sim.box_volume(), np.concatenate([f[gb], -f[ga]]), np.concatenate([X[b[gb]] - p[gb], X[a[ga]] - p[ga]])
    )
    assert np.abs(host).max() > 1e5  # the packing carries load (Pa)
    dev = contact_stress_device(sim)
    np.testing.assert_allclose(dev, host, rtol=1e-5, atol=1e-6 * np.abs(host).max())
