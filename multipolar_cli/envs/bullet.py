"""PyBullet Hopper, Ant and swing-up pendulum (paper Tables 4-6) on pybullet_envs_gymnasium.

How each parameter reaches the simulator (pybullet 3.2.7, checked in tests/test_bullet_envs.py):

- lengths: the robot is loaded from a per-instance copy of its MJCF with edited geometry. Bullet's
  MJCF importer gives every geom density 1000 (it ignores the files' `density`/`mass`, e.g.
  ant.xml's density 5), so masses and inertias follow the geometry.
- mass: every link's mass and inertia diagonal are multiplied (a uniform change of density).
- damping: `jointDamping` of every actuated joint, a viscous force -damping * qdot like MuJoCo's
  joint `damping`. The importer ignores the files' damping="1": stock PyBullet envs have none.
  Bullet applies it explicitly: damping * dt / (joint inertia) above ~2 diverges (joint speeds
  pinned at Bullet's 100 rad/s cap), e.g. the pendulum with pole 0.2, mass 0.4, armature 0 and
  damping 3; within the paper's ranges the armature keeps every family well below that.
- armature: no PyBullet equivalent; see `add_armature`. Stock PyBullet envs have none.
- friction: Hopper and Ant: `lateralFriction` of every robot link. Bullet multiplies the two
  bodies' coefficients at a contact, so against the stadium floor (0.8) the contact coefficient is
  0.8 * friction (MuJoCo takes the max of the two). The pendulum has no contacts at all (its MJCF
  sets contype 0), so there friction is Coulomb friction in its two joints (MuJoCo's joint
  `frictionloss`): a velocity motor with target 0 and max force `friction` [N on the slider, N m
  on the hinge], re-armed at every reset because the env's reset turns the hinge's motor off.
- gravity: the scene's gravity, which the env re-applies at every reset.

`apply` resets the env once to build the robot; changeDynamics values survive the resets after it
(restoreState), motors do not. Parameters at the stock values reproduce the stock env.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from multipolar_cli.envs.base import EnvFamily, Param, with_defaults

try:
    _LIBC: Any = ctypes.CDLL(None)
except OSError:  # no C library handle (Windows): nothing buffered there to flush
    _LIBC = None


@contextlib.contextmanager
def quiet_stdout(fds: tuple[int, ...] = (1,)) -> Iterator[None]:
    """Point fd 1 (and any other of `fds`) at /dev/null: pybullet's C code prints there directly
    ("argv[0]=" on connect to stdout, its build-time banner at import to stderr)."""
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in fds:
        os.dup2(devnull, fd)
    os.close(devnull)
    try:
        yield
    finally:
        if _LIBC is not None:
            _LIBC.fflush(None)  # C stdio buffers into a pipe: flush them into /dev/null, not later into stdout
        for fd, copy in zip(fds, saved):
            os.dup2(copy, fd)
            os.close(copy)


with quiet_stdout((1, 2)):  # the import prints a banner; nothing here reports real errors on fd 2
    import pybullet
    import pybullet_data
    import pybullet_envs_gymnasium  # noqa: F401  (registers the *BulletEnv-v0 ids)
    from pybullet_utils import bullet_client

# ----------------------------------------------------------------------------------------------
# shared helpers


def fmt(values: Sequence[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def find(root: ET.Element, tag: str, name: str) -> ET.Element:
    el = root.find(f".//{tag}[@name='{name}']")
    if el is None:
        raise RuntimeError(f"no <{tag} name={name!r}> in the MJCF: pybullet_data changed?")
    return el


def load(env: gym.Env, edit_mjcf: Callable[[ET.Element], None]) -> Any:
    """Build env's robot from an edited copy of its MJCF, in a physics client of its own.

    Resets the env once (the client and the bodies exist only from the first reset on): the reset
    a user asks for next re-seeds as usual. Returns env.unwrapped.
    """
    u = env.unwrapped
    robot = u.robot
    tree = ET.parse(os.path.join(pybullet_data.getDataPath(), "mjcf", robot.model_xml))
    edit_mjcf(tree.getroot())
    tmp = tempfile.mkdtemp(prefix="multipolar-mjcf-")
    try:
        # the robot joins this to pybullet_data's mjcf folder: an absolute path replaces it
        robot.model_xml = os.path.join(tmp, os.path.basename(robot.model_xml))
        tree.write(robot.model_xml)
        with quiet_stdout():
            if u.render_mode != "human":
                # The env's BulletClient() would first attach to any shared-memory physics server on
                # the machine (a GUI), sharing its world: connect DIRECT as MJCFBaseBulletEnv would.
                u._p = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
                u._p.resetSimulation()
                u._p.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
                u.physicsClientId, u.ownsPhysicsClient = u._p._client, True
            # Later resets restore the state this one saves, and its random joint angles leak into
            # them at the 1e-7 level: seed it, so instances with equal parameters replay equally.
            rng = u.np_random
            u.reset(seed=0)
            u.np_random = u.robot.np_random = rng
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # read once; the robot never reloads it
    return u


def rigid_carrier(p: Any, body: int, joint: int) -> int:
    """The link holding joint's moving mass: the importer puts the geoms on a fixed child of the joint's link."""
    if p.getDynamicsInfo(body, joint)[0] > 0:
        return joint
    for link in range(p.getNumJoints(body)):
        info = p.getJointInfo(body, link)
        if info[16] == joint and info[2] == pybullet.JOINT_FIXED:
            return link
    raise RuntimeError(f"joint {joint} moves no mass")


def add_armature(p: Any, body: int, joint: int, armature: float) -> None:
    """Approximate MuJoCo's armature: `armature` added to the joint's own diagonal entry of the
    joint-space mass matrix and nowhere else (a rotor behind an infinite gear ratio).

    PyBullet has no such term; the closest is inertia on the link the joint moves. Hinge: that
    link's inertia diagonal gains armature * n_i^2 / sum_j n_j^4 (n: the unit axis in the link's
    inertial frame), so its inertia about the axis, n^T I n, grows by exactly `armature`. Unlike a
    rotor, that inertia is felt by every joint that rotates the link. calculateMassMatrix with
    armature 1: the pendulum's two joints and the Ant's eight get exactly +1 on their diagonals with
    no coupling between joints, as in MuJoCo, but the Ant's torso rotation gains 4 on each axis and
    couples to the legs; the Hopper's hinges, all parallel, get +3 / +2 / +1 (thigh / leg / foot:
    the links below a joint count too), its body pitch +3, plus off-diagonal terms. Only the
    diagonal can be set, so the Ant's ankles (axes at 45 degrees in their frames) also gain inertia
    about the perpendicular axis. Slider: the moving link's mass gains `armature`.
    """
    carrier = rigid_carrier(p, body, joint)
    mass, _, inertia = p.getDynamicsInfo(body, carrier)[:3]
    info = p.getJointInfo(body, joint)
    if info[2] == pybullet.JOINT_PRISMATIC:
        p.changeDynamics(body, carrier, mass=mass + armature)
        p.changeDynamics(body, carrier, localInertiaDiagonal=inertia)  # setting a mass rescales the inertia
        return
    to_world = np.reshape(p.getMatrixFromQuaternion(p.getLinkState(body, joint)[5]), (3, 3))
    to_inertial = np.reshape(p.getMatrixFromQuaternion(p.getLinkState(body, carrier)[1]), (3, 3)).T
    n = to_inertial @ to_world @ np.asarray(info[13], dtype=float)
    n /= np.linalg.norm(n)
    p.changeDynamics(body, carrier, localInertiaDiagonal=list(np.asarray(inertia) + armature * n**2 / np.sum(n**4)))


def set_dynamics(u: Any, mass: float, damping: float, armature: float, contact_friction: float | None = None) -> None:
    """Mass multiplier on every link, then damping and armature on every actuated joint."""
    p = u._p
    for body in u.robot.objects:
        for link in range(-1, p.getNumJoints(body)):
            m, _, inertia = p.getDynamicsInfo(body, link)[:3]
            if m > 0:  # the importer's joint-only links and static bodies stay massless
                # separate calls: a call also setting linear/angularDamping silently sets nothing
                p.changeDynamics(body, link, mass=m * mass)
                p.changeDynamics(body, link, localInertiaDiagonal=[i * mass for i in inertia])
            if contact_friction is not None:
                p.changeDynamics(body, link, lateralFriction=contact_friction)
    for j in u.robot.ordered_joints:  # the actuated ones: the importer's "ignore"/"jointfix" joints are left out
        body = j.bodies[j.bodyIndex]
        p.changeDynamics(body, j.jointIndex, jointDamping=damping)
        add_armature(p, body, j.jointIndex, armature)


def joint_friction(u: Any, friction: float) -> None:
    for j in u.robot.ordered_joints:
        u._p.setJointMotorControl2(j.bodies[j.bodyIndex], j.jointIndex, pybullet.VELOCITY_CONTROL,
                                   targetVelocity=0.0, force=friction)


def after_robot_reset(u: Any, fn: Callable[[], None]) -> None:
    """Call fn at the end of every reset, where the robot resets its joints (and motors)."""
    robot_reset = u.robot.robot_specific_reset

    def robot_specific_reset(bullet_client: Any) -> None:
        robot_reset(bullet_client)
        fn()

    u.robot.robot_specific_reset = robot_specific_reset  # this instance only


def ppo_preset(n_steps: int, batch_size: int, net_arch: list[int]) -> dict[str, Any]:
    """The paper's PPO hyperparameters for its PyBullet envs, which differ only in these three."""
    return {
        "algorithm": "ppo",
        "timesteps": 2_000_000,
        "n_envs": 8,
        "n_steps": n_steps,
        "batch_size": batch_size,
        "n_epochs": 10,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "learning_rate": 2.5e-4,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "clip_range_vf": 0.2,  # stable-baselines 2 PPO2's default value clipping and loss (training/ppo.py)
        "value_loss": "ppo2",
        "net_arch": net_arch,
        "activation": "tanh",
        "normalize_obs": True,
        "normalize_reward": True,
    }


# ----------------------------------------------------------------------------------------------
# Hopper (Table 4)

HOPPER_PARAMS = (
    Param("leg_length", 0.35, 0.65, "leg (shin) length, ankle to knee [m] (default 0.5)"),
    Param("foot_length", 0.29, 0.49, "foot length [m], a third of it behind the ankle (default 0.39)"),
    Param("thigh_length", 0.35, 0.55, "thigh length, knee to hip [m] (default 0.45)"),
    Param("torso_length", 0.3, 0.5, "torso length [m] (default 0.4)"),
    Param("damping", 0.5, 4.0, "viscous `jointDamping` of the 3 hinges [N m s/rad] (PyBullet default 0)",
          valid_low_inclusive=True),
    Param("friction", 0.5, 2.0, "`lateralFriction` of every link; Bullet multiplies it by the floor's 0.8 "
          "(default 0.8)", valid_low_inclusive=True),
    Param("armature", 0.5, 2.0, "rotor inertia of the 3 hinges [kg m^2], added to their links' inertia "
          "(PyBullet default 0)", valid_low_inclusive=True),
    Param("mass", 0.7, 1.1, "multiplier of every link's mass and inertia (default 1)"),
)
HOPPER_PARAMS = with_defaults(HOPPER_PARAMS, leg_length=0.5, foot_length=0.39, thigh_length=0.45, torso_length=0.4, damping=0.0,
                              friction=0.8, armature=0.0, mass=1.0)

ANKLE_Z = 0.1  # hopper.xml's ankle height: the foot stays on the ground, everything above it moves


def hopper_mjcf(root: ET.Element, params: Mapping[str, float]) -> None:
    # hopper.xml uses global coordinates: stack the segments upwards from the ankle
    foot = params["foot_length"]
    find(root, "geom", "foot_geom").set("fromto", fmt((-foot / 3, 0, ANKLE_Z, 2 * foot / 3, 0, ANKLE_Z)))
    z = ANKLE_Z
    for segment in ("leg", "thigh", "torso"):
        top = z + params[f"{segment}_length"]
        find(root, "geom", f"{segment}_geom").set("fromto", fmt((0, 0, top, 0, 0, z)))
        if segment != "torso":  # knee and hip sit at the top of leg and thigh
            find(root, "joint", f"{segment}_joint").set("pos", fmt((0, 0, top)))
        z = top


HOPPER_PRESET = ppo_preset(n_steps=2048, batch_size=128, net_arch=[64, 64])


def apply_hopper(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    u = load(env, lambda root: hopper_mjcf(root, params))
    set_dynamics(u, params["mass"], params["damping"], params["armature"], contact_friction=params["friction"])
    return env


HOPPER = EnvFamily(
    name="hopper",
    env_id="HopperBulletEnv-v0",
    paper_table="Table 4",
    params=HOPPER_PARAMS,
    apply=apply_hopper,
    algorithm="ppo",
    preset=HOPPER_PRESET,
    notes="armature is approximated by link inertia; contact friction is 0.8 x friction (Bullet multiplies)",
)

# ----------------------------------------------------------------------------------------------
# Ant (Table 5)

ANT_PARAMS = (
    Param("leg_length", 0.4, 1.4, "multiplier of every leg segment's length (hip, thigh, ankle; default 1)"),
    Param("damping", 0.1, 5.0, "viscous `jointDamping` of the 8 hinges [N m s/rad] (PyBullet default 0)",
          valid_low_inclusive=True),
    Param("friction", 0.4, 2.5, "`lateralFriction` of every link; Bullet multiplies it by the floor's 0.8 "
          "(default 1.5)", valid_low_inclusive=True),
    Param("armature", 0.25, 3.0, "rotor inertia of the 8 hinges [kg m^2], added to their links' inertia "
          "(PyBullet default 0)", valid_low_inclusive=True),
    Param("mass", 0.7, 1.1, "multiplier of every link's mass and inertia (default 1)"),
)
ANT_PARAMS = with_defaults(ANT_PARAMS, leg_length=1.0, damping=0.0, friction=1.5, armature=0.0, mass=1.0)


def ant_mjcf(root: ET.Element, params: Mapping[str, float]) -> None:
    # ant.xml uses local coordinates: scaling everything inside a leg scales the whole leg
    k = params["leg_length"]
    for leg in find(root, "body", "torso").findall("body"):
        for el in leg.iter():
            for attr in ("pos", "fromto"):
                if attr in el.attrib:
                    el.set(attr, fmt(k * np.array(el.get(attr).split(), dtype=float)))


ANT_PRESET = ppo_preset(n_steps=256, batch_size=64, net_arch=[16])


def apply_ant(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    u = load(env, lambda root: ant_mjcf(root, params))
    set_dynamics(u, params["mass"], params["damping"], params["armature"], contact_friction=params["friction"])
    return env


ANT = EnvFamily(
    name="ant",
    env_id="AntBulletEnv-v0",
    paper_table="Table 5",
    params=ANT_PARAMS,
    apply=apply_ant,
    algorithm="ppo",
    preset=ANT_PRESET,
    notes="armature is approximated by link inertia; contact friction is 0.8 x friction (Bullet multiplies)",
)

# ----------------------------------------------------------------------------------------------
# Inverted pendulum swing-up (Table 6)

PENDULUM_SWINGUP_PARAMS = (
    Param("pole_length", 0.2, 2.0, "pole length [m] (default 0.6)"),
    Param("damping", 0.1, 5.0, "viscous `jointDamping` of the slider [N s/m] and the hinge [N m s/rad] "
          "(PyBullet default 0)", valid_low_inclusive=True),
    Param("friction", 0.5, 2.0, "Coulomb friction of the slider [N] and the hinge [N m], as velocity motors "
          "(there are no contacts; PyBullet default 0)", valid_low_inclusive=True),
    Param("armature", 0.5, 3.0, "rotor inertia of the slider [kg], added to the cart's mass, and of the hinge "
          "[kg m^2], added to the pole's inertia (PyBullet default 0)", valid_low_inclusive=True),
    Param("mass", 0.4, 3.0, "multiplier of every link's mass and inertia (default 1)"),
    # The paper lists gravity as [-11, -7]; the scene stores its magnitude.
    Param("gravity", 7.0, 11.0, "gravity magnitude g [m/s^2] (default 9.8)", valid_low_inclusive=True),
)
PENDULUM_SWINGUP_PARAMS = with_defaults(PENDULUM_SWINGUP_PARAMS, pole_length=0.6, damping=0.0, friction=0.0, armature=0.0,
                                        mass=1.0, gravity=9.8)


def pendulum_mjcf(root: ET.Element, params: Mapping[str, float]) -> None:
    length = params["pole_length"]
    pole = find(root, "geom", "cpole")
    pole.set("fromto", fmt((0, 0, 0, 0.001, 0, length)))  # the original's 0.001 lean
    pole.set("size", fmt((0.049, length / 2)))


PENDULUM_SWINGUP_PRESET = ppo_preset(n_steps=2048, batch_size=512, net_arch=[64, 64])


def apply_pendulum_swingup(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    u = load(env, lambda root: pendulum_mjcf(root, params))
    set_dynamics(u, params["mass"], params["damping"], params["armature"])
    u.scene.cpp_world.gravity = params["gravity"]  # World.clean_everything sets it at every reset
    u._p.setGravity(0, 0, -params["gravity"])
    after_robot_reset(u, lambda: joint_friction(u, params["friction"]))
    joint_friction(u, params["friction"])
    return env


PENDULUM_SWINGUP = EnvFamily(
    name="pendulum-swingup",
    env_id="InvertedPendulumSwingupBulletEnv-v0",
    paper_table="Table 6",
    params=PENDULUM_SWINGUP_PARAMS,
    apply=apply_pendulum_swingup,
    algorithm="ppo",
    preset=PENDULUM_SWINGUP_PRESET,
    notes="friction is joint Coulomb friction (velocity motors); the cart's armature is added mass",
)
