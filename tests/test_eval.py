"""`python -m ddvla_jax.eval` end to end from a workdir alone, determinism, bad input."""
import json
import os
import shutil

import pytest

from _fixtures import REPO, run_module, write_tiny_dataset


@pytest.fixture(scope="module")
def env_vars(tmp_path_factory):
  return {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax_cache")),
          "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, env_vars):
  data = write_tiny_dataset(tmp_path_factory.mktemp("data"))
  wd = tmp_path_factory.mktemp("wd")
  run_module("ddvla_jax.train", f"--config={REPO}/configs/libero.py:tiny", f"--workdir={wd}",
             "--config.data.source=rlds", f"--config.data.rlds_dir={data}", "--config.train.steps=4",
             "--config.train.save_every=4", "--config.train.log_every=2", env=env_vars)
  return wd


EVAL_ARGS = ("--suite=spatial", "--tasks=0,3", "--episodes_per_task=2", "--max_steps=8", "--seed=3")


def test_eval_from_workdir_alone_is_valid_and_deterministic(workdir, tmp_path, env_vars):
  out1 = tmp_path / "r1"
  p = run_module("ddvla_jax.eval", f"--workdir={workdir}", *EVAL_ARGS, f"--out={out1}", env=env_vars)
  assert "suite spatial" in p.stdout and "all" in p.stdout
  r1 = json.loads((out1 / "results.json").read_text())
  assert r1["suite"] == "spatial" and r1["episodes"] == 4 and r1["checkpoint_step"] == 4
  assert [t["task_id"] for t in r1["tasks"]] == [0, 3]
  assert all(t["episodes"] == 2 and 0 <= t["successes"] <= 2 for t in r1["tasks"])
  assert r1["decoder"]["steps"] == 12 and r1["decoder"]["remask"] is True
  for key in ("seeds", "device", "date", "wall_time_s", "compile_time_s", "success_rate"):
    assert key in r1
  assert (out1 / "decoding_order.png").stat().st_size > 1000
  # The same seed twice gives the same results; here in-process, from the checkpoint dir alone.
  from ddvla_jax.evaluation import mjx as eval_lib
  from ddvla_jax.policy import Policy
  policy = Policy.from_checkpoint(str(workdir))
  kw = dict(task_ids=[0, 3], episodes_per_task=2, max_steps=8, seed=3, image_size=32)
  a = eval_lib.evaluate_suite(policy, "spatial", **kw)
  b = eval_lib.evaluate_suite(policy, "spatial", **kw)
  strip = lambda r: {k: v for k, v in r.items() if k not in ("wall_time_s", "compile_time_s")}
  assert strip(a) == strip(b)
  assert strip(a)["tasks"] == r1["tasks"]


@pytest.mark.slow
def test_decoder_flags_reach_the_results(workdir, tmp_path, env_vars):
  out = tmp_path / "r"
  run_module("ddvla_jax.eval", f"--workdir={workdir}", "--suite=goal", "--tasks=1", "--episodes_per_task=1",
             "--max_steps=4", "--steps=1", "--noremask", "--ranking=random", f"--out={out}", "--nofigure",
             env=env_vars)
  r = json.loads((out / "results.json").read_text())
  assert r["decoder"]["steps"] == 1 and r["decoder"]["remask"] is False and r["decoder"]["ranking"] == "random"


def test_eval_bad_input(workdir, tmp_path, env_vars):
  empty = tmp_path / "empty"
  empty.mkdir()
  p = run_module("ddvla_jax.eval", f"--workdir={empty}", "--suite=spatial", check=False, env=env_vars)
  assert p.returncode == 2 and "not a ddvla_jax training workdir" in p.stderr
  p = run_module("ddvla_jax.eval", f"--workdir={workdir}", "--suite=kitchen", check=False, env=env_vars)
  assert p.returncode == 2 and "unknown suite 'kitchen'" in p.stderr
  p = run_module("ddvla_jax.eval", f"--workdir={workdir}", "--suite=spatial", "--perturbation=rainbow", check=False,
                 env=env_vars)
  assert p.returncode == 2 and "rainbow" in p.stderr
  # A checkpoint whose stored config lacks a section.
  broken = tmp_path / "broken"
  shutil.copytree(workdir, broken)
  cfg = json.loads((broken / "meta" / "config.json").read_text())
  del cfg["decode"]
  (broken / "meta" / "config.json").write_text(json.dumps(cfg))
  p = run_module("ddvla_jax.eval", f"--workdir={broken}", "--suite=spatial", check=False, env=env_vars)
  assert p.returncode == 2 and "lacks the 'decode' section" in p.stderr
  # No checkpoints at all.
  shutil.rmtree(broken / "checkpoints")
  p = run_module("ddvla_jax.eval", f"--workdir={broken}", "--suite=spatial", check=False, env=env_vars)
  assert p.returncode == 2 and "checkpoints" in p.stderr
