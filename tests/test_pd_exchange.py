"""coupling.pd_exchange: the device label propagation and the host scipy components give the
same fragment decisions (the CUDA path, checked here on the CPU)."""
from __future__ import annotations

import math

import numpy as np

from coupling.pd_exchange import GrainLoadCase, analyse_grains


def _cases(factors, d=1.0e-3, gc=15.0, E=100.0e9, kappa=1.7):
    r = 0.5 * d
    unit = d**1.5 * math.sqrt(E * gc)
    return [GrainLoadCase(body_id=i, volume=math.pi / 6 * d**3, gc=gc, position=np.zeros(3),
                          orientation=np.array([0, 0, 0, 1.0]), points=[[0, 0, r], [0, 0, -r]],
                          forces=[[0, 0, -k * kappa * unit], [0, 0, k * kappa * unit]], radius=r)
            for i, k in enumerate(factors)]


def test_device_and_host_components_agree(device):
    kw = dict(youngs_modulus=100.0e9, poisson_ratio=0.15, density=2650.0, spacing_ratio=0.15, horizon_ratio=3.015,
              loading_rate=1.6e6, load_step_time=6.25e-6, iterations_per_load_step=300, device=device)
    out = [analyse_grains(_cases([0.5, 3.0]), labels_on_device=flag, **kw) for flag in (False, True)]
    broken = [[g.broken for g in r.grains] for r in out]
    assert broken[0] == broken[1]
    assert broken[0][1] and not broken[0][0]  # 3 × the estimate splits, half of it does not
    if device != "cpu":
        # CUDA: float atomics make two runs' break histories differ (an H100 gave 1550 against
        # 1750 iterations, 5 against 2 fragments), so only the decisions above are compared; the
        # labelling itself is compared on one state in tests/test_pd_solver.py
        return
    for a, b in zip(out[0].grains, out[1].grains):
        assert len(a.fragments) == len(b.fragments)
        np.testing.assert_allclose([f.volume for f in a.fragments], [f.volume for f in b.fragments], rtol=1e-12)
    assert out[0].iterations == out[1].iterations

