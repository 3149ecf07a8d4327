"""Vector-env and renderer throughput: control steps/s and rendered env-frames/s.

Modes:
  env     control steps/s of `ddvla_jax.envs.make_env(suite)` for each batch
          size, physics only and physics + rendering both cameras (one jitted
          lax.scan of `--steps` steps with random actions, timed after compile).
  render  render-only microbenchmark of `ddvla_jax.envs.render.Renderer` on
          the suite's model: ms per batch and env-frames/s (both cameras) for a
          few renderer layouts, compile time and XLA temp memory; plus
          `mujoco.mjx.ray` on the same scene as the baseline it replaces.
  all     both.

  python benchmarks/env_throughput.py --mode all --out benchmarks/results/env_throughput_h100.json
  python benchmarks/env_throughput.py --tiny          # CPU smoke test, B=4 (env: rendered only)

Anchor: MuJoCo Playground's PandaPickCube with Madrona batch rendering runs
~35k env steps/s with one 128x128 camera on an RTX 4090.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import sys
import time
import traceback

from ddvla_jax import benchmarking as bench
from ddvla_jax import hardware

ANCHOR = {
    "name": "MuJoCo Playground PandaPickCube + Madrona batch renderer",
    "env_steps_per_s": 35000,
    "cameras": 1,
    "resolution": "128x128",
    "device": "NVIDIA RTX 4090",
    "note": "goal: beat it on one H100 with two 128x128 cameras",
}


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--mode", choices=("all", "env", "render"), default="all")
  p.add_argument("--suite", default="spatial")
  p.add_argument("--batch", type=int, nargs="+", default=[64, 512, 1024, 4096])
  p.add_argument("--env-render", choices=("both", "on", "off"), default="both",
                 help="--mode env: physics only (off), physics + both cameras (on), or both")
  p.add_argument("--res", type=int, default=128, help="square image size for both cameras")
  p.add_argument("--steps", type=int, default=50, help="control steps per timed env rollout")
  p.add_argument("--repeats", type=int, default=3, help="timed repetitions (median reported)")
  p.add_argument("--renderers", nargs="+", default=["unrolled", "major", "unrolled_shadows"],
                 help="renderer settings for --mode render: <layout>[_chunkN][_bchunkN][_shadows], "
                      "layout in unrolled|major|minor (raycast.LAYOUTS; also e.g. minor, major_chunk8, "
                      "unrolled_bchunk1024)")
  p.add_argument("--no-mjx-ray", action="store_true", help="skip the mjx.ray baseline")
  p.add_argument("--mjx-ray-batch", type=int, default=16)
  p.add_argument("--mjx-ray-res", type=int, default=64)
  p.add_argument("--tiny", action="store_true",
                 help="CPU smoke run: B=4, 32x32, 3 steps, 3 repeats, default renderer, rendered env only")
  p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/env_throughput_<device>.json)")
  a = p.parse_args(argv)
  if a.tiny:
    a.batch, a.res, a.steps, a.repeats = [4], 32, 3, 3
    a.renderers = ["unrolled"]
    a.mjx_ray_batch, a.mjx_ray_res = 4, 32
  return a


def _time(fn, repeats):
  """(compile+first-run seconds, median seconds of `repeats` further runs)."""
  import jax
  t0 = time.perf_counter()
  jax.block_until_ready(fn())
  first = time.perf_counter() - t0
  times_ms, _ = bench.time_calls(fn, repeats=repeats, warmup=0)
  return first, statistics.median(times_ms) / 1e3


def _error(e):
  return bench.error_text(e, limit=600)


# --- env --------------------------------------------------------------------


def _make_env(suite, render, res):
  """make_env(suite, ...) passing only the render/resolution options it accepts."""
  from ddvla_jax import envs
  if not hasattr(envs, "make_env"):
    raise RuntimeError("ddvla_jax.envs.make_env does not exist yet")
  params = inspect.signature(envs.make_env).parameters
  kw = {}
  for name in ("render", "render_images", "with_images"):
    if name in params:
      kw[name] = render
  for name in ("image_size", "resolution"):
    if name in params:
      kw[name] = res
  if "height" in params and "width" in params:
    kw["height"], kw["width"] = res, res
  if not render and not any(k in kw for k in ("render", "render_images", "with_images")):
    raise RuntimeError(f"make_env{inspect.signature(envs.make_env)} has no option to turn rendering off")
  return envs.make_env(suite, **kw), kw


def bench_env(args):
  import jax
  import jax.numpy as jnp
  rows = []
  modes = {"both": (False, True), "on": (True,), "off": (False,)}[args.env_render]
  for render in ((True,) if args.tiny else modes):  # tiny: one (slow) env compile
    try:
      env, kw = _make_env(args.suite, render, args.res)
    except Exception as e:  # noqa: BLE001 - report and go on
      rows.append({"render": render, "error": _error(e)})
      continue
    ntasks = int(getattr(env, "num_tasks", 10))
    for b in args.batch:
      row = {"render": render, "cameras": 2 if render else 0, "res": args.res if render else None,
             "batch": b, "steps": args.steps, "make_env_kwargs": {k: v for k, v in kw.items()}}
      try:
        task_ids = jnp.arange(b, dtype=jnp.int32) % ntasks
        init_ids = (jnp.arange(b, dtype=jnp.int32) // ntasks) % 50
        state = jax.jit(env.reset)(jax.random.PRNGKey(0), task_ids, init_ids)

        @jax.jit
        def rollout(state, key):
          def body(carry, _):
            s, k = carry
            k, sub = jax.random.split(k)
            act = jax.random.uniform(sub, (b, 7), minval=-0.3, maxval=0.3)
            s = env.step(s, act)
            return (s, k), None
          (s, _), _ = jax.lax.scan(body, (state, key), None, length=args.steps)
          return s

        key = jax.random.PRNGKey(1)
        first, sec = _time(lambda: rollout(state, key), args.repeats)
        row.update(compile_and_first_s=round(first, 3), seconds=sec,
                   steps_per_s=b * args.steps / sec)
      except Exception as e:  # noqa: BLE001 - OOM at large B etc.: record and continue
        row["error"] = _error(e)
        traceback.print_exc()
      print(json.dumps(row), flush=True)
      rows.append(row)
  return rows


# --- render -----------------------------------------------------------------


def _render_model(suite):
  """The suite's MjModel, from make_env (no rendering, no physics compile needed)."""
  env, _ = _make_env(suite, False, 32)
  return env.mj_model, f"make_env({suite!r}).mj_model"


def _states(m, n):
  """n distinct MjData poses (free bodies and arm jittered), stacked as numpy."""
  import mujoco
  import numpy as np
  rng = np.random.default_rng(0)
  try:
    from ddvla_jax.envs import scene as S
    q0 = S.home_qpos(m)
  except Exception:  # noqa: BLE001
    q0 = np.array(m.qpos0)
  out = []
  for _ in range(n):
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    for j in range(m.njnt):
      adr = m.jnt_qposadr[j]
      if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
        d.qpos[adr:adr + 2] += rng.uniform(-0.05, 0.05, 2)
      elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
        d.qpos[adr] += rng.uniform(-0.1, 0.1)
    d.mocap_pos[:] = d.mocap_pos + 0.0
    mujoco.mj_forward(m, d)
    out.append(d)
  stack = lambda f: np.stack([f(d) for d in out])
  return (stack(lambda d: d.geom_xpos), stack(lambda d: d.geom_xmat.reshape(-1, 3, 3)),
          stack(lambda d: d.cam_xpos), stack(lambda d: d.cam_xmat.reshape(-1, 3, 3))), out


def _renderer_kwargs(name):
  """Renderer(**kw) for a setting name like "major_chunk8_shadows" (see --renderers)."""
  kw = {"layout": "unrolled"}
  for part in name.split("_"):
    if part in ("major", "minor", "unrolled"):
      kw["layout"] = part
    elif part.startswith("chunk"):
      kw["geom_chunk"] = int(part[5:])
    elif part.startswith("bchunk"):
      kw["batch_chunk"] = int(part[6:])
    elif part == "shadows":
      kw["shadows"] = True
    else:
      raise ValueError(f"unknown renderer setting part {part!r} in {name!r}")
  return kw


def bench_render(args):
  import jax
  import jax.numpy as jnp
  import mujoco
  import numpy as np
  from ddvla_jax.envs.render import Renderer
  m, source = _render_model(args.suite)
  cams = [n for n in ("agentview", "wrist") if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, n) >= 0]
  (gx, gm, cx, cm), datas = _states(m, 16)
  info = {"model_source": source, "ngeom": int(m.ngeom), "cameras": cams,
          "geom_types": {mujoco.mjtGeom(int(t)).name: int(c)
                         for t, c in zip(*np.unique(m.geom_type, return_counts=True))}}
  rows = []
  for setting in args.renderers:
    kw = _renderer_kwargs(setting)
    r = Renderer(m, cams, args.res, args.res, **kw)
    info.setdefault("visible_geoms", int(len(r.visible_geom_ids)))
    for b in args.batch:
      row = {"renderer": setting, "batch": b, "res": args.res, "views": len(cams)}
      try:
        tile = lambda x: jnp.asarray(np.resize(x, (b,) + x.shape[1:]), jnp.float32)
        inp = [tile(x) for x in (gx, gm, cx, cm)]
        t0 = time.perf_counter()
        fn = jax.jit(lambda *a: r.render(*a)).lower(*inp).compile()
        row["compile_s"] = round(time.perf_counter() - t0, 3)
        try:
          ma = fn.memory_analysis()
          row["xla_temp_mb"] = round(ma.temp_size_in_bytes / 2**20, 1)
        except Exception:  # noqa: BLE001 - not every backend reports it
          pass
        first, sec = _time(lambda: fn(*inp), args.repeats)
        row.update(first_run_s=round(first, 3), ms=round(sec * 1e3, 3),
                   env_frames_per_s=round(b / sec, 1), images_per_s=round(b * len(cams) / sec, 1))
      except Exception as e:  # noqa: BLE001
        row["error"] = _error(e)
      print(json.dumps(row), flush=True)
      rows.append(row)
  base = None
  if not args.no_mjx_ray:
    base = _mjx_ray_baseline(m, datas, cams[0], args)
    print(json.dumps({"mjx_ray_baseline": base}), flush=True)
  return {"info": info, "rows": rows, "mjx_ray_baseline": base}


def _mjx_ray_baseline(m, datas, cam, args):
  """mjx.ray over every pixel of one camera vs Renderer.segment, same states and size."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mujoco import mjx
  from ddvla_jax.envs.render import Renderer
  b, res = args.mjx_ray_batch, args.mjx_ray_res
  out = {"batch": b, "res": res, "views": 1, "camera": cam}
  try:
    mx = mjx.put_model(m)
    if m.nmat == 0:  # mjx.ray indexes mat_rgba even when the model has no materials
      mx = mx.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    # mjx.ray reads only the poses; copy them from the CPU states into fresh mjx.Data
    # (put_data would reject CPU states with more contacts than MJX allocates).
    d0 = mjx.make_data(mx)
    pick = lambda f: jnp.asarray(np.stack([f(datas[i % len(datas)]) for i in range(b)]), jnp.float32)
    dxb = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), d0).replace(
        geom_xpos=pick(lambda d: d.geom_xpos), geom_xmat=pick(lambda d: d.geom_xmat.reshape(-1, 3, 3)),
        cam_xpos=pick(lambda d: d.cam_xpos), cam_xmat=pick(lambda d: d.cam_xmat.reshape(-1, 3, 3)))
    r = Renderer(m, [cam], res, res)
    dirs = jnp.asarray(r.camera_rays[0])  # camera-frame pixel rays, as the renderer casts them
    cid = int(r.camera_ids[0])

    def one(dd):
      vec = dirs @ dd.cam_xmat[cid].T
      return jax.vmap(lambda v: mjx.ray(mx, dd, dd.cam_xpos[cid], v, (1, 1, 1, 0, 0, 0))[1])(vec)

    f_ray = jax.jit(jax.vmap(one))
    f_seg = jax.jit(lambda dd: r.segment(dd.geom_xpos, dd.geom_xmat, dd.cam_xpos, dd.cam_xmat))
    f_rgb = jax.jit(lambda dd: r.render(dd.geom_xpos, dd.geom_xmat, dd.cam_xpos, dd.cam_xmat))
    _, t_ray = _time(lambda: f_ray(dxb), args.repeats)
    _, t_seg = _time(lambda: f_seg(dxb), args.repeats)
    _, t_rgb = _time(lambda: f_rgb(dxb), args.repeats)
    ids_ray = np.asarray(f_ray(dxb)).reshape(b, -1)
    ids_seg = np.asarray(f_seg(dxb))[:, 0].reshape(b, -1)
    out.update(mjx_ray_ms=round(t_ray * 1e3, 2), segment_ms=round(t_seg * 1e3, 2),
               render_ms=round(t_rgb * 1e3, 2), speedup_segment=round(t_ray / t_seg, 1),
               pixel_id_agreement=float((ids_ray == ids_seg).mean()))
  except Exception as e:  # noqa: BLE001
    out["error"] = _error(e)
  return out


def _table(result):
  lines = []
  if result.get("env"):
    lines += ["| B | physics only steps/s | physics + 2 cams steps/s |", "|---|---|---|"]
    by = {}
    for r in result["env"]:
      if "batch" in r:
        by.setdefault(r["batch"], {})[r["render"]] = r
    lines += [f"| error ({'render' if r['render'] else 'physics'}) | {r['error'][:120]} | |"
              for r in result["env"] if "batch" not in r]
    for b, d in sorted(by.items()):
      cell = lambda x: f"{x['steps_per_s']:.0f}" if x and "steps_per_s" in x else (x or {}).get("error", "-")[:40]
      lines.append(f"| {b} | {cell(d.get(False))} | {cell(d.get(True))} |")
  if result.get("render"):
    lines += ["", "| renderer | B | ms/batch | env-frames/s (2 cams) | temp MB |", "|---|---|---|---|---|"]
    for r in result["render"]["rows"]:
      # Results committed before the renderer setting had its own word call it "variant".
      lines.append(f"| {r.get('renderer', r.get('variant'))} | {r['batch']} | {r.get('ms', r.get('error', '')[:40])} | "
                   f"{r.get('env_frames_per_s', '-')} | {r.get('xla_temp_mb', '-')} |")
  return "\n".join(lines)


def main(argv=None):
  args = parse_args(argv)
  import mujoco
  info = hardware.device_info()
  result = {
      "benchmark": "env_throughput",
      "device": info["device_kind"],
      "platform": info["platform"],
      "num_devices": info["num_devices"],
      "jax": info["jax_version"],
      "mujoco": mujoco.__version__,
      "python": info["python"],
      "host": info["hostname"],
      "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
      "args": vars(args),
      "anchor": ANCHOR,
  }
  if args.mode in ("all", "render"):
    result["render"] = bench_render(args)
  if args.mode in ("all", "env"):
    result["env"] = bench_env(args)
  out = args.out
  if out is None:
    tag = "".join(c if c.isalnum() else "_" for c in result["device"].lower()).strip("_")
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                       f"env_throughput_{tag}{'_tiny' if args.tiny else ''}.json")
  bench.write_report(result, out)
  print(_table(result))
  print(f"wrote {out}")
  return result


if __name__ == "__main__":
  sys.exit(0 if main() else 1)
