"""How far the scripted expert turns goal's stove knob when it grasps the knob off its centre.

    python benchmarks/knob_grasp_offset.py > benchmarks/results/knob_grasp_offset_cpu/log.txt

The policies' knob failures close the gripper ~0.8 cm short of the knob's centre along -x
(`grasp_trace --grasp_body=knob`, benchmarks/results/mjx_goal_mini_prevaction_5k_cpu/knob_task9/). This
runs the expert itself on "turn on the stove", inits 0-9 of the seed-0 tables, with every waypoint of its
knob plan (`envs.tasks.turn_knob`) moved by dx along x, for the plan's wrist turn (1.6 rad) and a wider
one (2.2 rad), and prints success and the knob's final angle (min / median / max; threshold 0.6 rad).
The plan builder is wrapped for each row's rollout only (the expert reads it when it is built). Physics only, CPU,
~1 min per row (each row compiles its own expert rollout).
"""
import time

import numpy as np

from ddvla_jax.envs import tasks
from ddvla_jax.envs.expert import run_expert
from ddvla_jax.envs.suite import Env

PLAN = tasks.turn_knob


def shifted(angle: float, dx: float):
  """turn_knob's waypoints for a wrist turn of `angle` rad, their knob-relative offsets moved by dx (m) in x."""
  return lambda *_: [dict(w, off=(w["off"][0] + dx, *w["off"][1:])) for w in PLAN(angle)]


def main(inits: int = 10) -> None:
  for angle in (1.6, 2.2):
    for dx in (0.0, -0.005, -0.008, -0.011):
      t0 = time.time()
      tasks.turn_knob = shifted(angle, dx)
      try:  # the plans are built with the expert, so the wrapped builder stays until the rollout ran
        env = Env("goal", image_size=1, render=False, seed=0)
        t = env.task_id("turn_on_stove")
        state, _ = run_expert(env, np.full(inits, t, np.int32), np.arange(inits, dtype=np.int32))
      finally:
        tasks.turn_knob = PLAN
      _, joint, _, lo, _ = (np.asarray(x) for x in env._succ)
      q = np.asarray(state.data.qpos)[:, joint[t, 0]]
      print(f"wrist turn {angle} rad, grasp dx {100 * dx:+.1f} cm: success {int(np.asarray(state.success).sum())}/"
            f"{inits}, knob min/median/max {np.round(np.percentile(q, [0, 50, 100]), 2).tolist()} rad "
            f"(threshold {lo[t, 0, 0]:.2f}; {time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
  main()
