"""The object-suite binding probe (`ddvla_jax.evaluation.binding_probe`): its labels are where the named
item stands, and its head and training learn a label the prompt alone decides."""
import json

import jax
import numpy as np
import pytest

from _fixtures import load_module
from ddvla_jax.envs import suite as suite_lib
from ddvla_jax.envs.tasks import OBJ_SPOTS
from ddvla_jax.evaluation import binding_probe


def _tiny_cfg():
  cfg = load_module("configs/mjx.py").get_config("tiny")
  cfg.data.suite = "object"
  return cfg


@pytest.fixture(scope="module")
def object_scenes():
  """The eval tables' first frames at 8 px, rendered once for the module's tests."""
  return binding_probe.scenes("object", 0, image_size=8)


def test_scene_labels_are_the_spot_of_the_item_the_instruction_names(object_scenes):
  d = object_scenes
  env = suite_lib.make_env("object", image_size=8, seed=0)
  assert d["images"].shape == (500, len(env.cameras), 8, 8, 3) and d["images"].dtype == np.uint8
  # Where item0 (the named item) stands after a reset, read from the physics state, not the init tables.
  sel = np.arange(0, 500, 7)
  state = env.reset(jax.random.PRNGKey(0), d["task"][sel], np.tile(np.arange(50), 10)[sel])
  xy = np.asarray(state.data.xpos)[:, env.body_id("item0"), :2]
  nearest = np.linalg.norm(xy[:, None] - np.asarray(OBJ_SPOTS)[None], axis=-1).argmin(1)
  np.testing.assert_array_equal(d["spot"][sel], nearest)
  assert sorted(np.bincount(d["spot"], minlength=4) > 50) == [True] * 4   # every spot holds the target often
  names = [n.replace("_", " ") for n in env.task_names]
  assert all(names[t] in instr for t, instr in zip(d["task"], d["instruction"]))
  with pytest.raises(ValueError, match="object suite"):
    binding_probe.scenes("spatial", 0, image_size=8)


def test_the_probe_learns_a_spot_that_the_instruction_alone_decides(monkeypatch, tmp_path, object_scenes):
  """Blank images, the spot a function of the task: only the prompt tokens tell the head the answer, so
  a probe whose features or head did not see them would stay at chance (25%)."""
  made = object_scenes   # one render serves both splits

  def fake(suite, seed, image_size, batch=100):
    d = dict(made, images=np.zeros((len(made["task"]), made["images"].shape[1], image_size, image_size, 3), np.uint8))
    d["spot"] = (d["task"] % 4).astype(np.int32)
    return d

  monkeypatch.setattr(binding_probe, "scenes", fake)
  written = []   # what a job cut after each write would have left on disk
  real_write = binding_probe._write
  monkeypatch.setattr(binding_probe, "_write", lambda out, r: (written.append(json.loads(json.dumps(r))), real_write(out, r)))
  res = binding_probe.run(_tiny_cfg(), str(tmp_path), steps=80, batch_size=32, lr=3e-3, eval_every=40, progress=False)
  assert res["rows"][-1]["test_accuracy"] > 0.9
  saved = json.load(open(tmp_path / "binding_probe.json"))
  assert saved["rows"][-1]["test_accuracy"] == res["rows"][-1]["test_accuracy"] and saved["chance"] == 0.25
  assert (tmp_path / "binding_probe.png").exists()
  # The first evaluation is on disk before training goes on, marked incomplete.
  assert [len(w["rows"]) for w in written][:1] == [1] and not written[0]["complete"]
  assert written[0]["rows"][0]["step"] == 40 and saved["complete"]


def test_train_tables_picks_the_demo_tables_the_probe_trains_on(monkeypatch, tmp_path, object_scenes):
  """--train_tables=N trains on the first N init tables that demos draw from (generate.table_seeds), and
  tests on the eval tables (seed 0) whatever N is."""
  seen = []

  def fake(suite, seed, image_size, batch=100):
    seen.append(seed)
    return dict(object_scenes, images=np.zeros((500,) + object_scenes["images"].shape[1:2] + (image_size, image_size, 3), np.uint8))

  monkeypatch.setattr(binding_probe, "scenes", fake)
  res = binding_probe.run(_tiny_cfg(), str(tmp_path), steps=1, batch_size=8, progress=False, train_tables=3)
  assert seen == [(1, 7920, 15839), 0] and res["train_seeds"] == [1, 7920, 15839]
  with pytest.raises(ValueError, match="train_tables"):
    binding_probe.run(_tiny_cfg(), str(tmp_path), steps=1, train_tables=0, progress=False)
