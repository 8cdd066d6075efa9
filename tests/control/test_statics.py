import numpy as np

from control.kinematics import HOME_Q, _chain
from control.statics import leg_gravity_torques
from firmware_iface.robot import BODY, LITTLEDOG


def leg_potential_energy(q):
    foot, hips, op, kn, *_ = _chain(q, LITTLEDOG)
    z = (BODY.hip_mass_kg * 0.5 * (hips + op)[:, 2] + BODY.upper_mass_kg * 0.5 * (op + kn)[:, 2]
         + (BODY.lower_mass_kg + BODY.foot_mass_kg) * 0.5 * (kn + foot)[:, 2])
    return 9.81 * z          # per leg


def test_holding_torque_is_the_gradient_of_potential_energy():
    """Static balance: the motors must supply τ = ∂V/∂q for the leg's own links."""
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(20):
        q = HOME_Q + rng.uniform(-0.4, 0.4, 12)
        tau = leg_gravity_torques(q)
        for j in range(12):
            dq = np.zeros(12)
            dq[j] = eps
            dV = (leg_potential_energy(q + dq) - leg_potential_energy(q - dq))[j // 3] / (2 * eps)
            assert abs(tau[j] - dV) < 1e-7, (j, tau[j], dV)


def test_no_leg_mass_no_torque():
    light = BODY.__class__(hip_mass_kg=0.0, upper_mass_kg=0.0, lower_mass_kg=0.0, foot_mass_kg=0.0)
    assert np.abs(leg_gravity_torques(HOME_Q, body=light)).max() == 0.0
