"""The four suites (spatial, object, goal, long), ten tasks each, mirroring LIBERO.

A suite is one scene (one compiled model, so any mix of its tasks batches
together); a task is an instruction, a paraphrase set (the `lang` OOD
perturbation), a base layout with per-init noise (50 seeded init states), a success
predicate (conjunction of clauses on the state) and a scripted-expert plan
(waypoints on privileged object poses), all plain data.

Clauses:
  ("rel", obj, ref, lo, hi): lo <= xpos[obj] - xpos[ref] <= hi (3-vectors)
  ("joint_gt", joint, value): qpos of a hinge/slide joint above value
Waypoints (see expert.py): eef target = per-axis body position + offset.

Simplifications vs LIBERO (documented in docs/mjx_envs.md): objects are boxes;
"bowl"/"basket"/"rack" are flat supports, "in the bowl" means resting on it;
spatial task 5 ("in the top drawer") is replaced by "in front of the wooden
cabinet"; object-suite items share one box shape and differ by colours.
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Callable

import numpy as np

from ddvla_jax.envs import libero, robot
from ddvla_jax.envs.scene import Body, Geom

NUM_INITS = 50
# Each MJX suite mirrors one LIBERO suite and takes its episode step limit from the LIBERO adapter,
# the one home of those limits.
LIBERO_SUITE = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10"}
SUITES = tuple(LIBERO_SUITE)
MAX_STEPS = {name: libero.suite_max_steps(base) for name, base in LIBERO_SUITE.items()}


@dataclasses.dataclass
class Task:
  name: str
  instruction: str
  paraphrases: list
  layout: dict                 # body -> (x, y) | ("on", support, dx, dy)
  success: list                # clauses
  plan: Callable               # (suite) -> list of waypoint dicts
  noise: float = 0.015
  rgba: dict = dataclasses.field(default_factory=dict)   # geom -> rgba (identity colours)
  init_fn: Callable | None = None   # optional (rng, init_id, layout) -> layout


@dataclasses.dataclass
class Suite:
  name: str
  bodies: list
  tasks: list
  max_steps: int
  vision: dict                 # geom -> {"rgba":..., "scale":...}
  indicators: list = dataclasses.field(default_factory=list)  # (geom, joint, thr, rgba_on)

  def body(self, name) -> Body:
    for b in self.bodies:
      if b.name == name:
        return b
    raise KeyError(name)

  def top(self, name) -> float:
    """Height of a body's top face above its origin (first geom, boxes)."""
    b = self.body(name)
    g = b.geoms[0]
    return float(g.pos[2] + g.size[2])


# --- objects -------------------------------------------------------------------

BLACK = (0.07, 0.07, 0.08, 1.0)


def box_obj(name, half, rgba, mass=0.2, label=None):
  gs = [Geom(f"{name}_g", "box", half, rgba=rgba)]
  if label is not None:  # visual colour band, slightly proud of the body
    gs.append(Geom(f"{name}_label", "box", (half[0] + 0.0015, half[1] + 0.0015, half[2] * 0.4),
                   rgba=label, collide=False))
  return Body(name, "free", gs, mass=mass)


def landmark(name, half, rgba, extra=()):
  return Body(name, "fixed", [Geom(f"{name}_g", "box", half, rgba=rgba)] + list(extra))


def plate(kind="fixed"):
  g = [Geom("plate_g", "box", (0.07, 0.07, 0.006), rgba=(0.93, 0.93, 0.9, 1))]
  return Body("plate", kind, g, mass=0.25)


def stove(with_knob: bool):
  extra = [Geom("burner", "box", (0.045, 0.045, 0.002), pos=(0.02, 0.02, 0.021),
                rgba=(0.3, 0.08, 0.06, 1), collide=False)]
  bodies = [landmark("stove", (0.1, 0.1, 0.02), (0.22, 0.22, 0.24, 1), extra)]
  if with_knob:
    bodies.append(Body("knob", "child", [
        Geom("knob_g", "box", (0.025, 0.008, 0.014), rgba=(0.85, 0.85, 0.88, 1), collide="gripper"),
        Geom("knob_base", "box", (0.016, 0.016, 0.003), pos=(0, 0, -0.013), rgba=(0.1, 0.1, 0.1, 1),
             collide=False)],
        mass=0.02, pos=(-0.07, -0.07, 0.034), parent="stove", joint=("hinge", (0, 0, 1), (0, 1.57), 0.3)))
  return bodies


CAB_HALF = (0.1, 0.12, 0.11)


def cabinet(with_drawers: bool):
  bodies = [landmark("cabinet", CAB_HALF, (0.55, 0.36, 0.2, 1))]
  if with_drawers:
    for name, rel_z in (("top_drawer", 0.02), ("middle_drawer", -0.06)):
      bodies.append(Body(name, "child", [
          Geom(f"{name}_bottom", "box", (0.08, 0.1, 0.005), rgba=(0.5, 0.33, 0.18, 1)),
          Geom(f"{name}_front", "box", (0.005, 0.115, 0.035), pos=(-0.105, 0, 0.03),
               rgba=(0.62, 0.42, 0.24, 1), collide=False),
          Geom(f"{name}_handle", "box", (0.02, 0.008, 0.012), pos=(-0.13, 0, 0.035),
               rgba=(0.8, 0.8, 0.82, 1), collide="gripper")],
          mass=0.5, pos=(0, 0, rel_z), parent="cabinet", joint=("slide", (-1, 0, 0), (0, 0.16), 15.0)))
  return bodies


HANDLE_OFF = np.array([-0.13, 0.0, 0.035])  # handle centre relative to its drawer body


# --- expert plan skills --------------------------------------------------------
# A waypoint: ref (3 body names or None = absolute), off (3), carry (body|None),
# grip (-1 open / +1 close), yaw (rad, about world z from home), tol (m), speed
# (max |action| on the position axes), min_steps, max_steps.

def wp(ref, off, grip, carry=None, yaw=0.0, tol=0.012, speed=1.0, min_steps=0, max_steps=60):
  if isinstance(ref, str) or ref is None:
    ref = (ref, ref, ref)
  return dict(ref=tuple(ref), off=tuple(float(x) for x in off), grip=float(grip), carry=carry,
              yaw=float(yaw), tol=float(tol), speed=float(speed), min_steps=int(min_steps),
              max_steps=int(max_steps))


TRANSIT_Z = 0.30
# Half height from which place() lifts straight off the object before retreating:
# the bottle (0.06), not the 0.04 object-suite boxes.
TALL = 0.05


def pick(s: Suite, obj, lift_z=TRANSIT_Z, yaw=0.0, approach_z=None):
  """Grasp obj from above and lift it to lift_z (absolute).

  approach_z: first travel level at this absolute height to above the object
  (after a drawer pull the straight diagonal path would sweep the fingers
  through the open drawer and push it shut).
  """
  body = s.body(obj)
  h = body.half_height
  dz = float(np.clip(h - 0.02, 0.0, 0.03))
  # An object nearly as wide as the open gripper (the vision perturbation's enlarged bowls)
  # leaves the fingers < 8 mm of play: centre tightly over it before descending, or a
  # finger lands on its rim. (The fingers close along the body's y half-size at yaw 0.)
  play = robot.FINGER_OPEN - body.geoms[0].size[1]
  hover_tol = 0.005 if play < 0.008 else 0.02
  via = [] if approach_z is None else [wp((obj, obj, None), (0, 0, approach_z), -1, yaw=yaw, tol=0.03)]
  return via + [
      wp(obj, (0, 0, h + 0.08), -1, yaw=yaw, tol=hover_tol),
      wp(obj, (0, 0, dz), -1, yaw=yaw, tol=0.007, speed=0.5),
      wp(obj, (0, 0, dz), 1, yaw=yaw, tol=1.0, min_steps=6),
      wp((obj, obj, None), (0, 0, lift_z), 1, yaw=yaw, tol=0.03),
  ]


def place(s: Suite, obj, ref, dx=0.0, dy=0.0, surface=None, drop=0.008, yaw=0.0,
          retreat_z=TRANSIT_Z, via_z=None):
  """Put the carried obj with its centre above ref + (dx, dy, surface + half height).

  via_z: first carry the object level at this absolute height over the target
  (clears tall supports the straight path would scrape).
  """
  h = s.body(obj).half_height
  z = (s.top(ref) if surface is None else surface) + h
  via = [] if via_z is None else [wp((ref, ref, None), (dx, dy, via_z), 1, carry=obj, yaw=yaw, tol=0.03)]
  # A tall object (the bottle) stands on a small support: rise straight up off
  # it before the retreat, whose diagonal path would drag the open fingers
  # across its top and tip it over.
  clear = [wp(obj, (0, 0, h + 0.07), -1, yaw=yaw, tol=0.02, speed=0.5)] if h >= TALL else []
  return via + [
      wp(ref, (dx, dy, z + 0.07), 1, carry=obj, yaw=yaw, tol=0.015),
      wp(ref, (dx, dy, z + drop), 1, carry=obj, yaw=yaw, tol=0.007, speed=0.4),
      wp(ref, (dx, dy, z + drop), -1, carry=obj, yaw=yaw, tol=1.0, min_steps=5),
  ] + clear + [
      wp((ref, ref, None), (dx, dy, retreat_z), -1, yaw=yaw, tol=0.03),
  ]


def pull_drawer(drawer, dist=0.15):
  # Handle positions relative to the (static) cabinet, closed and pulled out.
  rel_z = {"top_drawer": 0.02, "middle_drawer": -0.06}[drawer]
  hz = rel_z + HANDLE_OFF[2]
  hx = HANDLE_OFF[0]
  return [
      wp("cabinet", (hx, 0, hz + 0.08), -1, tol=0.015),
      wp("cabinet", (hx, 0, hz), -1, tol=0.006, speed=0.4),
      wp("cabinet", (hx, 0, hz), 1, tol=1.0, min_steps=6),
      wp("cabinet", (hx - dist, 0, hz), 1, tol=0.01, speed=0.5, max_steps=40),
      wp("cabinet", (hx - dist, 0, hz), -1, tol=1.0, min_steps=4),
      wp("cabinet", (hx - dist, 0, hz + 0.12), -1, tol=0.03),
  ]


def turn_knob(angle=1.6):
  # The knob lags the wrist (finger slip on its 16 mm-thick handle and the hinge's
  # damping): a 1.0 rad wrist turn left it at 0.63 rad in the base scene and 0.54-0.63
  # on the mirrored (layout) side, against the 0.6 success threshold. 1.6 rad leaves
  # 0.80 (base) and 0.67-0.82 (layout), measured on goal/turn_on_stove inits 0-9.
  return [
      wp("knob", (0, 0, 0.08), -1, tol=0.015),
      wp("knob", (0, 0, 0.002), -1, tol=0.006, speed=0.4),
      wp("knob", (0, 0, 0.002), 1, tol=1.0, min_steps=6),
      wp("knob", (0, 0, 0.002), 1, yaw=angle, tol=0.02, min_steps=4, max_steps=30),
      wp("knob", (0, 0, 0.002), -1, yaw=angle, tol=1.0, min_steps=4),
      wp("knob", (0, 0, 0.12), -1, yaw=angle, tol=0.03),
  ]


def push_plate_front_of_stove():
  # Pads (closed) low against the plate's far edge, then push along +y.
  return [
      wp(("plate", "plate", None), (0, -0.12, 0.10), 1, tol=0.015),
      wp(("plate", "plate", None), (0, -0.12, 0.012), 1, tol=0.008, speed=0.5),
      wp(("plate", "stove", None), (0, -0.086, 0.012), 1, tol=0.008, speed=0.4, max_steps=60),
      wp(("plate", "stove", None), (0, -0.12, 0.12), -1, tol=0.03),
  ]


def on(obj, ref, top_rel, half, xy=0.05, tol_z=0.012):
  z = top_rel + half
  return ("rel", obj, ref, (-xy, -xy, z - tol_z), (xy, xy, z + tol_z))


# --- spatial ---------------------------------------------------------------------

def _spatial() -> Suite:
  bodies = [
      box_obj("bowl_a", (0.03, 0.03, 0.02), BLACK), box_obj("bowl_b", (0.03, 0.03, 0.02), BLACK),
      plate("fixed"),
      landmark("ramekin", (0.035, 0.035, 0.018), (0.9, 0.82, 0.66, 1)),
      landmark("cookie_box", (0.045, 0.075, 0.025), (0.86, 0.45, 0.15, 1),
               [Geom("cookie_label", "box", (0.03, 0.05, 0.0015), pos=(0, 0, 0.025),
                     rgba=(0.95, 0.85, 0.3, 1), collide=False)]),
      *stove(False), *cabinet(False)]
  base = dict(plate=(0.42, -0.16), ramekin=(0.42, 0.14), cookie_box=(0.6, -0.06),
              stove=(0.58, 0.26), cabinet=(0.62, -0.3), bowl_a=(0.42, -0.01), bowl_b=(0.56, 0.1))
  specs = [
      ("between_plate_ramekin", "between the plate and the ramekin", {}),
      ("next_to_ramekin", "next to the ramekin",
       dict(ramekin=(0.5, 0.04), bowl_a=(0.5, 0.13), bowl_b=(0.38, 0.0), cookie_box=(0.6, -0.08),
            stove=(0.6, 0.3))),
      ("table_center", "from table center",
       dict(bowl_a=(0.5, 0.0), bowl_b=(0.38, 0.2), ramekin=(0.62, 0.08), plate=(0.38, -0.18))),
      ("on_cookie_box", "on the cookie box",
       dict(cookie_box=(0.5, 0.08), bowl_a=("on", "cookie_box", 0.0, 0.0), bowl_b=(0.58, -0.05),
            ramekin=(0.36, 0.2), stove=(0.6, 0.3))),
      ("front_of_cabinet", "in front of the wooden cabinet",
       dict(bowl_a=(0.47, -0.3), bowl_b=(0.5, 0.1), plate=(0.38, -0.1), cookie_box=(0.6, 0.02),
            ramekin=(0.38, 0.22))),
      ("on_ramekin", "on the ramekin",
       dict(ramekin=(0.52, 0.08), bowl_a=("on", "ramekin", 0.0, 0.0), bowl_b=(0.4, 0.08))),
      ("next_to_cookie_box", "next to the cookie box",
       dict(cookie_box=(0.52, 0.02), bowl_a=(0.52, 0.145), bowl_b=(0.38, 0.04), ramekin=(0.62, -0.12),
            stove=(0.6, 0.3))),
      ("on_stove", "on the stove",
       dict(stove=(0.52, 0.2), bowl_a=("on", "stove", 0.0, 0.0), bowl_b=(0.45, 0.0), ramekin=(0.36, -0.02))),
      ("next_to_plate", "next to the plate",
       dict(plate=(0.42, -0.1), bowl_a=(0.42, 0.035), bowl_b=(0.58, 0.09), ramekin=(0.36, 0.2))),
      ("on_cabinet", "on the wooden cabinet",
       dict(cabinet=(0.56, -0.28), bowl_a=("on", "cabinet", 0.0, 0.02), bowl_b=(0.51, 0.04),
            cookie_box=(0.62, -0.02), plate=(0.36, -0.06))),
  ]
  # Verb swaps of the paper's OOD instruction table (libero_spatial_lang), in our task order.
  para_verbs = [("lift", "set"), ("take", "place"), ("lift", "put"), ("lift", "put"), ("take", "put"),
                ("grab", "set"), ("lift", "put"), ("lift", "set"), ("pick", "put"), ("lift", "put")]
  tasks = []
  s = Suite("spatial", bodies, tasks, MAX_STEPS["spatial"], vision={
      "bowl_a_g": dict(rgba=(0.55, 0.75, 0.95, 1), scale=1.15),
      "bowl_b_g": dict(rgba=(0.55, 0.75, 0.95, 1), scale=1.15),
      "plate_g": dict(rgba=(0.75, 0.78, 0.82, 1), scale=1.1),
      "stove_g": dict(rgba=(0.7, 0.7, 0.75, 1), specular=0.9),
      "cabinet_g": dict(rgba=(0.85, 0.85, 0.8, 1), checker=0.04)})
  for i, (name, rel, over) in enumerate(specs):
    lay = dict(base, **over)
    v1, v2 = para_verbs[i]
    rel0 = rel.replace("next to the cookie box", "beside the cookie box").replace(
        "next to the plate", "beside the plate")
    rel_p = (rel.replace("next to", "close to").replace("between", "in between").replace("on the", "on top of the")
             .replace("from table center", "from the middle of the table")
             .replace("in front of the wooden", "in front of the wood"))
    tasks.append(Task(
        name=name,
        instruction=f"pick up the black bowl {rel} and place it on the plate",
        paraphrases=[f"{v1} the black bowl {rel0} and {v2} it on the plate",
                     f"{v1} the black bowl {rel_p} and {v2} it on the plate",
                     f"move the black bowl {rel} onto the plate"],
        layout=lay,
        success=[on("bowl_a", "plate", 0.006, 0.02, xy=0.055)],
        plan=(lambda s: pick(s, "bowl_a", lift_z=0.38) + place(s, "bowl_a", "plate", via_z=0.38))
        if name == "on_cabinet" else (lambda s: pick(s, "bowl_a") + place(s, "bowl_a", "plate")),
        noise=0.01))
  return s


# --- object ----------------------------------------------------------------------

OBJECTS = {  # name: (body colour, label colour), LIBERO-Object's ten items
    "alphabet soup": ((0.8, 0.12, 0.1, 1), (0.95, 0.95, 0.9, 1)),
    "cream cheese": ((0.75, 0.87, 1.0, 1), (0.1, 0.25, 0.8, 1)),
    "salad dressing": ((0.35, 0.65, 0.2, 1), (0.95, 0.95, 0.9, 1)),
    "bbq sauce": ((0.32, 0.16, 0.07, 1), (0.95, 0.55, 0.1, 1)),
    "ketchup": ((0.85, 0.1, 0.1, 1), (0.2, 0.6, 0.2, 1)),
    "tomato sauce": ((0.95, 0.4, 0.2, 1), (0.95, 0.9, 0.2, 1)),
    "butter": ((1.0, 0.93, 0.55, 1), (0.85, 0.15, 0.15, 1)),
    "milk": ((0.97, 0.97, 0.97, 1), (0.2, 0.4, 0.9, 1)),
    "chocolate pudding": ((0.42, 0.26, 0.14, 1), (0.95, 0.95, 0.9, 1)),
    "orange juice": ((1.0, 0.62, 0.1, 1), (0.25, 0.6, 0.25, 1)),
}
OBJ_SPOTS = ((0.40, 0.04), (0.56, 0.04), (0.40, 0.2), (0.56, 0.2))
SLOT_HALF = (0.022, 0.022, 0.04)


def _object_init(rng, init_id, lay):
  lay = dict(lay)
  perm = rng.permutation(4)
  for k in range(4):
    lay[f"item{k}"] = OBJ_SPOTS[perm[k]]
  return lay


def _object() -> Suite:
  basket = landmark("basket", (0.085, 0.1, 0.005), (0.62, 0.48, 0.28, 1), [
      Geom("basket_w0", "box", (0.005, 0.1, 0.03), pos=(0.09, 0, 0.03), rgba=(0.55, 0.42, 0.24, 1)),
      Geom("basket_w1", "box", (0.005, 0.1, 0.03), pos=(-0.09, 0, 0.03), rgba=(0.55, 0.42, 0.24, 1)),
      Geom("basket_w2", "box", (0.095, 0.005, 0.03), pos=(0, 0.105, 0.03), rgba=(0.55, 0.42, 0.24, 1)),
      Geom("basket_w3", "box", (0.095, 0.005, 0.03), pos=(0, -0.105, 0.03), rgba=(0.55, 0.42, 0.24, 1))])
  items = [box_obj(f"item{k}", SLOT_HALF, (0.5, 0.5, 0.5, 1), mass=0.15, label=(1, 1, 1, 1))
           for k in range(4)]
  names = list(OBJECTS)
  tasks = []
  s = Suite("object", items + [basket], tasks, MAX_STEPS["object"], vision={
      **{f"item{k}_g": dict(scale=1.12) for k in range(4)},
      "basket_g": dict(rgba=(0.3, 0.3, 0.34, 1), specular=0.8),
      **{f"basket_w{k}": dict(rgba=(0.3, 0.3, 0.34, 1)) for k in range(4)}})
  for i, name in enumerate(names):
    distract = [names[(i + j) % 10] for j in (3, 5, 7)]
    rgba = {}
    for k, nm in enumerate([name] + distract):
      rgba[f"item{k}_g"], rgba[f"item{k}_label"] = OBJECTS[nm]
    tasks.append(Task(
        name=name.replace(" ", "_"),
        instruction=f"pick up the {name} and place it in the basket",
        paraphrases=[f"grab the {name} and put it in the basket",
                     f"lift the {name} and drop it into the basket",
                     f"take the {name} and place it inside the basket"],
        layout=dict(basket=(0.47, -0.2)), rgba=rgba,
        success=[("rel", "item0", "basket", (-0.075, -0.09, 0.0), (0.075, 0.09, 0.075))],
        plan=lambda s: pick(s, "item0") + place(s, "item0", "basket", drop=0.03),
        init_fn=_object_init, noise=0.02))
  return s


# --- goal / long (one scene) --------------------------------------------------------

GOAL_LAYOUT = dict(stove=(0.56, 0.24), cabinet=(0.68, -0.22), rack=(0.36, -0.42), plate=(0.38, 0.04),
                   bowl=(0.52, -0.04), cheese=(0.35, -0.12), bottle=(0.6, 0.05))


def _goal_scene():
  rack = landmark("rack", (0.05, 0.07, 0.015), (0.45, 0.45, 0.5, 1), [
      Geom("rack_rail0", "capsule", (0.006, 0.07), pos=(0.04, 0, 0.02), euler=(1.5708, 0, 0),
           rgba=(0.3, 0.3, 0.32, 1), collide=False),
      Geom("rack_rail1", "capsule", (0.006, 0.07), pos=(-0.04, 0, 0.02), euler=(1.5708, 0, 0),
           rgba=(0.3, 0.3, 0.32, 1), collide=False)])
  return [box_obj("bowl", (0.03, 0.03, 0.02), BLACK),
          box_obj("plate", (0.07, 0.07, 0.006), (0.93, 0.93, 0.9, 1), mass=0.25),
          box_obj("cheese", (0.025, 0.018, 0.015), (0.95, 0.95, 1.0, 1), mass=0.12,
                  label=(0.15, 0.3, 0.85, 1)),
          box_obj("bottle", (0.02, 0.02, 0.06), (0.1, 0.3, 0.12, 1), mass=0.25,
                  label=(0.9, 0.85, 0.7, 1)),
          *stove(True), *cabinet(True), rack]


GOAL_VISION = {"bowl_g": dict(scale=1.15, rgba=(0.6, 0.2, 0.2, 1)),
               "stove_g": dict(rgba=(0.78, 0.8, 0.84, 1), specular=0.9),   # metallic stove
               "bottle_g": dict(rgba=(0.55, 0.3, 0.1, 1), specular=0.6),
               "cabinet_g": dict(rgba=(0.85, 0.85, 0.82, 1), checker=0.04),  # textured cabinet
               "cheese_g": dict(scale=1.1)}
INDICATORS = [("burner", "knob_joint", 0.5, (1.0, 0.35, 0.05, 1))]

# Goal clauses. Resting heights: bowl 0.02, plate 0.006, cheese 0.015, bottle 0.06.
C = dict(
    mid_open=("joint_gt", "middle_drawer_joint", 0.1),
    top_open=("joint_gt", "top_drawer_joint", 0.08),
    bowl_in_top=("rel", "bowl", "top_drawer", (-0.07, -0.09, 0.01), (0.07, 0.09, 0.045)),
    cheese_in_top=("rel", "cheese", "top_drawer", (-0.07, -0.09, 0.008), (0.07, 0.09, 0.04)),
    plate_front=("rel", "plate", "stove", (-0.32, -0.07, -0.03), (-0.12, 0.07, 0.03)),
    bowl_on_plate=on("bowl", "plate", 0.006, 0.02),
    bowl_on_stove=on("bowl", "stove", 0.02, 0.02, xy=0.09),
    bowl_on_cab=on("bowl", "cabinet", 0.11, 0.02, xy=0.1),
    cheese_on_bowl=on("cheese", "bowl", 0.02, 0.015, xy=0.035),
    cheese_on_plate=on("cheese", "plate", 0.006, 0.015, xy=0.065),
    cheese_on_stove=on("cheese", "stove", 0.02, 0.015, xy=0.09),
    bottle_on_rack=on("bottle", "rack", 0.015, 0.06, xy=0.05),
    bottle_on_cab=on("bottle", "cabinet", 0.11, 0.06, xy=0.1),
    knob_on=("joint_gt", "knob_joint", 0.6),
)
BOWL_ON_PLATE_2 = ("rel", "bowl", "plate", (-0.07, -0.05, 0.014), (0.0, 0.05, 0.04))
CHEESE_ON_PLATE_2 = ("rel", "cheese", "plate", (0.0, -0.05, 0.009), (0.07, 0.05, 0.033))

# Skills of the goal scene, keyed like the clauses they achieve.
K = dict(
    mid_open=lambda s: pull_drawer("middle_drawer"),
    top_open=lambda s: pull_drawer("top_drawer"),
    bowl_in_top=lambda s: pick(s, "bowl", approach_z=TRANSIT_Z) + place(s, "bowl", "top_drawer", dx=0.01, surface=0.005),
    cheese_in_top=lambda s: pick(s, "cheese", approach_z=TRANSIT_Z) + place(s, "cheese", "top_drawer", dx=0.01, surface=0.005),
    plate_front=lambda s: push_plate_front_of_stove(),
    bowl_on_plate=lambda s: pick(s, "bowl") + place(s, "bowl", "plate"),
    bowl_on_stove=lambda s: pick(s, "bowl") + place(s, "bowl", "stove", dx=0.02, dy=0.02),
    bowl_on_cab=lambda s: pick(s, "bowl", lift_z=0.36) + place(s, "bowl", "cabinet", retreat_z=0.36),
    cheese_on_bowl=lambda s: pick(s, "cheese") + place(s, "cheese", "bowl"),
    cheese_on_plate=lambda s: pick(s, "cheese") + place(s, "cheese", "plate"),
    cheese_on_stove=lambda s: pick(s, "cheese") + place(s, "cheese", "stove", dx=0.02, dy=0.02),
    bottle_on_rack=lambda s: pick(s, "bottle", lift_z=0.34) + place(s, "bottle", "rack", retreat_z=0.34),
    bottle_on_cab=lambda s: pick(s, "bottle", lift_z=0.42) + place(s, "bottle", "cabinet", retreat_z=0.42),
    knob_on=lambda s: turn_knob(),
)


def _plan(*keys):
  return lambda s: sum((K[k](s) for k in keys), [])


def _goal() -> Suite:
  specs = [
      ("open_middle_drawer", "open the middle drawer of the cabinet", ["mid_open"],
       ["open the middle dresser of the cabinet", "pull open the cabinet's middle drawer",
        "open the drawer in the middle of the cabinet"]),
      ("open_top_drawer_put_bowl", "open the top drawer and put the bowl inside", ["top_open", "bowl_in_top"],
       ["slice open the top drawer and place the bowl inside", "pull out the top drawer and put the bowl in it",
        "open the highest drawer and place the bowl inside"]),
      ("push_plate_front_stove", "push the plate to the front of the stove", ["plate_front"],
       ["move the plate to the front of the stove", "slide the plate in front of the stove",
        "shove the plate to the front of the stove"]),
      ("put_bowl_on_plate", "put the bowl on the plate", ["bowl_on_plate"],
       ["place the bowl on top of the plate", "set the bowl onto the plate", "move the bowl onto the plate"]),
      ("put_bowl_on_stove", "put the bowl on the stove", ["bowl_on_stove"],
       ["place the bowl on the stove", "set the bowl on top of the stove", "move the bowl onto the stove"]),
      ("put_bowl_on_cabinet", "put the bowl on top of the cabinet", ["bowl_on_cab"],
       ["place the bowl on top of the cabinet", "set the bowl on the cabinet", "lift the bowl onto the cabinet"]),
      ("put_cheese_in_bowl", "put the cream cheese in the bowl", ["cheese_on_bowl"],
       ["place the cream cheese in the bowl", "drop the cream cheese into the bowl",
        "set the cream cheese inside the bowl"]),
      ("put_bottle_on_rack", "put the wine bottle on the rack", ["bottle_on_rack"],
       ["place the wine bottle on the rack", "set the wine bottle onto the rack",
        "move the wine bottle to the rack"]),
      ("put_bottle_on_cabinet", "put the wine bottle on top of the cabinet", ["bottle_on_cab"],
       ["place the wine bottle on top of the cabinet", "set the wine bottle on the cabinet",
        "lift the wine bottle onto the cabinet"]),
      ("turn_on_stove", "turn on the stove", ["knob_on"],
       ["switch on the stove", "turn the stove on", "rotate the knob to turn on the stove"]),
  ]
  tasks = [Task(n, ins, para, dict(GOAL_LAYOUT), [C[k] for k in keys], _plan(*keys), noise=0.012)
           for n, ins, keys, para in specs]
  return Suite("goal", _goal_scene(), tasks, MAX_STEPS["goal"], vision=GOAL_VISION,
               indicators=INDICATORS)


def _long() -> Suite:
  specs = [
      ("stove_then_bowl", "turn on the stove and put the bowl on it", ["knob_on", "bowl_on_stove"],
       ["switch on the stove and place the bowl on it"]),
      ("cheese_bowl_bottle_rack", "put the cream cheese in the bowl and put the wine bottle on the rack",
       ["cheese_on_bowl", "bottle_on_rack"],
       ["place the cream cheese in the bowl and set the wine bottle on the rack"]),
      ("middle_drawer_stove", "open the middle drawer of the cabinet and turn on the stove",
       ["mid_open", "knob_on"], ["pull open the middle drawer and switch on the stove"]),
      ("bowl_stove_bottle_cabinet", "put the bowl on the stove and put the wine bottle on top of the cabinet",
       ["bowl_on_stove", "bottle_on_cab"],
       ["place the bowl on the stove and set the wine bottle on top of the cabinet"]),
      ("plate_front_cheese_bowl", "push the plate to the front of the stove and put the cream cheese in the bowl",
       ["plate_front", "cheese_on_bowl"],
       ["move the plate to the front of the stove and place the cream cheese in the bowl"]),
      ("bowl_plate_stove", "put the bowl on the plate and turn on the stove", ["bowl_on_plate", "knob_on"],
       ["place the bowl on the plate and switch on the stove"]),
      ("bottle_rack_middle_drawer", "put the wine bottle on the rack and open the middle drawer of the cabinet",
       ["bottle_on_rack", "mid_open"], ["set the wine bottle on the rack and pull open the middle drawer"]),
      ("top_drawer_cheese", "open the top drawer and put the cream cheese inside", ["top_open", "cheese_in_top"],
       ["pull out the top drawer and place the cream cheese in it"]),
      ("bowl_cheese_plate", "put both the bowl and the cream cheese on the plate", ["both_plate"],
       ["place the bowl and the cream cheese on the plate"]),
      ("cheese_stove_bowl_cabinet", "put the cream cheese on the stove and put the bowl on top of the cabinet",
       ["cheese_on_stove", "bowl_on_cab"],
       ["place the cream cheese on the stove and set the bowl on top of the cabinet"]),
  ]
  tasks = []
  for n, ins, keys, para in specs:
    if keys == ["both_plate"]:
      succ = [BOWL_ON_PLATE_2, CHEESE_ON_PLATE_2]
      plan = lambda s: (pick(s, "bowl") + place(s, "bowl", "plate", dx=-0.035)
                        + pick(s, "cheese") + place(s, "cheese", "plate", dx=0.035))
    else:
      succ, plan = [C[k] for k in keys], _plan(*keys)
    alt = ins.replace("put", "place")
    alt = alt if alt != ins else "first " + ins.replace(" and ", ", then ", 1)
    para = para + [alt, ins.replace(" and ", " and then ", 1)]
    tasks.append(Task(n, ins, para, dict(GOAL_LAYOUT), succ, plan, noise=0.012))
  return Suite("long", _goal_scene(), tasks, MAX_STEPS["long"], vision=GOAL_VISION,
               indicators=INDICATORS)


_BUILDERS = {"spatial": _spatial, "object": _object, "goal": _goal, "long": _long}


def get_suite(name: str) -> Suite:
  """The MJX suite spec (scene, tasks, plans) named `name` (one of `SUITES`)."""
  if name not in _BUILDERS:
    raise ValueError(f"unknown suite {name!r}; expected one of {SUITES}")
  return _BUILDERS[name]()


def apply_vision(s: Suite) -> Suite:
  """The `vision` perturbation: recolour / rescale the geoms listed in suite.vision (physics and
  the success clauses' resting-height bands too)."""
  base, s = s, copy.deepcopy(s)
  for b in s.bodies:
    for g in b.geoms:
      v = s.vision.get(g.name)
      if v is None:
        continue
      if "rgba" in v:
        g.rgba = v["rgba"]
      if "scale" in v:
        sc = float(v["scale"])
        g.size = tuple(float(x) * sc for x in g.size)
        for g2 in b.geoms[1:]:  # keep decorations attached to the scaled body
          if g2 is not g and g.name.endswith("_g"):
            g2.size = (g2.size[0] * sc, g2.size[1] * sc, g2.size[2] * sc)
            g2.pos = tuple(float(x) * sc for x in g2.pos)
  for t in s.tasks:  # identity colours of recoloured geoms follow the perturbation
    for gname in list(t.rgba):
      if "rgba" in s.vision.get(gname, {}):
        t.rgba[gname] = s.vision[gname]["rgba"]
    t.success = [_follow_sizes(c, base, s) for c in t.success]
  return s


def _follow_sizes(clause, old: Suite, new: Suite):
  """A 'rel' clause's height band moved by what the rescale did to the resting height.

  An object resting on `ref` sits at top(ref) + half_height(obj) above ref's origin; a
  band written for the base sizes would reject the enlarged object resting where it
  physically must (the 15%-larger bowl lifts the cheese on it by 4.5 mm).
  Assumes the clause is an on/in relation: a side-by-side one (plate_front: plate next
  to the stove) would shift by -half_height(ref) instead, and no perturbation rescales the
  bodies of such a clause.
  """
  if clause[0] != "rel":
    return clause
  kind, obj, ref, lo, hi = clause
  dz = (new.top(ref) - old.top(ref)) + (new.body(obj).half_height - old.body(obj).half_height)
  if dz == 0.0:
    return clause
  return (kind, obj, ref, (lo[0], lo[1], lo[2] + dz), (hi[0], hi[1], hi[2] + dz))
