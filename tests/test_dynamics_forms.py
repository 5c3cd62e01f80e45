"""The written-out chain dynamics (the cost's hot path) equal the matrix form.

The matrix form (``link_motion``, ``generalized_forces``, ``ground_wrench``,
``double_support_torques``) is the one checked against MuJoCo in
test_mujoco.py; here the fast form must agree with it sample by sample.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped import dynamics as dyn
from edaq_jax.biped.model import BipedModel

# float64 round-off over sums of ~20 terms of size O(10) N m.
_ATOL = 1e-12

MODELS = [
    BipedModel.paper(),
    BipedModel(heel_length_m=0.03, toe_length_m=0.08, thigh_length_m=0.1, torso_mass_kg=1.5),
]


@pytest.mark.parametrize("model", MODELS, ids=["paper", "asymmetric"])
def test_chain_dynamics_matches_matrix_form(x64, model):
    rng = np.random.default_rng(7)
    th = jnp.asarray(rng.uniform(-0.8, 0.8, (12, 6)))
    dth = jnp.asarray(rng.uniform(-3, 3, (12, 6)))
    ddth = jnp.asarray(rng.uniform(-30, 30, (12, 6)))
    chain = dyn.chain_dynamics(model, th, dth, ddth)
    for i in range(th.shape[0]):
        motion = dyn.link_motion(model, th[i], dth[i], ddth[i])
        gen = dyn.generalized_forces_from_motion(model, motion)
        wrench = dyn.ground_wrench(model, motion)
        kin = dyn.forward_kinematics(model, th[i])
        np.testing.assert_allclose(chain.generalized[i], gen, atol=_ATOL)
        np.testing.assert_allclose(
            chain.tau[i], dyn.inverse_dynamics(model, th[i], dth[i], ddth[i]), atol=_ATOL
        )
        np.testing.assert_allclose(chain.force[i], wrench.force, atol=_ATOL)
        np.testing.assert_allclose(chain.zmp_numerator[i], wrench.zmp_numerator, atol=_ATOL)
        np.testing.assert_allclose(chain.kinematics.link_pos[i], motion.pos, atol=_ATOL)
        for name in ("hip", "torso_top", "swing_ankle", "swing_sole", "swing_heel", "swing_toe"):
            np.testing.assert_allclose(
                getattr(chain.kinematics, name)[i], getattr(kin, name), atol=_ATOL
            )
        tau_ds, lam = dyn.double_support_torques(model, th[i], gen)
        tau_ds2, lam2 = dyn.double_support_from_chain(
            model, chain.tau[i], chain.sin[i], chain.cos[i]
        )
        np.testing.assert_allclose(tau_ds2, tau_ds, atol=_ATOL)
        np.testing.assert_allclose(lam2, lam, atol=1e-10)  # wrench: 3x3 solve amplifies
