"""The planner's motion envelope (colibri_dock/planning/limits.py): a velocity command's rest
position, as the safety layer predicts it (held for the TTL, then braked), stays inside the soft
joint range: at a limit the planner slows to a stop instead of the safety layer refusing it (the
randomized looks' `predicted_workspace` stops: a wrong axis turning joint b into its limit)."""

import dataclasses

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import make_T
from colibri_dock.planning.limits import PlannerLimits, range_scale

KIN = Kinematics()
LIM = PlannerLimits.from_kinematics(KIN)
TTL = 0.07


def _rest(q, qdot):
    return q + qdot * TTL + np.sign(qdot) * qdot ** 2 / (2.0 * LIM.a_limit)


def test_the_scaled_command_comes_to_rest_inside_the_range_and_is_untouched_away_from_it():
    rng = np.random.default_rng(3)
    for _ in range(500):
        q = rng.uniform(LIM.q_lo, LIM.q_hi)
        qdot = rng.normal(0.0, 1.0, 5) * LIM.v_limit
        s = range_scale(LIM, q, qdot, TTL)
        assert 0.0 <= s <= 1.0
        rest = _rest(q, s * qdot)
        assert np.all(rest <= LIM.q_hi + 1e-9) and np.all(rest >= LIM.q_lo - 1e-9)
        if np.all((_rest(q, qdot) <= LIM.q_hi) & (_rest(q, qdot) >= LIM.q_lo)):
            assert s == 1.0                       # nothing to keep in: the command as it was
    q = LIM.q_hi.copy()
    assert range_scale(LIM, q, np.array([0, 0, 0, 0.2, 0]), TTL) == 0.0    # at the limit, outwards: stop
    assert range_scale(LIM, q, np.array([0, 0, 0, -0.2, 0]), TTL) == 1.0   # inwards: free


def test_the_planner_turning_the_tool_into_a_soft_limit_slows_to_rest_there():
    from colibri_core.camera import CameraModel
    from colibri_core.config import default_config_path
    from colibri_core.schemas import load_trocar_config
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.config import DockConfig
    from colibri_dock.planning import StagedPlanner

    q = KIN.inverse(make_T(np.eye(3), [0.0, 0.0, 8.0]))
    q[4] = 0.0
    limits = dataclasses.replace(LIM, q_hi=np.where(np.arange(5) == 4, 0.03, LIM.q_hi))   # joint b: 0.03 rad
    planner = StagedPlanner(DockConfig(), KIN, CameraModel.from_yaml(default_config_path("camera.yaml")),
                            load_transform_yaml(default_config_path("hand_eye.yaml")), load_trocar_config().trocar,
                            limits)
    target = KIN.forward(q + np.array([0, 0, 0, 0, 0.3]))[:3, 2]            # the axis that needs b = 0.3
    planner._last_now, seen_b = 0.0, []
    for k in range(200):                                                    # an ideal robot, 30 Hz
        qdot = planner._servo(q, np.zeros(3), target, 1.0)
        assert _rest(q, qdot)[4] <= 0.03 + 1e-9, (k, q[4], qdot[4])
        planner._qdot_prev, planner._last_vel_t = qdot, planner._last_now
        planner._last_now += planner.dt
        q = q + qdot * planner.dt
        seen_b.append(q[4])
    assert 0.025 < seen_b[-1] <= 0.03 and abs(seen_b[-1] - seen_b[-20]) < 1e-4   # came to rest at the limit


def test_the_per_joint_clip_holds_where_the_acceleration_caps_undo_the_scale():
    """The render trial of seed 2031 (trial 3): joint a 0.03 rad from its limit at 0.3 rad/s while
    another joint accelerates at its cap, so the uniform acceleration limit kept a's speed: the
    clip after it leaves each joint a speed it can still stop from inside the range."""
    from colibri_dock.planning.limits import range_clip

    q = np.array([0.0, 0.0, 3.0, LIM.q_lo[3] + 0.03, 0.0])
    qdot = np.array([0.0, 2.5, 0.0, -0.3, 0.0])
    out = range_clip(LIM, q, qdot, TTL)
    assert _rest(q, out)[3] >= LIM.q_lo[3] - 1e-9 and _rest(q, qdot)[3] < LIM.q_lo[3]
    assert out[1] == qdot[1] and -0.3 < out[3] < 0.0                       # only the joint at its limit
    far = np.array([0.0, 0.0, 3.0, 0.0, 0.0])
    assert np.array_equal(range_clip(LIM, far, qdot, TTL), qdot)
