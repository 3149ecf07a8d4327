"""`python -m ddvla_jax.train`: smoke run, kill/resume, sharding, bad input."""
import json
import os
import signal
import subprocess
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _fixtures import REPO, run_module, write_tiny_dataset

TRAIN = "ddvla_jax.train"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return write_tiny_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
  # Subprocesses share compiled executables, so only the first run pays for XLA.
  return {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax_cache")),
          "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def _args(workdir, dataset, *extra):
  return [f"--config={REPO}/configs/libero.py:tiny", f"--workdir={workdir}", "--config.data.source=rlds",
          f"--config.data.rlds_dir={dataset}", *extra]


def _metrics(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(l) for l in f]


def _final_params(workdir, step):
  from ddvla_jax import checkpoints
  ckpt = checkpoints.Checkpointer(str(workdir), read_only=True)
  item = ckpt.manager.restore(step, args=__import__("orbax.checkpoint", fromlist=["args"]).args.Composite(
      params=__import__("orbax.checkpoint", fromlist=["args"]).args.StandardRestore()))
  ckpt.close()
  return item["params"]


def test_cli_trains_checkpoints_and_loss_goes_down(tmp_path, dataset, cache_env):
  wd = tmp_path / "wd"
  run_module(TRAIN, *_args(wd, dataset), env=cache_env)
  m = _metrics(wd)
  assert m[-1]["step"] == 60
  assert m[-1]["loss"] < m[0]["loss"] - 0.5
  for k in ("masked_token_accuracy", "lr", "grad_norm", "samples_per_s"):
    assert np.isfinite(m[-1][k])
  assert sorted(os.listdir(wd / "checkpoints")) == ["20", "40", "60"]
  for f in ("config.json", "model_config.json", "action_tokenizer.json", "norm_stats.json", "text_tokenizer"):
    assert (wd / "meta" / f).exists(), f
  assert any(n.startswith("events") for n in os.listdir(wd / "tb"))
  # Rerunning a finished run resumes at the last step and trains nothing more.
  before = (wd / "metrics.jsonl").read_text()
  run_module(TRAIN, *_args(wd, dataset), env=cache_env)
  assert (wd / "metrics.jsonl").read_text() == before
  # An incompatible config on the same workdir fails fast and leaves the checkpoints alone.
  stamp = {n: os.stat(wd / "checkpoints" / n).st_mtime_ns for n in os.listdir(wd / "checkpoints")}
  p = run_module(TRAIN, *_args(wd, dataset, "--config.model.horizon=4"), env=cache_env, check=False)
  assert p.returncode == 2 and "incompatible model config" in p.stderr and "horizon" in p.stderr
  assert {n: os.stat(wd / "checkpoints" / n).st_mtime_ns for n in os.listdir(wd / "checkpoints")} == stamp


def test_kill_and_resume_matches_uninterrupted_run(tmp_path, dataset, cache_env):
  extra = ("--config.train.steps=24", "--config.optim.total_steps=24", "--config.train.save_every=4",
           "--config.train.log_every=4", "--config.train.async_checkpoints=False")
  ref = tmp_path / "ref"
  run_module(TRAIN, *_args(ref, dataset, *extra), env=cache_env)

  wd = tmp_path / "killed"
  env = dict(os.environ, JAX_PLATFORMS="cpu", **cache_env)
  env.pop("XLA_FLAGS", None)
  proc = subprocess.Popen([sys.executable, "-m", TRAIN, *_args(wd, dataset, *extra)], cwd=REPO, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 600
  while time.time() < deadline and not (wd / "checkpoints" / "12").exists():
    time.sleep(0.05)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  steps = sorted(int(n) for n in os.listdir(wd / "checkpoints") if n.isdigit())
  assert steps and steps[-1] < 24, f"the run finished before it was killed: {steps}"
  run_module(TRAIN, *_args(wd, dataset, *extra), env=cache_env)
  a, b = _final_params(ref, 24), _final_params(wd, 24)
  for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


def test_partial_checkpoint_is_never_picked(tmp_path):
  from ddvla_jax import checkpoints
  ckpt = checkpoints.Checkpointer(str(tmp_path), async_save=False)
  params = {"w": jnp.ones((3,))}
  ckpt.save(5, params, {"m": jnp.zeros((3,))}, {"step": 5, "data": {}})
  ckpt.close()
  # A crash mid-save leaves an orbax tmp dir: it must not count as a step.
  os.makedirs(tmp_path / "checkpoints" / "9.orbax-checkpoint-tmp" / "params")
  ckpt = checkpoints.Checkpointer(str(tmp_path), read_only=True)
  assert ckpt.latest_step() == 5
  with pytest.raises(checkpoints.CheckpointError, match="step 9 is not among"):
    ckpt.restore(9, params)
  ckpt.close()


def test_bad_inputs_fail_fast_with_named_problem(tmp_path, dataset, cache_env):
  p = run_module(TRAIN, *_args(tmp_path / "a", tmp_path / "nope"), env=cache_env, check=False)
  assert p.returncode != 0 and "nope" in (p.stderr + p.stdout)
  empty = tmp_path / "empty"
  empty.mkdir()
  p = run_module(TRAIN, *_args(tmp_path / "b", empty), env=cache_env, check=False)
  assert p.returncode != 0 and "empty" in (p.stderr + p.stdout)
  p = run_module(TRAIN, *_args(tmp_path / "c", dataset, "--config.model.bogus_key=1"), env=cache_env, check=False)
  assert p.returncode != 0 and "bogus_key" in (p.stderr + p.stdout)
  p = run_module(TRAIN, *_args(tmp_path / "d", dataset, "--config.objective.objective=bert"), env=cache_env,
                 check=False)
  assert p.returncode == 2 and "objective='bert'" in p.stderr


def test_sharded_train_step_matches_single_device():
  """Mesh data=2 x fsdp=4 on 8 fake CPU devices vs one device: same loss and params."""
  from ddvla_jax import sharding, train_step as ts
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.tokenizer import ActionTokenizer
  assert jax.device_count() == 8
  cfg = vla_lib.preset("tiny", num_views=1, horizon=2)
  model = vla_lib.VLA(cfg)
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  opt = ts.OptimizerConfig(learning_rate=1e-3, warmup_steps=1, total_steps=10)
  rng = np.random.default_rng(0)
  batch = {"images": rng.integers(0, 255, (8, 1, 32, 32, 3)).astype(np.uint8),
           "view_valid": np.ones((8, 1), bool), "proprio": rng.normal(size=(8, 8)).astype(np.float32),
           "prompt_ids": rng.integers(4, 100, (8, cfg.max_prompt_len)).astype(np.int32),
           "prompt_valid": np.ones((8, cfg.max_prompt_len), bool),
           "actions": rng.uniform(-1, 1, (8, 2, 7)).astype(np.float32)}

  def run(mesh):
    init = lambda r: vla_lib.init_params(cfg, r)
    boxed = jax.eval_shape(init, jax.random.key(0))
    psh = sharding.param_shardings(boxed, mesh)
    params = jax.jit(lambda r: nn.unbox(init(r)), out_shardings=psh)(jax.random.key(0))
    tx = ts.make_optimizer(opt)
    state = ts.TrainState.create(params, tx)
    step = ts.make_train_step(ts.vla_apply_fn(model), tok, ts.ObjectiveConfig())
    for i in range(2):
      state, m = step(state, sharding.shard_batch(batch, mesh), jax.random.key(i))
    return jax.device_get(state.params), float(m["loss"]), psh

  p1, l1, _ = run(sharding.make_mesh(devices=jax.devices()[:1]))
  p8, l8, psh = run(sharding.make_mesh(data=2, fsdp=4))
  # Something is really split over fsdp.
  assert any("fsdp" in str(s.spec) for s in jax.tree_util.tree_leaves(psh))
  assert l8 == pytest.approx(l1, rel=1e-5)
  for x, y in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p8)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_default_mjx_data_path_generates_caches_and_trains(tmp_path, cache_env):
  """No data flags: MJX expert demos are generated once, cached as RLDS, and trained on."""
  wd, cache = tmp_path / "wd", tmp_path / "demos"
  args = [f"--config={REPO}/configs/libero.py:tiny", f"--workdir={wd}", "--config.data.episodes_per_task=1",
          f"--config.data.cache_dir={cache}", "--config.train.steps=4", "--config.train.save_every=4",
          "--config.train.log_every=2"]
  run_module(TRAIN, *args, env=cache_env)
  (demo_dir,) = [d for d in cache.iterdir() if d.is_dir()]
  assert (demo_dir / "COMPLETE").exists()
  assert _metrics(wd)[-1]["step"] == 4
  stamp = os.stat(demo_dir / "COMPLETE").st_mtime_ns
  run_module(TRAIN, *args[:1], f"--workdir={tmp_path / 'wd2'}", *args[2:], env=cache_env)
  assert os.stat(demo_dir / "COMPLETE").st_mtime_ns == stamp  # reused, not regenerated


def test_prompt_length_is_derived_from_the_data_and_never_cuts_a_training_prompt():
  """`model.max_prompt_len=0` sizes the prompt to the longest templated
  training instruction (+ headroom): tiny's fixed 24 once cut every spatial
  prompt (29 ids with the template) before "... on the plate"."""
  sys.path.insert(0, str(REPO))
  from configs import libero
  from ddvla_jax import text
  from ddvla_jax import train as train_lib
  from ddvla_jax.envs import tasks
  from ddvla_jax.train import TrainingError
  instructions = [t.instruction for s in tasks.SUITES for t in tasks.get_suite(s).tasks]
  for variant in ("tiny", "small"):
    cfg = libero.get_config(variant)
    tok = text.BuiltinTextTokenizer.build_for_prompts(instructions, template=cfg.model.prompt_template)
    longest = text.longest_prompt(tok, instructions, cfg.model.prompt_template)
    assert longest > 24  # the spatial prompts: tiny's old fixed 24 cut their "... on the plate"
    n = train_lib.prompt_length(cfg, tok, instructions)
    assert longest + train_lib.PROMPT_HEADROOM <= n < longest + train_lib.PROMPT_HEADROOM + 8
    ids, valid = text.encode_prompts(tok, instructions, n, template=cfg.model.prompt_template, on_overflow="error")
    full = [tok.encode(text.format_prompt(i, cfg.model.prompt_template)) for i in instructions]
    assert [list(r[v]) for r, v in zip(ids, valid)] == full
    cfg.model.max_prompt_len = longest - 1
    with pytest.raises(TrainingError, match="would cut the longest training prompt"):
      train_lib.prompt_length(cfg, tok, instructions)
