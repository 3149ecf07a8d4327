"""Builds one MuJoCo model per suite: table, robot, cameras, objects, contact pairs.

Objects are described by small specs so the task layer can read their sizes
(resting heights, grasp heights) and the vision perturbation can rescale them
before the XML is written. Bodies come in three kinds:
  free   - dynamic object with a free joint (graspable / pushable),
  fixed  - static landmark (no joint) whose position is per-env: the env swaps
           model.body_pos per env inside the vmapped step (MJX applies
           mocap poses after the body tree, so children of mocap bodies would
           not follow; body_pos does), so layouts differ per task and init,
  child  - articulated part (drawer on a slide joint, knob on a hinge) attached
           to a fixed body.
Collisions use explicit <pair>s only (every geom has contype=conaffinity=0):
free objects vs table / landmarks / each other / gripper, handles vs gripper.
MJX's broad phase (max_geom_pairs) and max_contact_points keep the solver small.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

from ddvla_jax.envs import robot

CONTROL_DT = 0.05          # 20 Hz control, as LIBERO
SIM_DT = 0.005
N_SUBSTEPS = int(round(CONTROL_DT / SIM_DT))
PARK_Y = 2.5               # unused objects wait off-camera at y = +-PARK_Y


@dataclasses.dataclass
class Geom:
  """A primitive geom. size: MuJoCo size; pos relative to its body; collide: in contact pairs."""
  name: str
  type: str
  size: Sequence[float]
  pos: Sequence[float] = (0.0, 0.0, 0.0)
  rgba: Sequence[float] = (0.5, 0.5, 0.5, 1.0)
  collide: bool | str = True   # True: objects+gripper, "gripper": gripper only, False: visual
  euler: Sequence[float] | None = None


@dataclasses.dataclass
class Body:
  """kind: 'free' | 'fixed' | 'child'. joint (child only): (type, axis, range, damping)."""
  name: str
  kind: str
  geoms: list
  mass: float = 0.1
  pos: Sequence[float] = (0.0, 0.0, 0.0)     # child: relative to parent
  parent: str | None = None
  joint: tuple | None = None

  @property
  def half_height(self) -> float:
    """Half height of the first geom (boxes: size[2]); used for resting heights."""
    g = self.geoms[0]
    return float(g.size[2] if g.type == "box" else g.size[0])


def _f(v):
  return " ".join(f"{float(x):.6g}" for x in v)


def _geom_xml(g: Geom, mass: float | None = None) -> str:
  extra = f' euler="{_f(g.euler)}"' if g.euler is not None else ""
  m = f' mass="{mass:.6g}"' if mass is not None else ""
  return (f'<geom name="{g.name}" type="{g.type}" size="{_f(g.size)}" pos="{_f(g.pos)}" '
          f'rgba="{_f(g.rgba)}" contype="0" conaffinity="0" group="0"{m}{extra}/>')


def _body_xml(b: Body, children: list) -> str:
  lines = []
  if b.kind == "free":
    lines.append(f'<body name="{b.name}" pos="{_f(b.pos)}"><freejoint name="{b.name}_free"/>')
    for i, g in enumerate(b.geoms):
      lines.append(_geom_xml(g, mass=b.mass if i == 0 else 1e-6))
  elif b.kind == "fixed":
    lines.append(f'<body name="{b.name}" pos="{_f(b.pos)}">')
    lines += [_geom_xml(g) for g in b.geoms]
  else:
    jt, axis, rng, damp = b.joint
    lines.append(f'<body name="{b.name}" pos="{_f(b.pos)}">')
    lines.append(f'<joint name="{b.name}_joint" type="{jt}" axis="{_f(axis)}" range="{_f(rng)}" '
                 f'damping="{damp:.6g}" armature="0.01"/>')
    lines.append(f'<inertial pos="0 0 0" mass="{b.mass:.6g}" diaginertia="1e-4 1e-4 1e-4"/>')
    lines += [_geom_xml(g) for g in b.geoms]
  for c in children:
    lines.append(c)
  lines.append("</body>")
  return "\n".join(lines)


def look_at_xyaxes(pos, target):
  """Camera xyaxes so a camera at pos looks at target with world z up."""
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, [0.0, 0.0, 1.0])
  x /= np.linalg.norm(x)
  y = np.cross(-f, x)
  return _f(np.concatenate([x, y]))


AGENTVIEW_POS = (1.05, 0.0, 0.72)
AGENTVIEW_TARGET = (0.45, 0.0, 0.06)


def build_xml(bodies: Sequence[Body], static_geoms: Sequence[Geom] = (),
              extra_pairs: Sequence[tuple] = (), max_contacts: int = 40,
              max_geom_pairs: int = 12) -> str:
  """MJCF text for a suite scene. static_geoms are world geoms (decor or colliders)."""
  by_parent = {}
  for b in bodies:
    if b.kind == "child":
      by_parent.setdefault(b.parent, []).append(b)

  def emit(b):
    return _body_xml(b, [emit(c) for c in by_parent.get(b.name, [])])

  world = [emit(b) for b in bodies if b.kind != "child"]
  free_geoms = [g.name for b in bodies if b.kind == "free" for g in b.geoms if g.collide is True]
  static_colliders = ["table"] + [g.name for g in static_geoms if g.collide is True]
  static_colliders += [g.name for b in bodies if b.kind in ("fixed", "child")
                       for g in b.geoms if g.collide is True]
  handle_geoms = [g.name for b in bodies for g in b.geoms if g.collide == "gripper"]
  pairs = []
  for i, a in enumerate(free_geoms):
    pairs += [(a, s) for s in static_colliders]
    pairs += [(a, c) for c in free_geoms[i + 1:]]
    pairs += [(a, r) for r in robot.ROBOT_COLLIDERS]
  for h in handle_geoms:  # handles/knobs: fingertip pads only (the wide hand box would snag)
    pairs += [(h, r) for r in robot.ROBOT_COLLIDERS if r != "hand"]
  pairs += list(extra_pairs)
  # Same-body pairs (multi-geom free objects) never collide.
  owner = {g.name: b.name for b in bodies for g in b.geoms}
  pairs = [(a, c) for a, c in pairs if owner.get(a, a) != owner.get(c, c)]
  pair_xml = "\n".join(
      f'<pair geom1="{a}" geom2="{c}" condim="3" friction="1 1 0.005 0.0001 0.0001" '
      f'solref="0.01 1" solimp="0.95 0.99 0.001"/>' for a, c in pairs)
  statics = "\n".join(_geom_xml(g) for g in static_geoms)
  cam = (f'<camera name="agentview" pos="{_f(AGENTVIEW_POS)}" '
         f'xyaxes="{look_at_xyaxes(AGENTVIEW_POS, AGENTVIEW_TARGET)}" fovy="55"/>')
  return f"""<mujoco model="ddvla_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{SIM_DT}" iterations="6" ls_iterations="8" integrator="implicitfast"
          solver="Newton" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric data="{max_contacts}" name="max_contact_points"/>
    <numeric data="{max_geom_pairs}" name="max_geom_pairs"/>
  </custom>
  <statistic center="0.45 0 0.2" extent="1.0"/>
  <visual><global offwidth="640" offheight="640"/><map znear="0.01"/></visual>
  <default>{robot.ROBOT_DEFAULTS}</default>
  <worldbody>
    <light pos="0.5 0.5 2.0" dir="-0.3 -0.5 -1" directional="true"/>
    <geom name="table" type="plane" size="1.2 1.2 0.01" pos="0.3 0 0" rgba="0.72 0.56 0.38 1"
          contype="0" conaffinity="0" group="0"/>
    {cam}
    {statics}
    {robot.ROBOT_XML}
    {"".join(world)}
  </worldbody>
  <contact>
{pair_xml}
  </contact>
  <actuator>{robot.ROBOT_ACTUATORS}</actuator>
</mujoco>"""


def compile_model(xml: str) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(xml)


def home_qpos(m: mujoco.MjModel) -> np.ndarray:
  """qpos with the arm at home, fingers open, free bodies at the model default."""
  q = np.array(m.qpos0)
  idx = robot.RobotIndex(m)
  q[idx.arm_qadr] = robot.HOME_QPOS
  q[idx.finger_qadr] = robot.FINGER_OPEN
  return q
