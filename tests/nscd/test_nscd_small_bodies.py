"""Sub-millimetre bodies with full (off-diagonal) inertia tensors.

For a 0.3 mm grain at the paper's scaled density the entries of I⁻¹ are ~1e16 and
det(I⁻¹) overflows float32; the gyroscopic term ω × Iω must still be right. A free
torque-free body conserves its world angular momentum L = R I_b Rᵀ ω (Euler's equations):
semi-implicit Euler keeps it to first order in dt, here to 1e-5 relative over 100 steps.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from nscd.collision import CollisionPipeline
from nscd.model import ModelBuilder
from nscd.solver import SolverPGS


def test_small_body_with_full_inertia_conserves_angular_momentum(device):
    d = 0.3e-3
    mass = 79500.0 * d**3
    inertia = np.array([[1.0, 0.3, 0.1], [0.3, 2.0, 0.2], [0.1, 0.2, 1.5]]) * mass * d * d / 10.0
    w0 = np.array([50.0, -20.0, 10.0])
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_bodies(positions=[[0.0, 0.0, 0.0]], masses=[mass], inertias=inertia[None], angular_velocities=w0[None])
    b.add_shapes_sphere(bodies=[0], radii=[d / 2])
    model = b.finalize(device)
    state = model.state()
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity)
    for _ in range(100):
        pipeline.collide(state, contacts)
        solver.step(state, state, contacts, 1.0e-5)
    w = state.body_w.numpy()[0].astype(np.float64)
    q = state.body_q.numpy()[0].astype(np.float64)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(q))
    rot = Rotation.from_quat(q[3:7]).as_matrix()
    L = rot @ inertia @ rot.T @ w
    L0 = inertia @ w0
    assert np.linalg.norm(L - L0) / np.linalg.norm(L0) < 1e-5
    # the off-diagonal inertia makes ω precess: it must not stay constant
    assert np.linalg.norm(w - w0) > 1e-3 * np.linalg.norm(w0)
