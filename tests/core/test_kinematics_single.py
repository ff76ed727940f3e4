"""The five-bar's one-configuration fast path (plain floats) equals the vectorised maths."""

from __future__ import annotations

import numpy as np

from rehabdata.config import Config
from rehabdata.kinematics import robot_from_config


def test_single_configuration_matches_the_batch():
    r = robot_from_config(Config().robot)
    rng = np.random.default_rng(1)
    q = np.column_stack([rng.uniform(0.3, 3.0, 3000), rng.uniform(-0.7, 1.8, 3000)])
    q = np.vstack([q, [[1.0, 1.0], [2.9, -0.6], [np.nan, 0.3], [0.2, 2.0]]])
    fk, jx, da = r.forward_kinematics(q), r.jacobian(q), r.distal_angles(q)
    for i, qi in enumerate(q):
        for one, batch, tol in (
            (r.forward_kinematics(qi), fk[i], 1e-12),
            (r.jacobian(qi), jx[i], 1e-9),
            (r.distal_angles(qi), da[i], 1e-6),
            (r.forward_kinematics(list(qi)), fk[i], 1e-12),
            (r.forward_kinematics(qi[None]), fk[i : i + 1], 1e-12),
            (r.jacobian(qi[None]), jx[i : i + 1], 1e-9),
            (r.distal_angles(qi[None]), da[i : i + 1], 1e-6),
        ):
            assert one.shape == batch.shape
            np.testing.assert_array_equal(np.isnan(one), np.isnan(batch))
            np.testing.assert_allclose(one, batch, rtol=tol, atol=tol, equal_nan=True)
