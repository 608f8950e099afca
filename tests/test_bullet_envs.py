"""The PyBullet families: every parameter reaches the simulator; instances, temp files and stdout stay clean.

(That each parameter changes the trajectory is tests/test_envs.py's check, run on every family.)"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import warnings

import gymnasium as gym
import numpy as np
import pybullet
import pytest
from gymnasium.utils.env_checker import check_env

from multipolar_cli.envs import bullet
from multipolar_cli.envs.check import at
from tests.conftest import run_cli

FAMILIES = {f.name: f for f in (bullet.HOPPER, bullet.ANT, bullet.PENDULUM_SWINGUP)}

# The stock envs' own values (friction: the MJCF's, parsed as float32 by Bullet).
STOCK = {
    "hopper": {"leg_length": 0.5, "foot_length": 0.39, "thigh_length": 0.45, "torso_length": 0.4,
               "damping": 0.0, "friction": float(np.float32(0.8)), "armature": 0.0, "mass": 1.0},
    "ant": {"leg_length": 1.0, "damping": 0.0, "friction": 1.5, "armature": 0.0, "mass": 1.0},
    "pendulum-swingup": {"pole_length": 0.6, "damping": 0.0, "friction": 0.0, "armature": 0.0, "mass": 1.0,
                         "gravity": 9.8},
}


def actions(env: gym.Env, n: int = 40) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (n, *env.action_space.shape)).astype(np.float32)


def rollout(env: gym.Env, acts: np.ndarray, seed: int = 7) -> np.ndarray:
    """Observations over a fixed number of steps: these envs keep simulating after termination,
    which keeps every parameter's effect in view for the same time."""
    obs, _ = env.reset(seed=seed)
    return np.asarray([obs] + [env.step(a)[0] for a in acts], dtype=np.float64)


def bodies(env: gym.Env):
    u = env.unwrapped
    return u._p, u.robot.objects[-1]  # the pendulum's first body is its static rail


def links(p, body):
    """{link name: link index} of one body; the base is -1."""
    return {p.getJointInfo(body, j)[12].decode(): j for j in range(p.getNumJoints(body))}


def zero_joints(env: gym.Env) -> None:
    for j in env.unwrapped.robot.ordered_joints:
        j.reset_current_position(0.0, 0.0)


def capsule_mass(radius: float, length: float) -> float:
    return 1000.0 * (math.pi * radius**2 * length + 4 / 3 * math.pi * radius**3)  # Bullet's density 1000


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_stock_values_reproduce_the_stock_env(family_name):
    family = FAMILIES[family_name]
    stock = gym.make(family.env_id)
    # apply() loads the robot with a reset(seed=0); episodes after it start from the state that
    # reset saved, so compare with the stock env past the same first reset.
    stock.unwrapped.reset(seed=0)
    acts = actions(stock)
    assert np.array_equal(rollout(family.make(STOCK[family_name]), acts), rollout(stock, acts))


def test_hopper_segments_stack_up_from_the_ankle():
    lengths = {"leg_length": 0.4, "foot_length": 0.45, "thigh_length": 0.52, "torso_length": 0.33}
    env = bullet.HOPPER.make(at(bullet.HOPPER, 0.5, mass=1.0, armature=0.0, **lengths))
    p, body = bodies(env)
    zero_joints(env)
    ids = links(p, body)
    joint_z = {j.joint_name: p.getLinkState(body, j.jointIndex)[4][2] for j in env.unwrapped.robot.ordered_joints}
    ankle, knee, hip = 0.1, 0.1 + lengths["leg_length"], 0.1 + lengths["leg_length"] + lengths["thigh_length"]
    assert joint_z == pytest.approx({"foot_joint": ankle, "leg_joint": knee, "thigh_joint": hip}, abs=1e-6)
    assert p.getLinkState(body, ids["torso"])[0][2] == pytest.approx(hip + lengths["torso_length"] / 2, abs=1e-6)
    radius = {"torso": 0.05, "thigh": 0.05, "leg": 0.04, "foot": 0.06}
    for name, r in radius.items():
        mass = p.getDynamicsInfo(body, ids[name])[0]
        assert mass == pytest.approx(capsule_mass(r, lengths[f"{name}_length"]), rel=1e-5), name
    # a third of the foot behind the ankle, as in hopper.xml (-0.13 .. 0.26)
    foot_com_x = p.getLinkState(body, ids["foot"])[0][0]
    assert foot_com_x == pytest.approx(lengths["foot_length"] / 6, abs=1e-6)


def test_ant_legs_scale():
    def legs(k: float) -> tuple[np.ndarray, dict[str, float]]:
        """Distances of the leg links' centres of mass from the torso's, and their masses."""
        env = bullet.ANT.make(at(bullet.ANT, 0.5, leg_length=k, mass=1.0, armature=0.0))
        p, body = bodies(env)
        zero_joints(env)
        centre = np.array(p.getBasePositionAndOrientation(body)[0])
        masses = {name: p.getDynamicsInfo(body, j)[0] for name, j in links(p, body).items()}
        coms = [p.getLinkState(body, j)[0] for j in range(p.getNumJoints(body)) if p.getDynamicsInfo(body, j)[0] > 0]
        return np.linalg.norm(np.asarray(coms) - centre, axis=1), masses

    d1, _ = legs(1.0)
    d13, masses = legs(1.3)
    assert d13 == pytest.approx(1.3 * d1, rel=1e-5)
    assert masses["aux_1"] == pytest.approx(capsule_mass(0.08, 1.3 * 0.2 * math.sqrt(2)), rel=1e-5)
    assert masses["front_left_foot"] == pytest.approx(capsule_mass(0.08, 1.3 * 0.4 * math.sqrt(2)), rel=1e-5)


def test_pendulum_pole_length():
    env = bullet.PENDULUM_SWINGUP.make(at(bullet.PENDULUM_SWINGUP, 0.5, pole_length=1.7, mass=1.0))
    p, body = bodies(env)
    mass, _, _, com = p.getDynamicsInfo(body, links(p, body)["pole"])[:4]
    assert mass == pytest.approx(capsule_mass(0.049, 1.7), rel=1e-5)
    assert com[2] == pytest.approx(1.7 / 2, abs=1e-6)


# carrier link -> how armature a changes it: inertia diagonal added, or mass added (slider)
ARMATURE = {
    "hopper": {name: (0, 1, 0) for name in ("thigh", "leg", "foot")},
    "ant": {**{f"aux_{i}": (0, 0, 1) for i in range(1, 5)},  # hips about z
            # ankles about (+-1, +-1, 0)/sqrt2: n_i^2 / sum n^4 = (1, 1, 0)
            **{name: (1, 1, 0) for name in ("front_left_foot", "front_right_foot", "left_back_foot",
                                             "right_back_foot")}},
    "pendulum-swingup": {"pole": (0, 1, 0), "cart": "mass"},
}


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_dynamics_reach_the_simulator(family_name):
    family = FAMILIES[family_name]
    k, a, f = 0.83, 1.7, 1.9
    gravity = {"gravity": 7.3} if "gravity" in family.param_names else {}  # the walkers' stays 9.8
    ref_env = family.make(at(family, 0.5, mass=1.0, armature=0.0))
    env = family.make(at(family, 0.5, mass=k, armature=a, friction=f, **gravity))
    p0, b0 = bodies(ref_env)
    p, b = bodies(env)
    for _ in range(3):  # and they survive resets
        env.reset()
        for name, j in {"base": -1, **links(p, b)}.items():
            m0, _, inertia0 = p0.getDynamicsInfo(b0, j)[:3]
            m, friction, inertia = p.getDynamicsInfo(b, j)[:3]
            added = ARMATURE[family_name].get(name, (0, 0, 0))
            if added == "mass":
                assert m == pytest.approx(k * m0 + a) and inertia == pytest.approx(k * np.asarray(inertia0)), name
            else:
                assert m == pytest.approx(k * m0), name
                assert inertia == pytest.approx(k * np.asarray(inertia0) + a * np.asarray(added)), name
            if family_name != "pendulum-swingup":
                assert friction == pytest.approx(f), name
        assert p.getPhysicsEngineParameters()["gravityAccelerationZ"] == pytest.approx(-gravity.get("gravity", 9.8))


# What armature 1 adds to the actuated joints' block of the joint-space mass matrix (MuJoCo: the
# identity). Hopper (thigh, leg, foot): a link's added inertia counts for every joint above it too.
JOINT_BLOCK = {
    "hopper": np.array([[3, 2, 1], [2, 2, 1], [1, 1, 1]]),
    "ant": np.eye(8),
    "pendulum-swingup": np.eye(2),
}


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_armature_in_the_mass_matrix(family_name):
    family = FAMILIES[family_name]

    def actuated_block(armature: float) -> np.ndarray:
        env = family.make(at(family, 0.5, armature=armature))
        p, body = bodies(env)
        dofs = [j for j in range(p.getNumJoints(body)) if p.getJointInfo(body, j)[2] != pybullet.JOINT_FIXED]
        mass_matrix = np.asarray(p.calculateMassMatrix(body, [0.0] * len(dofs)))
        n = len(env.unwrapped.robot.ordered_joints)  # they come last in both
        return mass_matrix[-n:, -n:]

    assert actuated_block(1.7) - actuated_block(0.0) == pytest.approx(1.7 * JOINT_BLOCK[family_name], abs=1e-6)


def test_pendulum_friction_is_rearmed_joint_friction():
    family = bullet.PENDULUM_SWINGUP
    friction = 1.3
    env = family.make(at(family, 0.5, friction=friction))
    p, body = bodies(env)
    slider, hinge = (j.jointIndex for j in env.unwrapped.robot.ordered_joints)
    for seed in range(3):  # the env's reset turns the hinge's motor off: re-armed at every reset
        env.reset(seed=seed)
        hinge_torques = []
        for _ in range(10):
            env.step(np.ones(1, dtype=np.float32))
            assert abs(p.getJointState(body, slider)[3]) == pytest.approx(friction)  # the cart slides
            hinge_torques.append(abs(p.getJointState(body, hinge)[3]))
        assert max(hinge_torques) == pytest.approx(friction)  # reached while the pole slips


def test_damping_is_viscous():
    """getJointInfo keeps reporting the loaded damping (0): check the physics. Without gravity and
    friction, one step from a spinning pole loses speed in proportion to the damping."""
    family = bullet.PENDULUM_SWINGUP

    def one_step(damping: float) -> np.ndarray:
        env = family.make(at(family, 0.5, gravity=0.0, friction=0.0, damping=damping))
        env.reset(seed=0)
        robot = env.unwrapped.robot
        robot.j1.reset_current_position(math.pi, 5.0)
        robot.slider.reset_current_position(0.0, 0.0)
        return env.step(np.zeros(1, dtype=np.float32))[0].astype(np.float64)

    free, d1, d2 = one_step(0.0), one_step(1.0), one_step(2.0)
    theta_dot, cart_speed = 4, 1
    assert d1[theta_dot] < free[theta_dot]
    assert (d2 - free)[[theta_dot, cart_speed]] == pytest.approx(2 * (d1 - free)[[theta_dot, cart_speed]], rel=1e-3)


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_env_checker(family_name):
    env = FAMILIES[family_name].make(at(FAMILIES[family_name], 0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_instances_are_isolated(family_name):
    family = FAMILIES[family_name]
    alone = family.make(at(family, 0.5))
    acts = actions(alone)
    reference = rollout(alone, acts)
    a, b = family.make(at(family, 0.5)), family.make(at(family, 0.2))
    assert a.unwrapped._p._client != b.unwrapped._p._client
    assert a.unwrapped._p.getConnectionInfo()["connectionMethod"] == pybullet.DIRECT
    traj = [a.reset(seed=7)[0]]
    b.reset(seed=8)
    for act in acts:  # interleaved, b stepping with other actions around every step of a
        b.step(-act)
        traj.append(a.step(act)[0])
        b.step(act)
    assert np.array_equal(np.asarray(traj, dtype=np.float64), reference)


def test_temp_files_are_removed(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    for family in FAMILIES.values():
        env = family.make(at(family, 0.5))
        assert env.unwrapped.robot.model_xml.startswith(str(tmp_path))  # the copy was what got loaded
    assert list(tmp_path.iterdir()) == []

    env = gym.make(bullet.HOPPER.env_id)

    def failing_reset(*args, **kwargs):
        raise RuntimeError("load failed")

    monkeypatch.setattr(env.unwrapped, "reset", failing_reset)
    with pytest.raises(RuntimeError, match="load failed"):
        bullet.load(env, lambda root: None)
    assert list(tmp_path.iterdir()) == []


def test_stdout_stays_empty():
    code = (
        "from multipolar_cli.envs import get_family\n"
        "for name in ('hopper', 'ant', 'pendulum-swingup'):\n"
        "    family = get_family(name)\n"
        "    env = family.make({p.name: (p.low + p.high) / 2 for p in family.params})\n"
        "    env.reset(seed=0)\n"
        "    env.step(env.action_space.sample())\n"
        "    env.close()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    listing = json.loads(run_cli("envs", "--json", check=True).stdout)
    assert {"hopper", "ant", "pendulum-swingup"} <= {e["env"] for e in listing}
