"""`train_step.create_train_state`: the one builder of params, optimizer state and shardings."""
import json

import jax
import numpy as np
import pytest

from _fixtures import load_module, write_tiny_dataset
from ddvla_jax import sharding, train_step as ts
from ddvla_jax.models import vla as vla_lib


def _on_mesh(tree, mesh):
  """True where a leaf lives on the whole mesh (not on one of its devices)."""
  return [isinstance(x.sharding, jax.sharding.NamedSharding) and x.sharding.mesh == mesh
          for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def mesh():
  assert jax.device_count() == 8
  return sharding.make_mesh(data=2, fsdp=4)


TINY = vla_lib.preset("tiny", num_views=1, horizon=2)


@pytest.fixture(scope="module")
def full(mesh):
  return ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(0))


def test_optimizer_moments_follow_their_params_and_counters_are_replicated(mesh, full):
  state, sh = full
  assert all(_on_mesh(state.params, mesh)) and all(_on_mesh(state.opt_state, mesh)) and all(_on_mesh(state.step, mesh))
  # The arrays sit where the returned shardings say (what checkpoint restore targets).
  for x, s in zip(jax.tree_util.tree_leaves(state.opt_state), jax.tree_util.tree_leaves(sh.opt_state)):
    assert x.sharding == s
  # Adam's moments are split like their params: fsdp-sharded leaves exist in both trees.
  param_specs = {str(s.spec) for s in jax.tree_util.tree_leaves(sh.params)}
  opt_specs = {str(s.spec) for s in jax.tree_util.tree_leaves(sh.opt_state)}
  assert any("fsdp" in p for p in param_specs) and param_specs <= opt_specs | {"PartitionSpec()"}
  # Step counts (scalars) are replicated, never left on one device.
  scalars = [s for x, s in zip(jax.tree_util.tree_leaves(state.opt_state), jax.tree_util.tree_leaves(sh.opt_state))
             if x.ndim == 0]
  assert scalars and all(s.spec == jax.sharding.PartitionSpec() for s in scalars)


def test_frozen_towers_keep_no_moments_and_still_build(mesh, full):
  frozen = lambda p: {k: jax.tree_util.tree_map(lambda _: not k.startswith("tower_"), v) for k, v in p.items()}
  full, _ = full
  part, _ = ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(0), trainable=frozen)
  size = lambda t: sum(x.size for x in jax.tree_util.tree_leaves(t))
  tower = size({k: v for k, v in full.params.items() if k.startswith("tower_")})
  assert tower > 0 and size(part.opt_state) == size(full.opt_state) - 2 * tower
  assert all(_on_mesh(part.opt_state, mesh))


def test_init_params_replaces_the_init_and_is_placed_on_the_shardings(mesh):
  ones = lambda abstract, _: jax.tree_util.tree_map(lambda a: np.ones(a.shape, a.dtype), abstract)
  state, sh = ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(0), init_params=ones)
  leaves = jax.tree_util.tree_leaves(state.params)
  assert all(float(np.asarray(x).min()) == 1.0 for x in leaves)
  assert [x.sharding for x in leaves] == jax.tree_util.tree_leaves(sh.params)


def test_on_the_host_path_init_params_loads_onto_the_host_once(mesh):
  """With `host=True` a weights loader is handed host-CPU shardings, so its params are made on
  the host (where the optimizer init runs) and copied to the mesh once, not made on the mesh,
  copied to the host for the optimizer and copied back."""
  seen = []

  def ones(abstract, shardings):
    seen.extend(jax.tree_util.tree_leaves(shardings))
    return jax.tree_util.tree_map(lambda a, s: jax.device_put(np.ones(a.shape, a.dtype), s), abstract, shardings)

  state, sh = ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(0), init_params=ones, host=True)
  cpu = jax.devices("cpu")[0]
  assert seen and all(isinstance(s, jax.sharding.SingleDeviceSharding) and s.device_set == {cpu} for s in seen)
  leaves = jax.tree_util.tree_leaves(state.params)
  assert all(float(np.asarray(x).min()) == 1.0 for x in leaves)
  assert [x.sharding for x in leaves] == jax.tree_util.tree_leaves(sh.params) and all(_on_mesh(state.opt_state, mesh))


def test_train_and_benchmark_build_the_same_state_shardings(mesh, tmp_path, monkeypatch):
  """train.py and benchmarks/train_throughput.py both go through `create_train_state`, so the
  state they time is the state that trains (they had diverged: only the benchmark replicated
  the optimizer's step counts)."""
  from ml_collections import config_flags  # noqa: F401  (configs import ml_collections)
  from ddvla_jax import train
  built = []
  real = ts.create_train_state

  class Built(Exception):
    pass

  def spy(*args, **kwargs):
    out = real(*args, **kwargs)
    built.append(out)
    if len(built) == 1:
      raise Built  # train's state is what is compared: its step compile is not needed here
    return out

  monkeypatch.setattr(ts, "create_train_state", spy)
  cfg = load_module("configs/libero.py").get_config("tiny")
  cfg.data.source = "rlds"
  cfg.data.rlds_dir = write_tiny_dataset(tmp_path / "data")
  cfg.mesh.fsdp = 4
  cfg.train.steps = cfg.optim.total_steps = 1
  with pytest.raises(Built):
    train.train(cfg, str(tmp_path / "wd"))
  assert len(built) == 1
  state, sh = built[0]
  train_mesh = jax.tree_util.tree_leaves(sh.params)[0].mesh
  assert all(_on_mesh(state.opt_state, train_mesh))
  with open(tmp_path / "wd" / "meta" / "model_config.json") as f:
    model_config = vla_lib.VLAConfig.from_dict(json.load(f))
  from ddvla_jax.policy_spec import PolicySpec  # training writes the serving contract beside it
  spec = PolicySpec.load(str(tmp_path / "wd"))
  assert spec.model == model_config and spec.normalizer is not None and spec.decoder.kind == "diffusion"
  load_module("benchmarks/train_throughput.py").build(model_config, train_mesh)
  assert len(built) == 2
  bench_sh = built[1][1]
  same = jax.tree_util.tree_map(lambda a, b: a == b, sh.opt_state, bench_sh.opt_state)
  assert all(jax.tree_util.tree_leaves(same)) and jax.tree_util.tree_leaves(sh.params) == jax.tree_util.tree_leaves(bench_sh.params)


def test_the_run_once_init_is_the_flax_init(mesh):
  """The init is compiled without the backend's expensive passes (a fifth of the compile time on
  CPU); its values are still flax's init of the same key, up to the last bit. (A one-layer,
  tower-less VLA: the reference is the slow default compile.)"""
  import flax.linen as nn
  from ddvla_jax.models import llama as llama_lib
  cfg = vla_lib.preset("tiny", vision=(), llm=llama_lib.LlamaConfig.tiny().replace(num_layers=1))
  state, _ = ts.create_train_state(cfg, ts.OptimizerConfig(), mesh, jax.random.key(0))
  ref = jax.jit(lambda r: nn.unbox(vla_lib.init_params(cfg, r)))(jax.random.key(0))
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(state.params), jax.tree_util.tree_leaves(ref)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7, err_msg=jax.tree_util.keystr(path))


def test_run_once_compile_falls_back_where_the_options_are_unknown(monkeypatch):
  import jax.numpy as jnp
  monkeypatch.setattr(ts, "RUN_ONCE_COMPILER_OPTIONS", {"no_such_option_on_any_backend": True})
  f = ts.compile_run_once(jax.jit(lambda x: x * 2), jnp.ones(3))
  np.testing.assert_array_equal(np.asarray(f(jnp.ones(3))), [2.0, 2.0, 2.0])


def test_a_state_built_on_the_host_equals_the_one_built_on_the_devices(mesh):
  """`host=True` (the default on a GPU for states that fit host memory: its init compiles in a
  fraction of the time) makes the same params and optimizer state, on the same shardings."""
  on_dev, sh = ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(3), host=False)
  on_host, host_sh = ts.create_train_state(TINY, ts.OptimizerConfig(), mesh, jax.random.key(3), host=True)
  assert jax.tree_util.tree_structure(on_host.opt_state) == jax.tree_util.tree_structure(on_dev.opt_state)
  for part in ("params", "opt_state"):
    a_leaves, b_leaves = jax.tree_util.tree_leaves(getattr(on_host, part)), jax.tree_util.tree_leaves(getattr(on_dev, part))
    assert [x.sharding for x in a_leaves] == jax.tree_util.tree_leaves(getattr(sh, part))
    assert jax.tree_util.tree_leaves(getattr(host_sh, part)) == jax.tree_util.tree_leaves(getattr(sh, part))
    for a, b in zip(a_leaves, b_leaves):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
  assert all(_on_mesh(on_host.params, mesh)) and all(_on_mesh(on_host.opt_state, mesh))


def test_only_accelerator_states_within_the_host_budget_are_built_on_the_host(monkeypatch):
  abstract = {"w": jax.ShapeDtypeStruct((1024, 1024), np.float32)}   # 4 MiB, x3 with Adam
  assert not ts.init_on_host(abstract)                                # the CPU backend: nothing to gain
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  assert ts.init_on_host(abstract)
  monkeypatch.setattr(ts, "HOST_INIT_MAX_BYTES", 3 * 4 * 1024 * 1024 - 1)
  assert not ts.init_on_host(abstract)
