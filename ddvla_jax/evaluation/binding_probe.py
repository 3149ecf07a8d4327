"""Can the network learn where the item the instruction names stands? A probe of the object suite.

  python -m ddvla_jax.evaluation.binding_probe --config=configs/mjx.py:mini --out=DIR [--steps=600] [--config.x=y]

Every object-suite policy so far reaches for one box spot whatever the instruction names
(`benchmarks/results/mjx_object_small_*`: 84 of 85 successes from one spot, the distractor there picked
in most failures). The action loss teaches the name-to-item binding only through the approach, a few
tokens of each chunk. This probe gives the same network a direct loss for it: the run's `VLAConfig`
(random init, as `train` builds it from the config) plus a linear head on the mean hidden state of an
all-[MASK] action block (what the decoder's first step reads), trained with cross-entropy to say which
of the four box spots (`tasks.OBJ_SPOTS`) holds the named item, from the first frame of each
(task, init). Train: the demo tables (init seeds 1 and 7920, 1000 scenes; `--train_tables=N`: the first N
tables that demos draw from, 500 N scenes, the scenes of 50 N demos per task); test: the eval tables
(seed 0, 500 scenes). Chance is 25% (the majority spot's share is reported beside it).

A probe that learns this says the towers and the backbone can bind the name, so an auxiliary loss of
this kind is worth adding to training; one that does not points at the towers, the image size or the
data. Proprio is zeros (the question is about vision and language). Writes DIR/binding_probe.json
(accuracy and loss at each evaluated step) and DIR/binding_probe.png.
"""
from __future__ import annotations

import json
import os
import time
from typing import Dict, Tuple

import numpy as np

DEMO_SEED = 1             # the demo tables' first seed (train._demo_seed); the k-th: generate.table_seeds
TRAIN_TABLES = 2          # tables of 50 inits per task: the scenes of 100 demos per task
TEST_SEED = 0             # the eval tables


def scenes(suite: str, seed, image_size: int, batch: int = 100) -> Dict[str, np.ndarray]:
  """First frames of every (task, init) of `suite`'s tables for `seed` (an int or a tuple of seeds):
  {"images": [N, V, S, S, 3] uint8, "task": [N] int32, "spot": [N] int32 (index into OBJ_SPOTS of item0,
  the item the task names), "instruction": [N] str}. Object suite only: the other suites have no spots."""
  import jax
  from ddvla_jax.envs import suite as suite_lib
  from ddvla_jax.envs.tasks import OBJ_SPOTS
  if suite != "object":
    raise ValueError(f"suite={suite!r}: the binding probe needs the object suite's four box spots")
  env = suite_lib.make_env(suite, image_size=image_size, seed=seed)
  tids = np.repeat(np.arange(env.num_tasks, dtype=np.int32), env.num_inits)
  iids = np.tile(np.arange(env.num_inits, dtype=np.int32), env.num_tasks)
  reset = jax.jit(lambda t, i: env.reset(jax.random.PRNGKey(0), t, i).obs["images"])
  images = np.concatenate([np.asarray(reset(tids[a:a + batch], iids[a:a + batch]))
                           for a in range(0, len(tids), batch)])
  qadr = env._free_qadr["item0"]
  xy = np.asarray(env._init_qpos)[tids, iids, qadr:qadr + 2]                       # [N, 2]
  d = np.linalg.norm(xy[:, None] - np.asarray(OBJ_SPOTS)[None], axis=-1)           # [N, 4]
  return {"images": images, "task": tids, "spot": d.argmin(1).astype(np.int32),
          "instruction": np.asarray(env.instructions(tids))}


def build(cfg, instructions) -> Tuple[object, object, object]:
  """(VLAConfig, text tokenizer, VLA module) exactly as `train` builds them from `cfg` for these instructions."""
  from ddvla_jax import train as train_lib
  from ddvla_jax.models import vla as vla_lib
  tok = train_lib._build_text_tokenizer(cfg, instructions)
  mc = train_lib.build_model_config(cfg, tok, instructions)
  if mc.action_head == "flow":
    raise ValueError("the binding probe reads a token head's [MASK] block; the flow head has none")
  return mc, tok, vla_lib.VLA(mc)


def only_tasks(d: Dict[str, np.ndarray], tasks) -> Dict[str, np.ndarray]:
  """The scenes of `tasks` (task ids) alone; None or empty keeps all."""
  if not tasks:
    return d
  keep = np.isin(d["task"], np.asarray(list(tasks), np.int32))
  return {k: v[keep] for k, v in d.items()}


def run(cfg, out: str, steps: int = 600, batch_size: int = 64, lr: float = 3e-4, eval_every: int = 100,
        seed: int = 0, progress: bool = True, tasks=None, train_tables: int = TRAIN_TABLES) -> dict:
  """Trains and tests the probe (module docstring); `tasks`: task ids to keep (one task: one item, one
  instruction, so the probe asks only whether the towers find that item's colours); `train_tables`: init
  tables of 50 scenes per task to train on (more: does more data bind the names?). Returns the result dict."""
  import jax
  import jax.numpy as jnp
  import optax
  from ddvla_jax import text
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.envs import generate
  if steps < 1:
    raise ValueError(f"steps must be >= 1 (the last step is evaluated and written); got {steps}")
  if train_tables < 1:
    raise ValueError(f"train_tables must be >= 1 (tables of 50 inits per task to train on); got {train_tables}")
  train_seeds = generate.table_seeds(DEMO_SEED, train_tables)
  suite = cfg.data.suite
  base = vla_lib.preset(cfg.model.preset)
  t0 = time.time()
  train = only_tasks(scenes(suite, train_seeds, base.image_size), tasks)
  test = only_tasks(scenes(suite, TEST_SEED, base.image_size), tasks)
  t_scenes = time.time() - t0
  instructions = sorted(set(train["instruction"].tolist()))
  mc, tok, model = build(cfg, instructions)
  ids = {}
  for name, d in (("train", train), ("test", test)):
    ids[name] = text.encode_prompts(tok, d["instruction"].tolist(), mc.max_prompt_len, template=cfg.model.prompt_template)
  v = mc.num_views

  def inputs(d, p, idx):
    images = jnp.asarray(d["images"][idx][:, :v])
    b = images.shape[0]
    return (images, jnp.ones((b, v), bool), jnp.zeros((b, max(mc.proprio_dim, 1)), jnp.float32),
            jnp.asarray(p[0][idx]), jnp.asarray(p[1][idx]), jnp.full((b, mc.action_len), mc.num_bins, jnp.int32))

  k_init, k_head, k_data = jax.random.split(jax.random.PRNGKey(seed), 3)
  import flax.linen as nn
  vla_params = nn.meta.unbox(vla_lib.init_params(mc, k_init))
  d = mc.llm.hidden_size
  params = {"vla": vla_params, "head": {"w": 0.02 * jax.random.normal(k_head, (d, 4), jnp.float32),
                                        "b": jnp.zeros((4,), jnp.float32)}}

  def logits_fn(params, batch):
    h = model.apply({"params": params["vla"]}, *batch, method=vla_lib.VLA.action_hidden)  # [B, L, d]
    return h.astype(jnp.float32).mean(1) @ params["head"]["w"] + params["head"]["b"]      # [B, 4]

  def loss_fn(params, batch, labels):
    lg = logits_fn(params, batch)
    return optax.softmax_cross_entropy_with_integer_labels(lg, labels).mean(), lg

  opt = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, min(50, steps // 10), steps, lr / 10),
                    weight_decay=0.01)
  opt_state = opt.init(params)

  @jax.jit
  def step(params, opt_state, batch, labels):
    (loss, lg), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, labels)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, (lg.argmax(-1) == labels).mean()

  predict = jax.jit(lambda params, batch: logits_fn(params, batch).argmax(-1))

  def accuracy(params, d, p):
    pred = np.concatenate([np.asarray(predict(params, inputs(d, p, np.arange(a, min(a + 100, len(d["spot"]))))))
                           for a in range(0, len(d["spot"]), 100)])
    per_task = {int(t): float((pred[d["task"] == t] == d["spot"][d["task"] == t]).mean()) for t in np.unique(d["task"])}
    return float((pred == d["spot"]).mean()), per_task, np.bincount(pred, minlength=4).tolist()

  dev = jax.devices()[0]
  header = {"suite": suite, "preset": cfg.model.preset, "image_size": mc.image_size, "num_views": v,
            "attention": mc.attention, "steps": steps, "batch_size": batch_size, "lr": lr, "seed": seed,
            "train_scenes": int(len(train["spot"])), "test_scenes": int(len(test["spot"])),
            "train_seeds": list(train_seeds), "test_seed": TEST_SEED,
            "tasks": sorted(int(t) for t in np.unique(train["task"])),
            "chance": 0.25, "test_majority_spot_share": float(np.bincount(test["spot"], minlength=4).max() / len(test["spot"])),
            "scenes_s": round(t_scenes, 1),
            "device": "cpu" if dev.platform == "cpu" else f"{dev.platform}:{dev.device_kind}",
            "param_count": int(vla_lib.param_count(vla_params))}
  rng = np.random.default_rng(seed)
  rows, bar = [], None
  if progress:
    from tqdm import tqdm
    bar = tqdm(total=steps, desc="binding probe", unit="step")
  t1 = time.time()
  recent = []
  for s in range(1, steps + 1):
    idx = rng.integers(0, len(train["spot"]), batch_size)
    params, opt_state, loss, acc = step(params, opt_state, inputs(train, ids["train"], idx), jnp.asarray(train["spot"][idx]))
    recent.append((float(loss), float(acc)))
    if bar is not None:
      bar.update(1)
      bar.set_postfix(loss=f"{float(loss):.3f}")
    if s % eval_every == 0 or s == steps:
      test_acc, per_task, counts = accuracy(params, test, ids["test"])
      rows.append({"step": s, "train_loss": float(np.mean([r[0] for r in recent])),
                   "train_batch_accuracy": float(np.mean([r[1] for r in recent])),
                   "test_accuracy": test_acc, "test_accuracy_per_task": per_task, "test_predicted_spots": counts})
      recent = []
      # Written at every evaluation, not only at the end: a probe cut by a job's time limit keeps its rows.
      result = dict(header, rows=rows, complete=s == steps, train_s=round(time.time() - t1, 1))
      _write(out, result)
      if bar is not None:
        bar.write(f"step {s}: train loss {rows[-1]['train_loss']:.3f}, train batch accuracy "
                  f"{rows[-1]['train_batch_accuracy']:.1%}, test accuracy {test_acc:.1%}")
  if bar is not None:
    bar.close()
  figure(result, os.path.join(out, "binding_probe.png"))
  return result


def _write(out: str, result: dict) -> None:
  """DIR/binding_probe.json, replaced whole (a reader never sees half a file)."""
  from ddvla_jax import fileio
  fileio.atomic_write(os.path.join(out, "binding_probe.json"), json.dumps(result, indent=1))


def figure(result: dict, path: str) -> None:
  from ddvla_jax import figures
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  rows = result["rows"]
  fig, ax = plt.subplots(figsize=(6.5, 3.6))
  ax.plot([r["step"] for r in rows], [100 * r["train_batch_accuracy"] for r in rows], "o-", label="train batches")
  ax.plot([r["step"] for r in rows], [100 * r["test_accuracy"] for r in rows], "s-", label="test (eval tables)")
  ax.axhline(25, color="grey", ls="--", lw=1, label="chance (4 spots)")
  ax.set_xlabel("probe step")
  ax.set_ylabel("which spot holds the named item, %")
  ax.set_ylim(0, 100)
  ax.set_title(f"binding probe: {result['preset']}, {result['suite']}, {result['image_size']} px, {result['device']}",
               fontsize=9)
  ax.legend(fontsize=8)
  figures.save(fig, path)  # (closes the figure)


def main(argv):
  from absl import flags
  FLAGS = flags.FLAGS
  del argv
  res = run(FLAGS.config, FLAGS.out, steps=FLAGS.steps, batch_size=FLAGS.batch_size, lr=FLAGS.lr,
            eval_every=FLAGS.eval_every, seed=FLAGS.seed, tasks=[int(t) for t in FLAGS.tasks],
            train_tables=FLAGS.train_tables)
  last = res["rows"][-1]
  print(f"binding probe ({res['preset']}, {res['device']}): test accuracy {last['test_accuracy']:.1%} after "
        f"{res['steps']} steps (chance 25%, majority spot {res['test_majority_spot_share']:.1%}); "
        f"wrote {os.path.join(FLAGS.out, 'binding_probe.json')}")


if __name__ == "__main__":
  from absl import app, flags
  from ddvla_jax import train as _train  # noqa: F401  (defines --config, the training config file, as train reads it)
  flags.DEFINE_string("out", None, "output directory", required=True)
  flags.DEFINE_integer("steps", 600, "probe training steps")
  flags.DEFINE_integer("batch_size", 64, "scenes per step")
  flags.DEFINE_float("lr", 3e-4, "peak learning rate (warmup then cosine to a tenth)")
  flags.DEFINE_integer("eval_every", 100, "steps between test evaluations")
  flags.DEFINE_integer("seed", 0, "init and batch-order seed")
  flags.DEFINE_list("tasks", [], "task ids to keep (default all ten)")
  flags.DEFINE_integer("train_tables", TRAIN_TABLES, "init tables of 50 scenes per task to train on (the demos' first N)")
  flags.mark_flag_as_required("config")

  def _main(argv):
    flags.FLAGS.config.data.suite = "object"
    main(argv)

  app.run(_main)
