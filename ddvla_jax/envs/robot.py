"""Panda-like 7-DoF arm with a parallel gripper, built from primitive geoms.

Kinematic chain, joint limits, link masses/inertias, damping, armature and
actuator gains/torque limits follow the public Franka Panda parameters (as in
MuJoCo Menagerie's MJX Panda); link shapes are capsules/boxes (no meshes, no
cylinders: MJX 3.17 has no cylinder-box collision). Only the two fingertip
pads and the hand collide (with objects), as in Menagerie's MJX Panda.

Also holds the controller: LIBERO's 7-D delta-EEF action -> joint position
targets by damped-least-squares IK on the MJX Jacobian, and the 8-D proprio.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from ddvla_jax.envs._mjx import mjx

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# Home pose: gripper pointing down ~0.35 m above the table, fingers closing along world y.
HOME_QPOS = np.array([0.0, -0.25, 0.0, -2.45, 0.0, 2.2, np.pi / 4], np.float64)
FINGER_OPEN = 0.04
JOINT_RANGES = np.array([
    [-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973], [-3.0718, -0.0698],
    [-2.8973, 2.8973], [-0.0175, 3.7525], [-2.8973, 2.8973]])

# LIBERO action scaling: +-1 = +-5 cm translation, +-0.5 rad rotation per control step.
POS_SCALE = 0.05
ROT_SCALE = 0.5
MIN_GRIP_Z = 0.008   # IK goal never asks the fingertip centre below this height (table at z=0)
GRIP_SITE = "grip"   # between the fingertip pads; the controlled end-effector point

_PAD = 'type="box" size="0.014 0.006 0.016" pos="0 0.006 0.04" rgba="0.15 0.15 0.15 1"'

# Body tree: (name, pos, quat, inertial "mass pos fullinertia", joint, damping, visual geoms)
ROBOT_XML = f"""
    <body name="link0" pos="0 0 0" childclass="panda">
      <inertial mass="0.63" pos="-0.041 0 0.05" diaginertia="0.0032 0.0039 0.0043"/>
      <geom type="capsule" fromto="-0.04 0 0.02 -0.04 0 0.06" size="0.09" rgba="0.9 0.92 0.93 1"/>
      <geom type="capsule" fromto="0 0 0.08 0 0 0.18" size="0.065"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.97" pos="0.0039 0.0021 -0.0476" fullinertia="0.7034 0.7066 0.0091 -0.00014 0.0068 0.0192"/>
        <joint name="joint1" damping="40"/>
        <geom type="capsule" fromto="0 0 -0.14 0 0 -0.02" size="0.06"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial mass="0.647" pos="-0.0031 -0.0287 0.0035" diaginertia="0.008 0.028 0.026"/>
          <joint name="joint2" range="-1.7628 1.7628" damping="40"/>
          <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom type="capsule" fromto="0 -0.02 0 0 -0.2 0" size="0.055"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial mass="3.23" pos="0.0275 0.0393 -0.0665" fullinertia="0.0372 0.0362 0.0108 -0.0048 -0.0114 -0.0128"/>
            <joint name="joint3" damping="40"/>
            <geom type="capsule" fromto="0 0 -0.12 0 0 -0.02" size="0.055"/>
            <geom type="capsule" fromto="0.0825 0 -0.06 0.0825 0 0.04" size="0.055" rgba="0.25 0.25 0.25 1"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial mass="3.59" pos="-0.0532 0.1044 0.0275" fullinertia="0.0259 0.0196 0.0283 0.0078 -0.0013 0.0086"/>
              <joint name="joint4" range="-3.0718 -0.0698" damping="40"/>
              <geom type="capsule" fromto="0 0.0 0.0 -0.0825 0.09 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial mass="1.23" pos="-0.012 0.041 -0.0384" fullinertia="0.0355 0.0295 0.0086 -0.0021 -0.004 0.00023"/>
                <joint name="joint5" damping="2"/>
                <geom type="capsule" fromto="0 0.0 -0.27 0 0 -0.04" size="0.05"/>
                <geom type="capsule" fromto="0 0.07 -0.12 0 0.07 -0.02" size="0.035"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial mass="1.67" pos="0.06 -0.0141 -0.0105" fullinertia="0.002 0.0044 0.0054 0.00011 -0.0012 0.00034"/>
                  <joint name="joint6" range="-0.0175 3.7525" damping="2"/>
                  <geom type="capsule" fromto="0 0 -0.03 0 0 0.02" size="0.05"/>
                  <geom type="capsule" fromto="0.02 0 0 0.088 0 0" size="0.045" rgba="0.04 0.54 0.78 1"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial mass="0.736" pos="0.0105 -0.0043 0.0616" fullinertia="0.0125 0.01 0.0048 -0.00043 -0.0012 -0.00074"/>
                    <joint name="joint7" damping="2"/>
                    <geom type="capsule" fromto="0 0 -0.02 0 0 0.07" size="0.045" rgba="0.25 0.25 0.25 1"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand" type="box" size="0.022 0.1 0.025" pos="0 0 0.035" rgba="0.9 0.92 0.93 1"/>
                      <camera name="wrist" pos="0.07 0 0.0" xyaxes="0 -1 0 -0.94 0 -0.34" fovy="80"/>
                      <site name="{GRIP_SITE}" pos="0 0 0.1034" size="0.005"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom type="box" size="0.01 0.008 0.022" pos="0 0.012 0.012" rgba="0.9 0.92 0.93 1"/>
                        <geom name="left_pad" {_PAD}/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom type="box" size="0.01 0.008 0.022" pos="0 0.012 0.012" rgba="0.9 0.92 0.93 1"/>
                        <geom name="right_pad" {_PAD}/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
"""

ROBOT_DEFAULTS = """
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <geom contype="0" conaffinity="0" group="1" rgba="0.95 0.95 0.95 1" density="0"/>
      <position forcerange="-87 87"/>
      <default class="finger">
        <joint axis="0 1 0" type="slide" range="0 0.04" damping="5" armature="0.01"/>
      </default>
    </default>
"""

ROBOT_ACTUATORS = """
    <position name="act1" joint="joint1" kp="1000" kv="20" ctrlrange="-2.8973 2.8973"/>
    <position name="act2" joint="joint2" kp="1000" kv="20" ctrlrange="-1.7628 1.7628"/>
    <position name="act3" joint="joint3" kp="750" kv="4" ctrlrange="-2.8973 2.8973"/>
    <position name="act4" joint="joint4" kp="750" kv="4" ctrlrange="-3.0718 -0.0698"/>
    <position name="act5" joint="joint5" kp="300" kv="2" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act6" joint="joint6" kp="300" kv="2" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position name="act7" joint="joint7" kp="300" kv="2" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="finger1" joint="finger_joint1" kp="600" kv="10" forcerange="-25 25" ctrlrange="0 0.04"/>
    <position name="finger2" joint="finger_joint2" kp="600" kv="10" forcerange="-25 25" ctrlrange="0 0.04"/>
"""
ROBOT_COLLIDERS = ("left_pad", "right_pad", "hand")


# --- rotation helpers (jnp) ---------------------------------------------------

def skew(v):
  """v: [..., 3] -> [..., 3, 3] cross-product matrix."""
  x, y, z = v[..., 0], v[..., 1], v[..., 2]
  o = jnp.zeros_like(x)
  return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                    jnp.stack([-y, x, o], -1)], -2)


def axis_angle_to_mat(aa):
  """Rodrigues: aa [..., 3] -> rotation [..., 3, 3] (safe at 0)."""
  th2 = jnp.sum(aa * aa, -1)[..., None, None]
  th = jnp.sqrt(th2 + 1e-12)
  k = skew(aa)
  small = th2 < 1e-8
  a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
  b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th2 + 1e-12))
  return jnp.eye(3) + a * k + b * (k @ k)


def mat_to_axis_angle(r):
  """Rotation [..., 3, 3] -> axis-angle [..., 3] (angle in [0, pi]), via the quaternion."""
  tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
  # Shepperd-style: choose the largest of (w, x, y, z) for stability.
  cands = jnp.stack([1 + tr, 1 + 2 * r[..., 0, 0] - tr, 1 + 2 * r[..., 1, 1] - tr,
                     1 + 2 * r[..., 2, 2] - tr], -1)
  i = jnp.argmax(cands, -1)
  s = 0.5 / jnp.sqrt(jnp.maximum(jnp.take_along_axis(cands, i[..., None], -1)[..., 0], 1e-12))
  q0 = jnp.stack([0.25 / s, (r[..., 2, 1] - r[..., 1, 2]) * s, (r[..., 0, 2] - r[..., 2, 0]) * s,
                  (r[..., 1, 0] - r[..., 0, 1]) * s], -1)
  q1 = jnp.stack([(r[..., 2, 1] - r[..., 1, 2]) * s, 0.25 / s, (r[..., 0, 1] + r[..., 1, 0]) * s,
                  (r[..., 0, 2] + r[..., 2, 0]) * s], -1)
  q2 = jnp.stack([(r[..., 0, 2] - r[..., 2, 0]) * s, (r[..., 0, 1] + r[..., 1, 0]) * s, 0.25 / s,
                  (r[..., 1, 2] + r[..., 2, 1]) * s], -1)
  q3 = jnp.stack([(r[..., 1, 0] - r[..., 0, 1]) * s, (r[..., 0, 2] + r[..., 2, 0]) * s,
                  (r[..., 1, 2] + r[..., 2, 1]) * s, 0.25 / s], -1)
  q = jnp.select([i[..., None] == 0, i[..., None] == 1, i[..., None] == 2], [q0, q1, q2], q3)
  q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0 -> angle in [0, pi]
  w = jnp.clip(q[..., 0], -1.0, 1.0)
  vn = jnp.linalg.norm(q[..., 1:], axis=-1)
  ang = 2.0 * jnp.arctan2(vn, w)
  scale = jnp.where(vn > 1e-9, ang / jnp.maximum(vn, 1e-9), 2.0)
  return q[..., 1:] * scale[..., None]


# --- controller ----------------------------------------------------------------

class RobotIndex:
  """Static indices of the robot inside a compiled scene (numpy ints)."""

  def __init__(self, mj_model):
    import mujoco
    jid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)
    self.arm_qadr = np.array([mj_model.jnt_qposadr[jid(n)] for n in ARM_JOINTS])
    self.arm_dadr = np.array([mj_model.jnt_dofadr[jid(n)] for n in ARM_JOINTS])
    self.finger_qadr = np.array([mj_model.jnt_qposadr[jid(n)] for n in FINGER_JOINTS])
    self.site = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)
    self.site_body = int(mj_model.site_bodyid[self.site])
    act = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
    self.arm_act = np.array([act(f"act{i}") for i in range(1, 8)])
    self.finger_act = np.array([act("finger1"), act("finger2")])


def eef_pose(d: mjx.Data, idx: RobotIndex):
  """Grip-site position [3] and rotation [3, 3] of one env."""
  return d.site_xpos[idx.site], d.site_xmat[idx.site].reshape(3, 3)


def proprio(d: mjx.Data, idx: RobotIndex):
  """LIBERO 8-D state: eef pos (3), eef axis-angle (3), finger joint positions (2)."""
  pos, rot = eef_pose(d, idx)
  return jnp.concatenate([pos, mat_to_axis_angle(rot), d.qpos[idx.finger_qadr]]).astype(jnp.float32)


def ik_targets(m: mjx.Model, d: mjx.Data, idx: RobotIndex, goal_pos, goal_rot, damping=0.05):
  """Joint position targets [7] moving the grip site toward (goal_pos, goal_rot).

  One damped-least-squares step on the MJX Jacobian:
  dq = J^T (J J^T + lambda^2 I)^-1 [dp; dr], dr the world-frame axis-angle error.
  """
  pos, rot = eef_pose(d, idx)
  jacp, jacr = mjx.jac(m, d, pos, idx.site_body)  # [nv, 3] each
  j = jnp.concatenate([jacp[idx.arm_dadr].T, jacr[idx.arm_dadr].T], 0)  # [6, 7]
  err = jnp.concatenate([goal_pos - pos, mat_to_axis_angle(goal_rot @ rot.T)])
  jjt = j @ j.T + (damping ** 2) * jnp.eye(6)
  dq = j.T @ jnp.linalg.solve(jjt, err)
  q = d.qpos[idx.arm_qadr] + dq
  return jnp.clip(q, JOINT_RANGES[:, 0], JOINT_RANGES[:, 1])


def action_goal(d: mjx.Data, idx: RobotIndex, action):
  """LIBERO action [7] -> (goal_pos [3], goal_rot [3, 3], finger target [scalar]).

  Deltas are relative to the current eef pose in the world (base) frame, as
  LIBERO's OSC_POSE controller; gripper -1 opens, +1 closes.
  """
  pos, rot = eef_pose(d, idx)
  a = jnp.clip(action, -1.0, 1.0)
  goal_pos = pos + a[:3] * POS_SCALE
  goal_pos = goal_pos.at[2].set(jnp.maximum(goal_pos[2], MIN_GRIP_Z))
  goal_rot = axis_angle_to_mat(a[3:6] * ROT_SCALE) @ rot
  finger = jnp.where(a[6] > 0, 0.0, FINGER_OPEN)
  return goal_pos, goal_rot, finger
