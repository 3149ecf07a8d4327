"""Data pipeline: OpenVLA LIBERO RLDS write/read (TF-free), stats, windows, augmentation, iterator state."""
import io
import json
import os
import types

import jax
import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from ddvla_jax.data import augment as aug  # noqa: E402
from ddvla_jax.data import pipeline, rlds, spec, stats, tfrecord, writer  # noqa: E402

LENGTHS = (7, 9, 5)
SIZE = 32


def _smooth_images(rng, t, size=SIZE):
  """[t, size, size, 3] uint8 gradients with a random colour per frame (JPEG-friendly)."""
  yy, xx = np.mgrid[0:size, 0:size] / size
  base = np.stack([yy, xx, 0.5 * (yy + xx)], -1)
  col = rng.uniform(0.2, 0.8, (t, 1, 1, 3))
  return (255 * np.clip(0.6 * base[None] + 0.4 * col, 0, 1)).astype(np.uint8)


def make_episodes(seed=0, lengths=LENGTHS, size=SIZE):
  rng = np.random.default_rng(seed)
  eps = []
  for k, t in enumerate(lengths):
    action = rng.uniform(-1, 1, (t, 7)).astype(np.float32)
    action[:, 6] = np.where(np.arange(t) < t // 2, -1.0, 1.0)
    eps.append({"image": _smooth_images(rng, t, size), "wrist_image": _smooth_images(rng, t, size),
                "state": rng.normal(size=(t, 8)).astype(np.float32), "action": action,
                "language_instruction": f"put the bowl {k % 2} on the plate"})
  return eps


@pytest.fixture(scope="module")
def episodes():
  return make_episodes()


@pytest.fixture(scope="module")
def jpeg_dir(tmp_path_factory, episodes):
  return rlds.write_episodes(str(tmp_path_factory.mktemp("jpeg")), episodes, image_size=SIZE)


@pytest.fixture(scope="module")
def png_dir(tmp_path_factory, episodes):
  return rlds.write_episodes(str(tmp_path_factory.mktemp("png")), episodes, image_size=SIZE, image_encoding="png")


def _features_spec(features):
  """Flattened (path -> type, shape, dtype, encoding) for comparing feature dicts, docs ignored."""
  out = {}
  for path, f in spec.flatten_features(features).items():
    if isinstance(f, (tfds.features.Dataset, tfds.features.FeaturesDict)):
      out[path] = type(f).__name__
    else:
      out[path] = (type(f).__name__, tuple(f.shape), np.dtype(f.np_dtype).name, getattr(f, "encoding_format", None))
  return out


def _build_tfds(data_dir, name, features, examples, file_format="array_record"):
  """Builds a dataset the way OpenVLA's rlds_dataset_builder scripts do (GeneratorBasedBuilder).

  The only difference: images are passed as JPEG bytes, since tfds encodes
  numpy images with TensorFlow.
  """
  def body(ns):
    ns["name"] = name
    ns["VERSION"] = tfds.core.Version("1.0.0")
    ns["_info"] = lambda self: tfds.core.DatasetInfo(builder=self, features=features)
    ns["_split_generators"] = lambda self, dl: {"train": self._generate_examples()}
    ns["_generate_examples"] = lambda self: iter(examples)
  cls = types.new_class("_TestBuilder", (tfds.core.GeneratorBasedBuilder,), {"skip_registration": True}, body)
  b = cls(data_dir=str(data_dir), file_format="array_record")
  b.download_and_prepare(download_dir=str(data_dir / "dl"))
  if file_format == "tfrecord":
    writer.array_record_to_tfrecord(b.data_dir)
  return str(b.data_dir)


def _jpeg(a):
  from PIL import Image
  buf = io.BytesIO()
  Image.fromarray(a).save(buf, format="JPEG", quality=95)
  return buf.getvalue()


def _openvla_libero_features(h):
  """The features dict of OpenVLA's LIBERO RLDS builders (LIBERO_Spatial_dataset_builder.py), at h x h."""
  f = tfds.features
  return f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "image": f.Image(shape=(h, h, 3), dtype=np.uint8, encoding_format="jpeg"),
              "wrist_image": f.Image(shape=(h, h, 3), dtype=np.uint8, encoding_format="jpeg"),
              "state": f.Tensor(shape=(8,), dtype=np.float32),
              "joint_state": f.Tensor(shape=(7,), dtype=np.float32),
          }),
          "action": f.Tensor(shape=(7,), dtype=np.float32),
          "discount": f.Scalar(dtype=np.float32),
          "reward": f.Scalar(dtype=np.float32),
          "is_first": f.Scalar(dtype=np.bool_),
          "is_last": f.Scalar(dtype=np.bool_),
          "is_terminal": f.Scalar(dtype=np.bool_),
          "language_instruction": f.Text(),
      }),
      "episode_metadata": f.FeaturesDict({"file_path": f.Text()}),
  })


def _openvla_examples(episodes, drop=(), state_dim=8):
  for k, ep in enumerate(episodes):
    t = len(ep["action"])
    steps = []
    for i in range(t):
      obs = {"image": _jpeg(ep["image"][i]), "wrist_image": _jpeg(ep["wrist_image"][i]),
             "state": np.resize(ep["state"][i], state_dim).astype(np.float32),
             "joint_state": np.zeros(7, np.float32)}
      for d in drop:
        obs.pop(d, None)
      steps.append({"observation": obs, "action": ep["action"][i], "discount": 1.0,
                    "reward": float(i == t - 1), "is_first": i == 0, "is_last": i == t - 1,
                    "is_terminal": i == t - 1, "language_instruction": ep["language_instruction"]})
    yield f"/demos/task_{k}.hdf5_0", {"steps": steps, "episode_metadata": {"file_path": f"/demos/task_{k}.hdf5"}}


# ------------------------------------------------------------------ RLDS files

def test_write_read_roundtrip_exact_spec(jpeg_dir, png_dir, episodes):
  ds = rlds.open_dataset(jpeg_dir)
  assert ds.file_format == "array_record" and len(ds) == len(episodes)
  assert _features_spec(ds.features) == _features_spec(rlds.libero_features(SIZE, "jpeg"))
  assert _features_spec(ds.features) == _features_spec(_openvla_libero_features(SIZE))
  png = rlds.open_dataset(png_dir)
  for i, ep in enumerate(episodes):
    got = ds[i]
    t = len(ep["action"])
    for k in ("image", "wrist_image"):
      assert got[k].shape == (t, SIZE, SIZE, 3) and got[k].dtype == np.uint8
      assert np.abs(got[k].astype(int) - ep[k]).mean() < 2.0  # JPEG q95 on smooth images
      assert np.array_equal(png[i][k], ep[k])  # PNG is lossless
    np.testing.assert_array_equal(got["state"], ep["state"])
    np.testing.assert_array_equal(got["action"], ep["action"])
    assert got["state"].dtype == got["action"].dtype == np.float32
    assert got["language_instruction"] == ep["language_instruction"]
    assert got["joint_state"].shape == (t, 7) and not got["joint_state"].any()
    assert got["file_path"] == f"ddvla_mjx/episode_{i:06d}"
  # RLDS flags as OpenVLA's builder sets them for demos
  raw = ds.builder.as_data_source("train")[1]["steps"]  # tfds's own (numpy) decoding
  flags = [(bool(raw[t]["is_first"]), bool(raw[t]["is_last"]), bool(raw[t]["is_terminal"]), float(raw[t]["reward"]))
           for t in range(len(raw))]
  assert flags[0] == (True, False, False, 0.0) and flags[-1] == (False, True, True, 1.0)
  assert all(f == (False, False, False, 0.0) for f in flags[1:-1])
  # our record parsing / per-step scan gives what tfds decodes
  for t in range(len(raw)):
    one = ds.step_images(1, t)
    for k in ("image", "wrist_image"):
      np.testing.assert_array_equal(one[k], raw[t]["observation"][k])
    np.testing.assert_array_equal(ds.lowdim(1)["state"][t], raw[t]["observation"]["state"])


def test_tfrecord_is_read_without_tensorflow(tmp_path, episodes, png_dir, capsys):
  d = rlds.write_episodes(str(tmp_path), episodes, image_size=SIZE, image_encoding="png", file_format="tfrecord")
  # No tfds "Downloading and preparing dataset" line: nothing is downloaded.
  shown = capsys.readouterr()
  assert "download" not in (shown.out + shown.err).lower(), shown
  assert any(".tfrecord-" in f for f in os.listdir(d)) and not any("array_record" in f for f in os.listdir(d))
  ds = rlds.open_dataset(d)
  assert ds.file_format == "tfrecord"
  ref = rlds.open_dataset(png_dir)
  for i in (2, 0, 1):  # random access
    a, b = ds[i], ref[i]
    for k in ("image", "wrist_image", "state", "action"):
      np.testing.assert_array_equal(a[k], b[k])
  # record framing and CRCs are TFRecord's (length, masked crc32c of length, data, masked crc32c of data)
  src = tfrecord.TFRecordSource(ds.builder.info.splits["train"].filepaths, verify_crc=True)
  assert len(src) == len(episodes) and len(src[2]) > 0


def test_openvla_style_builder_dataset_is_accepted(tmp_path, episodes):
  """A dataset built like the published OpenVLA LIBERO RLDS ones (their features dict, TFRecord shards)."""
  d = _build_tfds(tmp_path, "libero_spatial_no_noops", _openvla_libero_features(SIZE), _openvla_examples(episodes),
                  file_format="tfrecord")
  ds = rlds.open_dataset(tmp_path / "libero_spatial_no_noops")  # the parent of the version dir works too
  assert ds.path == d and ds.file_format == "tfrecord"
  # tfds shuffles examples by key when building (as the published datasets are): match by file_path
  by_path = {ds.lowdim(i)["file_path"]: i for i in range(len(ds))}
  assert sorted(by_path) == [f"/demos/task_{k}.hdf5" for k in range(3)]
  for k, ep in enumerate(episodes):
    np.testing.assert_array_equal(ds.lowdim(by_path[f"/demos/task_{k}.hdf5"])["action"], ep["action"])
  it = pipeline.make_iterator(d, horizon=4, batch_size=4, process_index=0, process_count=1)
  b = next(it)
  assert b["images"].shape == (4, 2, SIZE, SIZE, 3) and b["actions"].shape == (4, 4, 7)


# --------------------------------------------------------------------- batches

def test_batches_shapes_dtypes_normalization_and_windows(png_dir, episodes):
  h = 4
  it = pipeline.make_iterator(png_dir, horizon=h, batch_size=6, image_size=24, seed=3, process_index=0,
                              process_count=1)
  n = sum(LENGTHS)
  assert len(it.dataset) == n and it.per_epoch == n
  st = it.stats
  seen = 0
  for _ in range(4):
    b = next(it)
    assert b["images"].shape == (6, 2, 24, 24, 3) and b["images"].dtype == np.uint8
    assert b["proprio"].shape == (6, 8) and b["proprio"].dtype == np.float32
    assert b["actions"].shape == (6, h, 7) and b["actions"].dtype == np.float32
    assert b["action_pad_mask"].shape == (6, h) and b["action_pad_mask"].dtype == np.bool_
    assert b["instruction_ids"].shape == (6,) and b["instruction_ids"].dtype == np.int32
    for j in range(6):
      e, p = int(b["episode_index"][j]), int(b["step_index"][j])
      ep = episodes[e]
      t = len(ep["action"])
      # proprio: q01/q99 normalized, clipped
      lo, hi = np.asarray(st["proprio"]["q01"]), np.asarray(st["proprio"]["q99"])
      np.testing.assert_allclose(b["proprio"][j], np.clip(2 * (ep["state"][p] - lo) / (hi - lo) - 1, -1, 1),
                                 rtol=1e-5, atol=1e-5)
      # window: actions p..p+h-1, last action repeated past the end, mask False there
      idx = np.arange(p, p + h)
      np.testing.assert_array_equal(b["action_pad_mask"][j], idx < t)
      np.testing.assert_array_equal(b["actions"][j], ep["action"][np.minimum(idx, t - 1)])
      assert it.instructions[b["instruction_ids"][j]] == ep["language_instruction"]
      # images: both cameras of step p, resized
      from PIL import Image
      ref = np.asarray(Image.fromarray(ep["wrist_image"][p]).resize((24, 24), Image.BILINEAR))
      np.testing.assert_array_equal(b["images"][j, 1], ref)
      seen += 1
  assert seen == 24
  assert len(it.instructions) == 2
  assert np.abs(b["proprio"]).max() <= 1.0


def test_last_step_window_is_all_padding_but_first(episodes):
  ds = pipeline.WindowDataset(episodes, horizon=5)
  t = LENGTHS[0]
  a, m = ds.window(0, t - 1)
  np.testing.assert_array_equal(m, [True, False, False, False, False])
  np.testing.assert_array_equal(a, np.repeat(episodes[0]["action"][-1:], 5, 0))
  a, m = ds.window(0, t - 3)
  np.testing.assert_array_equal(m, [True, True, True, False, False])
  np.testing.assert_array_equal(a[:3], episodes[0]["action"][t - 3:])
  np.testing.assert_array_equal(a[3:], episodes[0]["action"][[-1, -1]])
  a, m = ds.window(0, 0)
  assert m.all()


def test_in_memory_source_matches_disk(png_dir, episodes):
  kw = dict(horizon=3, batch_size=5, seed=11, process_index=0, process_count=1)
  disk = pipeline.make_iterator(png_dir, **kw)
  mem = pipeline.make_iterator(episodes, **kw)
  assert disk.stats["action"] == mem.stats["action"]
  for _ in range(5):
    a, b = next(disk), next(mem)
    assert a.keys() == b.keys()
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ----------------------------------------------------------------------- stats

def test_stats_values_gripper_flag_and_mask(episodes):
  st = stats.compute_stats(pipeline.InMemoryEpisodes(episodes))
  acts = np.concatenate([e["action"] for e in episodes])
  states = np.concatenate([e["state"] for e in episodes])
  np.testing.assert_allclose(st["action"]["q01"], np.quantile(acts, 0.01, axis=0), rtol=1e-6)
  np.testing.assert_allclose(st["action"]["q99"], np.quantile(acts, 0.99, axis=0), rtol=1e-6)
  np.testing.assert_allclose(st["proprio"]["mean"], states.mean(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(st["proprio"]["std"], states.std(0), rtol=1e-5)
  np.testing.assert_allclose(st["action"]["min"], acts.min(0))
  np.testing.assert_allclose(st["action"]["max"], acts.max(0))
  assert st["action"]["gripper_dims"] == [6] and st["action"]["mask"] == [True] * 6 + [False]
  assert st["proprio"]["gripper_dims"] == [6, 7] and all(st["proprio"]["mask"])
  assert st["num_transitions"] == sum(LENGTHS) and st["num_trajectories"] == 3
  json.dumps(st)


def test_stats_cached_in_dataset_dir(png_dir, monkeypatch, tmp_path):
  ds = rlds.open_dataset(png_dir)
  path = stats.stats_cache_path(ds, filter_noops=False)
  if os.path.exists(path):
    os.remove(path)
  first = stats.get_stats(ds)
  assert os.path.isfile(path) and os.path.dirname(path) == ds.path

  def boom(*a, **k):
    raise AssertionError("stats recomputed instead of read from the cache")
  monkeypatch.setattr(stats, "compute_stats", boom)
  assert stats.get_stats(rlds.open_dataset(png_dir)) == first
  # other options -> other cache file (so it is computed, and here raises)
  assert stats.stats_cache_path(ds, filter_noops=True) != path
  with pytest.raises(AssertionError, match="recomputed"):
    stats.get_stats(ds, filter_noops=True)
  # save next to a checkpoint and load back
  stats.save_stats(str(tmp_path / "ckpt" / "norm_stats.json"), first)
  assert stats.load_stats(str(tmp_path / "ckpt" / "norm_stats.json")) == first
  (tmp_path / "bad.json").write_text(json.dumps({"action": first["action"]}))
  with pytest.raises(ValueError, match="lacks 'proprio'"):
    stats.load_stats(str(tmp_path / "bad.json"))
  with pytest.raises(FileNotFoundError, match="does not exist"):
    stats.load_stats(str(tmp_path / "nope.json"))


def test_noop_filter_follows_openvla_rule():
  z = np.zeros(6)
  acts = np.array([
      [*z, -1],            # 0: first step, zero motion -> no-op (only the norm counts)
      [0.1, *z[1:], -1],   # 1: moves -> kept
      [*z, -1],            # 2: still, gripper unchanged vs kept step 1 -> no-op
      [*z, 1],             # 3: still but gripper closes -> kept
      [*z, 1],             # 4: still, gripper unchanged -> no-op
      [1e-5, *z[1:], 1],   # 5: below threshold -> no-op
      [0, 0, 0.3, 0, 0, 0, 1],  # 6: kept
  ], np.float32)
  np.testing.assert_array_equal(stats.noop_keep_mask(acts), [0, 1, 0, 1, 0, 0, 1])
  ep = {"image": np.zeros((7, 8, 8, 3), np.uint8), "wrist_image": np.zeros((7, 8, 8, 3), np.uint8),
        "state": np.arange(56, dtype=np.float32).reshape(7, 8), "action": acts, "language_instruction": "x"}
  ds = pipeline.WindowDataset([ep], horizon=3, filter_noops=True)
  assert len(ds) == 3 and ds.stats["num_transitions"] == 3
  a, m = ds.window(0, 0)  # windows run over kept steps only
  np.testing.assert_array_equal(a, acts[[1, 3, 6]])
  assert ds[1]["proprio"].shape == (8,)
  np.testing.assert_array_equal(ds._steps[0], [1, 3, 6])


def test_labels_after_a_noised_executed_step_are_masked_out_of_the_window():
  """DART pushes (`action_noised`): chunk position j at step t is a valid label only when no
  executed step in t..t+j-1 was noised; a noised step the no-op filter drops still counts."""
  rng = np.random.default_rng(0)
  t = 10
  acts = rng.uniform(0.2, 0.5, (t, 7)).astype(np.float32)
  noised = np.zeros(t, bool)
  noised[[3, 4]] = True
  ep = {"image": np.zeros((t, 8, 8, 3), np.uint8), "wrist_image": np.zeros((t, 8, 8, 3), np.uint8),
        "state": rng.normal(size=(t, 8)).astype(np.float32), "action": acts, "language_instruction": "x",
        "action_noised": noised}
  ds = pipeline.WindowDataset([ep], horizon=4)
  want = {0: [1, 1, 1, 1], 1: [1, 1, 1, 0], 2: [1, 1, 0, 0], 3: [1, 0, 0, 0], 4: [1, 0, 0, 0], 5: [1, 1, 1, 1]}
  for pos, mask in want.items():
    np.testing.assert_array_equal(ds[pos]["action_label_mask"], np.asarray(mask, bool), err_msg=f"pos {pos}")
  clean = pipeline.WindowDataset([{k: v for k, v in ep.items() if k != "action_noised"}], horizon=4)
  assert all(clean[i]["action_label_mask"].all() for i in range(len(clean)))
  # Step 4 a no-op that the filter drops, and the only noised step: kept step 3 (raw 3) still sees it.
  acts2, noised2 = acts.copy(), np.zeros(t, bool)
  acts2[4, :6], acts2[4, 6], noised2[4] = 0.0, acts2[3, 6], True   # still, gripper unchanged: a no-op
  ds2 = pipeline.WindowDataset([dict(ep, action=acts2, action_noised=noised2)], horizon=3, filter_noops=True)
  np.testing.assert_array_equal(ds2._steps[0], [0, 1, 2, 3, 5, 6, 7, 8, 9])
  np.testing.assert_array_equal(ds2[3]["action_label_mask"], [True, False, False])   # raw 3, 5, 6
  np.testing.assert_array_equal(ds2[2]["action_label_mask"], [True, True, False])    # raw 2, 3, 5
  with pytest.raises(ValueError, match=r"'action_noised' must be \[T=10\] bool"):
    pipeline.WindowDataset([dict(ep, action_noised=noised[:5])], horizon=3)


def test_each_sample_carries_the_gripper_position_of_the_next_grasp():
  """`target`: the normalized state's first 3 dims at the next kept step whose gripper command closes
  after an open one (this step included); none after the last grasp (target_valid False, zeros)."""
  t = 9
  grip = np.array([-1, -1, 1, 1, -1, -1, 1, -1, -1], np.float32)   # grasps begin at steps 2 and 6
  acts = np.zeros((t, 7), np.float32)
  acts[:, 0], acts[:, 6] = 0.1, grip
  state = np.random.default_rng(0).normal(size=(t, 8)).astype(np.float32)
  ep = {"image": np.zeros((t, 8, 8, 3), np.uint8), "wrist_image": np.zeros((t, 8, 8, 3), np.uint8),
        "state": state, "action": acts, "language_instruction": "x"}
  ds = pipeline.WindowDataset([ep], horizon=2)
  norm = ds.proprio_normalizer(state)
  want = {0: 2, 1: 2, 2: 2, 3: 6, 5: 6, 6: 6}
  for pos, at in want.items():
    np.testing.assert_allclose(ds[pos]["target"], norm[at, :3], rtol=1e-6, err_msg=f"pos {pos}")
    assert ds[pos]["target_valid"]
  for pos in (7, 8):
    assert not ds[pos]["target_valid"] and not ds[pos]["target"].any()
  # An episode that starts closed grasps at its first step (then holds: no grasp ahead); one that never
  # closes has no target.
  target, valid = pipeline.next_grasp(np.ones((3, 7), np.float32), norm[:3])
  np.testing.assert_allclose(target[0], norm[0, :3])
  np.testing.assert_array_equal(valid, [True, False, False])
  assert not pipeline.next_grasp(-np.ones((3, 7), np.float32), norm[:3])[1].any()
  batch = next(iter(pipeline.DataIterator(ds, batch_size=4, seed=0)))
  assert batch["target"].shape == (4, 3) and batch["target"].dtype == np.float32 and batch["target_valid"].dtype == bool


# ------------------------------------------------------------------ augmentation

def test_augment_on_off_and_center_crop():
  rng = np.random.default_rng(0)
  imgs = (rng.random((2, 2, 40, 40, 3)) * 255).astype(np.uint8)
  off = aug.augment(jax.random.key(0), imgs, crop_scale=1.0, brightness=0.0, contrast=(1.0, 1.0),
                    saturation=(1.0, 1.0))
  assert np.array_equal(off, imgs)
  assert np.array_equal(aug.center_crop(imgs, scale=1.0), imgs)
  on = aug.augment(jax.random.key(0), imgs)
  assert on.shape == imgs.shape and on.dtype == np.uint8
  assert np.mean(np.asarray(on) != imgs) > 0.5
  assert np.array_equal(on, aug.augment(jax.random.key(0), imgs))  # deterministic given rng
  assert not np.array_equal(on, aug.augment(jax.random.key(1), imgs))
  # each image draws its own crop/jitter
  same = np.broadcast_to(imgs[:1, :1], imgs.shape)
  out = np.asarray(aug.augment(jax.random.key(0), same))
  assert not np.array_equal(out[0, 0], out[0, 1]) and not np.array_equal(out[0, 0], out[1, 0])
  # center crop of 64% area = central 32x32 resized to 40x40 (interior: away from the crop border)
  cc = np.asarray(aug.center_crop(imgs, scale=0.64))
  ref = jax.image.resize(imgs[:, :, 4:36, 4:36].astype(np.float32) / 255, imgs.shape, "linear")
  ref = np.clip(np.round(np.asarray(ref) * 255), 0, 255)
  assert cc.dtype == np.uint8 and np.abs(cc[:, :, 2:-2, 2:-2] - ref[:, :, 2:-2, 2:-2]).max() <= 1


# ------------------------------------------------------------- iterator state

def _collect(it, n):
  return [next(it) for _ in range(n)]


def _assert_same(a, b):
  for x, y in zip(a, b):
    for k in x:
      np.testing.assert_array_equal(x[k], y[k], err_msg=k)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_iterator_state_roundtrip_resumes_exactly(episodes, num_workers):
  ds = pipeline.WindowDataset(episodes, horizon=3)
  kw = dict(batch_size=4, seed=5, process_index=0, process_count=1, num_workers=num_workers)
  ref_it = pipeline.DataIterator(ds, **kw)
  ref = _collect(ref_it, 12)  # 48 samples > 21 per epoch: crosses two epoch boundaries
  _assert_same(ref, _collect(pipeline.DataIterator(ds, **{**kw, "num_workers": 0}), 12))  # workers change nothing
  it = pipeline.DataIterator(ds, **kw)
  _collect(it, 7)
  state = json.loads(json.dumps(it.get_state()))
  assert state["epoch"] == 1 and state["position"] == 28 - 21
  resumed = pipeline.DataIterator(ds, **kw)
  resumed.set_state(state)
  _assert_same(_collect(resumed, 5), ref[7:])
  # an epoch is a permutation of all samples; epochs differ in order
  flat = np.concatenate([np.stack([b["episode_index"], b["step_index"]], 1) for b in ref])
  e0, e1 = flat[:21], flat[21:42]
  assert len({tuple(r) for r in e0}) == 21 and len({tuple(r) for r in e1}) == 21
  assert not np.array_equal(e0, e1)
  with pytest.raises(ValueError, match="seed"):
    pipeline.DataIterator(ds, **{**kw, "seed": 6}).set_state(state)
  for i in (ref_it, it, resumed):
    i.close()


def test_host_shards_are_disjoint_and_cover(episodes):
  ds = pipeline.WindowDataset(episodes, horizon=2)
  n, p_count = len(ds), 3
  its = [pipeline.DataIterator(ds, batch_size=7, seed=1, process_index=p, process_count=p_count)
         for p in range(p_count)]
  for epoch in (0, 1):
    shards = [set(it.epoch_indices(epoch).tolist()) for it in its]
    assert sum(map(len, shards)) == (n // p_count) * p_count == n
    assert set().union(*shards) == set(range(n))
    for a in range(p_count):
      for b in range(a + 1, p_count):
        assert not shards[a] & shards[b]
  batches = [next(it) for it in its]
  keys = [{(int(e), int(s)) for e, s in zip(b["episode_index"], b["step_index"])} for b in batches]
  assert all(len(k) == 7 for k in keys) and not (keys[0] & keys[1]) and not (keys[1] & keys[2])
  default = pipeline.DataIterator(ds, batch_size=2)  # from jax: one process here
  assert (default.process_index, default.process_count) == (jax.process_index(), jax.process_count()) == (0, 1)
  # uneven split: 21 samples over 4 hosts -> 5 each, disjoint, one skipped per epoch
  its = [pipeline.DataIterator(ds, batch_size=5, seed=1, process_index=p, process_count=4) for p in range(4)]
  shards = [set(it.epoch_indices(0).tolist()) for it in its]
  assert [len(s) for s in shards] == [5] * 4 and len(set().union(*shards)) == 20


def test_unshuffled_iterator_walks_in_order(episodes):
  it = pipeline.make_iterator(episodes, horizon=2, batch_size=21, shuffle=False, process_index=0, process_count=1)
  b = next(it)
  np.testing.assert_array_equal(b["episode_index"], np.repeat([0, 1, 2], LENGTHS))
  np.testing.assert_array_equal(b["step_index"], np.concatenate([np.arange(t) for t in LENGTHS]))


# ------------------------------------------------------------------- bad input

def test_missing_and_empty_dirs_fail_clearly(tmp_path):
  with pytest.raises(FileNotFoundError, match="does not exist"):
    rlds.open_dataset(tmp_path / "nope")
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="is empty"):
    rlds.open_dataset(tmp_path / "empty")
  (tmp_path / "junk" / "1.0.0").mkdir(parents=True)
  (tmp_path / "junk" / "1.0.0" / "notes.txt").write_text("x")
  with pytest.raises(FileNotFoundError, match="no TFDS dataset"):
    rlds.open_dataset(tmp_path / "junk")
  with pytest.raises(FileNotFoundError, match="does not exist"):
    pipeline.make_iterator(str(tmp_path / "nope"), horizon=2, batch_size=2)


def test_wrong_feature_spec_fails_naming_the_feature(tmp_path, episodes):
  f = tfds.features
  feats = _openvla_libero_features(SIZE)
  bad = f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "image": f.Image(shape=(SIZE, SIZE, 3), dtype=np.uint8, encoding_format="jpeg"),
              "state": f.Tensor(shape=(7,), dtype=np.float32),
          }),
          "action": f.Tensor(shape=(7,), dtype=np.float64),
          "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_),
          "language_instruction": f.Text(),
      }),
  })
  del feats
  examples = [(k, {"steps": [{"observation": {"image": _jpeg(e["image"][i]), "state": e["state"][i, :7]},
                               "action": e["action"][i].astype(np.float64), "is_first": i == 0,
                               "is_last": i == len(e["action"]) - 1, "language_instruction": "x"}
                              for i in range(len(e["action"]))]}) for k, e in enumerate(episodes)]
  d = _build_tfds(tmp_path, "bad_spec", bad, examples)
  with pytest.raises(rlds.DatasetSpecError) as ei:
    rlds.open_dataset(d)
  msg = str(ei.value)
  assert "'steps/observation/wrist_image' is missing" in msg
  assert "'steps/observation/state'" in msg and "shape=(8,)" in msg
  assert "'steps/action'" in msg and "float64" in msg
  assert "OpenVLA LIBERO RLDS" in msg


def test_bad_episodes_and_args_fail_clearly(tmp_path, episodes):
  ep = dict(episodes[0])
  ep["state"] = ep["state"][:, :7]
  with pytest.raises(ValueError, match=r"episode 1: 'state' must be \[T=7, 8\]; got shape \(7, 7\)"):
    rlds.write_episodes(str(tmp_path), [episodes[0], ep], image_size=SIZE)
  with pytest.raises(ValueError, match="image_size says 16x16"):
    rlds.write_episodes(str(tmp_path / "b"), episodes, image_size=16)
  with pytest.raises(ValueError, match="episodes is empty"):
    rlds.write_episodes(str(tmp_path / "c"), [], image_size=SIZE)
  d = rlds.write_episodes(str(tmp_path / "d"), episodes[:1], image_size=SIZE)
  with pytest.raises(FileExistsError, match="overwrite=True"):
    rlds.write_episodes(str(tmp_path / "d"), episodes[:1], image_size=SIZE)
  assert rlds.write_episodes(str(tmp_path / "d"), episodes[1:2], image_size=SIZE, overwrite=True) == d
  assert len(rlds.open_dataset(d)) == 1
  with pytest.raises(ValueError, match="horizon"):
    pipeline.WindowDataset(episodes, horizon=0)
  with pytest.raises(TypeError, match="data must be"):
    pipeline.as_source(42)


def test_tf_backend_without_tensorflow_says_how_to_install(tmp_path, episodes):
  try:
    import tensorflow  # noqa: F401
    pytest.skip("tensorflow is installed")
  except ImportError:
    pass
  d = rlds.write_episodes(str(tmp_path), episodes[:1], image_size=SIZE, file_format="tfrecord")
  with pytest.raises(ImportError, match=r"ddvla_jax\[rlds\]"):
    rlds.open_dataset(d, backend="tf")


def test_window_dataset_is_a_grain_random_access_source(episodes):
  grain = pytest.importorskip("grain")
  ds = pipeline.WindowDataset(episodes, horizon=3)
  m = grain.MapDataset.source(ds).batch(4)
  b = m[1]
  assert b["actions"].shape == (4, 3, 7) and b["images"].shape == (4, 2, SIZE, SIZE, 3)
  np.testing.assert_array_equal(b["actions"][0], ds[4]["actions"])


def test_crc32c_matches_the_standard_check_value():
  assert tfrecord.crc32c_py(b"123456789") == 0xE3069283  # CRC-32C check value
  assert tfrecord.crc32c(b"123456789") == 0xE3069283
  data = bytes(range(256)) * 3
  assert tfrecord.crc32c_py(data) == tfrecord.crc32c(data)


def test_lowdim_index_cached_on_disk(tmp_path, episodes):
  d = rlds.write_episodes(str(tmp_path), episodes, image_size=SIZE)
  first = rlds.open_dataset(d)
  first.preload_lowdim()
  cached = [f for f in os.listdir(d) if f.startswith("ddvla_lowdim_")]
  assert cached == [f"ddvla_lowdim_{first.cache_key}.npz"]
  again = rlds.open_dataset(d)

  def no_reads(i):
    raise AssertionError("records read although the low-dim cache exists")
  again._read = no_reads
  again.preload_lowdim()
  for i in range(len(episodes)):
    for k in ("state", "action", "instructions", "language_instruction", "file_path"):
      np.testing.assert_array_equal(again.lowdim(i)[k], first.lowdim(i)[k])
  with pytest.raises(AssertionError, match="records read"):
    again.step_images(0, 0)  # images still come from the records
  # The cache gets the umask's normal mode (mkstemp alone would leave it 0600).
  want = 0o666 & ~_current_umask()
  assert os.stat(os.path.join(d, cached[0])).st_mode & 0o777 == want


def _current_umask():
  mask = os.umask(0o022)
  os.umask(mask)
  return mask


def test_episode_sources_satisfy_the_protocol(tmp_path, episodes):
  from ddvla_jax.data.source import EpisodeSource
  mem = pipeline.InMemoryEpisodes(episodes)
  disk = rlds.open_dataset(rlds.write_episodes(str(tmp_path), episodes[:1], image_size=SIZE))
  for src in (mem, disk):
    assert isinstance(src, EpisodeSource)
    assert pipeline.as_source(src) is src
    low = src.lowdim(0)
    t = low["action"].shape[0]
    assert low["state"].shape == (t, 8) and len(low["instructions"]) == t
    assert src.step_images(0, t - 1)["wrist_image"].shape == (SIZE, SIZE, 3)
  class NotASource:  # has lowdim but not the rest of the protocol
    def lowdim(self, i):
      return {}
  with pytest.raises(TypeError, match="EpisodeSource"):
    pipeline.as_source(NotASource())
