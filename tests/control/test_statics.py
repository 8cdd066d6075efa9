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


def test_the_gravity_kernel_agrees_with_the_numpy_reference():
    from control.kinematics import HOME_Q, geometry_array, leg_gravity_kernel, link_masses
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = HOME_Q + rng.uniform(-0.6, 0.6, 12)
        tau = np.full(12, 0.25)
        leg_gravity_kernel(q, geometry_array(), link_masses(), tau)
        assert np.allclose(tau - 0.25, leg_gravity_torques(q), atol=1e-12)


def test_the_stand_up_command_matches_the_numpy_reference():
    from control.kinematics import inverse, jacobian, stance_torques
    from control.standup import StandUp
    ctl = StandUp(0.14, 2.0, 1.0, 1.0, (7.5, 7.5, 6.7), (0.32, 0.32, 0.32), 2.75)
    ctl.step(None, 0.0)
    for t in (0.1, 0.8, 1.3, 2.5, 3.6, 4.0):
        feet, vel = ctl._scheduled_feet(t)
        cmd = ctl.step(None, t)
        q, ok = inverse(feet)
        assert ok.all() and np.allclose(cmd.q, q, atol=1e-9)
        qd = np.linalg.solve(jacobian(q), vel[..., None]).reshape(-1)
        assert np.allclose(cmd.qd, qd, atol=1e-9)
        f = np.zeros((4, 3))
        f[:, 2] = 2.75 * 9.81 / 4
        assert np.allclose(cmd.tau_ff, stance_torques(q, f) + leg_gravity_torques(q), atol=1e-9)
