"""Benchmark scripts: --tiny CPU runs write complete reports; the library helpers they use are right.

No timing assertions: the numbers only have to be finite and positive, and the
analytic FLOP counts have to agree with XLA's own count. The helpers are
library code (`ddvla_jax.benchmarking`, `flops`, `hardware`, `weights.random`);
the scripts are loaded from their files, as `python benchmarks/x.py` runs them.
"""
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _fixtures import load_module
from ddvla_jax import benchmarking as bench
from ddvla_jax import flops, hardware, perf
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.weights import random as random_weights

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script(name):
  """benchmarks/<name>.py as a module (the scripts are not a package)."""
  return load_module(f"benchmarks/{name}.py", f"benchmark_{name}")


policy_latency = _script("policy_latency")
decode_latency = _script("decode_latency")
train_throughput = _script("train_throughput")


def _positive(x):
  return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


# ----------------------------------------------------------------------------- scripts

def test_policy_latency_tiny_report(tmp_path):
  out, md = tmp_path / "p.json", tmp_path / "p.md"
  policy_latency.main(["--tiny", "--out", str(out), "--md", str(md), "--hbm-bandwidth", "1e11",
                       "--peak-flops", "1e12", "--repeats", "2", "--compile-threads", "2",
                       "--variants", "dd_cache,ar"])  # decode_latency's test runs all four (no towers: faster)
  r = json.loads(out.read_text())
  for key in ("device_kind", "jax_version", "date", "platform", "shapes", "param_bytes", "paper", "hbm_bandwidth",
              "timed", "card_floors"):
    assert key in r, key
  assert r["device_kind"] == jax.devices()[0].device_kind
  assert r["hbm_bandwidth"] == 1e11 and r["peak_flops"] == 1e12
  assert r["shapes"]["action_len"] == 56 and r["shapes"]["prompt_len"] == 20
  assert r["paper"]["discrete_diffusion_vla_T12_ms"] == 68.8 and r["paper"]["openvla_ar_kv_cache_ms"] == 136.2
  assert {row["card"] for row in r["card_floors"]["2"]} == set(perf.CARDS)
  pb = r["param_bytes"]
  assert pb["vision_once"] > 0 and pb["llm_per_pass"] > 0
  assert pb["vision_once"] + pb["llm_per_pass"] <= pb["total"]
  rows = {row["variant"]: row for row in r["results"]}
  assert set(rows) == {"dd_cache", "ar"}
  expected_passes = {"dd_cache": 13, "ar": 57}
  for name, row in rows.items():
    assert "error" not in row, row
    assert row["llm_passes"] == expected_passes[name]
    assert row["batch"] == 2 and row["views"] == 2 and row["runs"] == 2
    for key in ("ms_median", "ms_p90", "device_ms_median", "ms_per_sample", "weight_read_floor_ms",
                "roofline_floor_ms", "floor_ms", "x_floor", "x_weight_read", "model_gflops", "paper_ms"):
      assert _positive(row[key]), (name, key, row[key])
    assert row["ms_min"] <= row["ms_median"] <= row["ms_p90"] <= row["ms_max"]
    assert row["roofline_floor_ms"] >= row["weight_read_floor_ms"] and row["floor"] == "roofline"
    assert row["x_floor"] == pytest.approx(row["ms_median"] / row["floor_ms"], rel=1e-2)
    floor = (pb["vision_once"] + row["llm_passes"] * pb["llm_per_pass"]) / 1e11 * 1e3
    assert row["weight_read_floor_ms"] == pytest.approx(floor, rel=1e-3, abs=1e-3)  # rounded to us
  table = md.read_text()
  assert "cpu" in table and table.count("\n| ") >= 3 and "prefix KV cache" in table and "x floor" in table


def _decode_latency(tmp_path, *args):
  out, md = tmp_path / "decode.json", tmp_path / "decode.md"
  report = decode_latency.main(["--tiny", "--out", str(out), "--md", str(md), "--hbm-bandwidth", "1e11",
                                "--peak-flops", "1e12", "--repeats", "2", "--compile-threads", "2"] + list(args))
  assert json.loads(out.read_text())["results"] == json.loads(json.dumps(report["results"]))
  return report, md.read_text()


def test_decode_latency_tiny_report(tmp_path):
  """benchmarks/decode_latency.py runs every variant at a tiny shape on CPU; every row has its floors."""
  report, md = _decode_latency(tmp_path, "--variants", ",".join(perf.VARIANTS), "--profile-calls", "1")
  rows = {r["variant"]: r for r in report["results"]}
  assert set(rows) == set(perf.VARIANTS) and report["prefix_len"] == 12 and report["action_len"] == 14
  assert report["layouts"]["separate"]["param_bytes"]["vision_once"] == 0  # decode only: no towers
  for r in rows.values():
    assert "error" not in r, r
    assert r["llm_passes"] == len(perf.llm_passes(r["variant"], 12, 14, 12)) and r["layout"] == "separate"
    assert all(_positive(r[k]) for k in ("ms_median", "floor_ms", "x_floor", "x_weight_read")), r
  assert "exact prefix KV cache" in md and "x floor" in md
  # --profile-calls: every row says where its device time went, and the table shows it.
  for r in rows.values():
    p = r["profile"]
    assert p["calls"] == 1 and p["ops_per_call"] > 0 and 0 < p["busy_ms_per_call"] <= p["wall_ms_per_call"], p
  assert "Where the device time goes" in md and "kernels / call" in md


def test_decode_latency_appends_weight_formats_and_logits_error(tmp_path):
  """--append adds an int8 row and the int8 logit error to an existing report (the gpu_suite quant parts)."""
  _decode_latency(tmp_path, "--variants", "dd_cache")
  report, md = _decode_latency(tmp_path, "--variants", "dd_cache", "--weights", "int8", "--logits-error", "--append")
  native, int8 = report["results"]
  assert (native["weights"], int8["weights"], int8["dequant"]) == ("native", "int8", "output")
  assert "error" not in int8 and len(int8["tokens"]) == 14
  # int8 serving halves the block bytes, so its weight-read floor is lower.
  assert int8["weight_read_floor_ms"] < 0.75 * native["weight_read_floor_ms"]
  assert set(report["logits_error"]) == {"separate/int8"} and report["logits_error"]["separate/int8"]["rel_rms"] < 0.02
  assert {(r["variant"], r["weights"]) for r in report["card_floors"]} == {("dd_cache", "native"), ("dd_cache", "int8")}
  assert "int8 (output)" in md and "rel RMS" in md
  with pytest.raises(SystemExit):  # other shapes are not appended to a report
    _decode_latency(tmp_path, "--variants", "dd_cache", "--append", "--prefix-len", "10")


@pytest.mark.parametrize("towers", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_the_timed_function_is_the_library_policy(towers):
  """What `benchmarking.measure_variants` (both latency scripts) times is `Policy.infer`'s function:
  its tokens equal those of a `Policy` built here from the library alone, and the first diffusion
  pass's confidences equal a full `VLA` forward on all-[MASK] actions. Without towers (decode_latency's
  model) in the default suite, with them (policy_latency's) in the slow one."""
  from ddvla_jax import decoding
  from ddvla_jax.policy import Policy
  from ddvla_jax.tokenizer import ActionTokenizer
  cfg = vla_lib.preset("tiny", horizon=2)  # fp32: exact comparisons
  if not towers:
    cfg = cfg.replace(vision=(), num_views=1, proprio_dim=0)
  params = bench.random_vla_params(cfg, 0)
  (row,) = bench.measure_variants(cfg, params, ["dd_cache"], 2, 12, repeats=1, warmup=0, bandwidth=1e11,
                                  peak=1e12, end_to_end=False, seed=3, log=lambda m: None)
  obs = bench.random_observation(cfg, 2, seed=3)
  tok, instruction = bench.filler_prompt(cfg.max_prompt_len)
  assert len(tok.encode(instruction)) == cfg.max_prompt_len
  p = Policy(params=params, config=cfg, action_tokenizer=ActionTokenizer.from_stats(-np.ones(7), np.ones(7)),
             text_tokenizer=tok, prompt_template="{instruction}", decode_config=decoding.DecodeConfig(steps=12))
  _, tokens, trace = p.infer(obs, jax.random.key(3), return_trace=True)
  assert tokens[0].tolist() == row["tokens"]
  inputs = p.model_inputs(jnp.asarray(obs["images"]), obs.get("proprio"), *p.encode_instructions(obs["instruction"]))
  args = [inputs[k] for k in ("images", "view_valid", "proprio", "prompt_ids", "prompt_valid")]
  logits = vla_lib.VLA(cfg).apply({"params": params}, *args, jnp.full((2, cfg.action_len), cfg.num_bins))
  np.testing.assert_allclose(trace["confidence"][0], jax.nn.softmax(logits).max(-1), rtol=1e-4)


def test_latency_scripts_have_no_model_code():
  """The latency scripts only pick shapes: no model, mask, cache or decode loop of their own."""
  for name in ("decode_latency", "policy_latency"):
    text = open(os.path.join(ROOT, "benchmarks", f"{name}.py")).read()
    assert "bench.measure_variants(" in text and "bench.random_vla_params(" in text, name
    for banned in (".apply(", "Llama(", "init_cache", "attention_mask", "decoding.", "policy.generate(",
                   "jax.jit("):
      assert banned not in text, (name, banned)


@pytest.mark.slow  # ~47 s: an fsdp=2 compile of the tiny train step (and its XLA-vs-formula FLOPs check); the formula itself is in test_perf.py
def test_train_throughput_tiny_report(tmp_path):
  out, md = tmp_path / "t.json", tmp_path / "t.md"
  train_throughput.main(["--tiny", "--configs", "small", "--fsdp", "2", "--peak-flops", "1e11", "--steps", "2",
                         "--profile-calls", "2", "--out", str(out), "--md", str(md)])
  r = json.loads(out.read_text())
  for key in ("device_kind", "jax_version", "date", "mesh", "anchors", "configs", "flops_formula"):
    assert key in r, key
  assert r["mesh"] == {"data": jax.device_count() // 2, "fsdp": 2, "tensor": 1}
  assert r["anchors"]["goal_mfu_1b"] == 0.45 and r["anchors"]["maxtext_llama2_7b_h100_mfu"] == 0.5
  (row,) = r["results"]
  assert "error" not in row, row
  assert row["global_batch"] == row["per_device_batch"] * jax.device_count()
  for key in ("step_ms", "samples_per_s", "tokens_per_s", "model_tflops_per_step", "mfu", "loss", "params"):
    assert _positive(row[key]), (key, row[key])
  assert row["mfu"] < 1.0
  assert row["samples_per_s"] == pytest.approx(row["global_batch"] / row["step_ms"] * 1e3, rel=1e-2)
  # --profile-calls: two more steps traced (the donated state threaded through them).
  p = row["profile"]
  assert p["calls"] == 2 and p["ops_per_call"] > 0 and 0 < p["busy_ms_per_call"] <= p["wall_ms_per_call"], p
  assert "Where the device time goes" in md.read_text()
  # Random params, K = 256 bins: the loss starts near log(256).
  assert abs(row["loss"] - math.log(256)) < 1.0
  # The analytic model FLOPs and XLA's count of the compiled step agree (XLA adds elementwise work).
  if row["xla_over_model"] is not None:
    assert 0.9 < row["xla_over_model"] < 1.5, row["xla_over_model"]
  assert "MFU" in md.read_text()


@pytest.mark.slow  # ~50 s: two subprocesses, each building the tiny train state
def test_init_time_times_both_builds_of_the_train_state(tmp_path):
  """benchmarks/init_time.py: one row per mode, each from its own process, written as it goes."""
  out = tmp_path / "init.json"
  rows = _script("init_time").main(["--preset", "tiny", "--modes", "host,device", "--out", str(out)])
  report = json.loads(out.read_text())
  assert [r["mode"] for r in rows] == ["host", "device"] and report["rows"] == rows
  assert report["benchmark"] == "init_time" and "device_kind" in report and "jax_version" in report
  for r in rows:
    assert _positive(r["seconds"]) and r["param_leaves"] > 100 and r["params"] > 100_000
  with pytest.raises(SystemExit, match="unknown mode"):
    _script("init_time").main(["--preset", "tiny", "--modes", "cpu"])


def test_train_throughput_rejects_unknown_config():
  with pytest.raises(SystemExit):
    train_throughput.parse_args(["--configs", "3b"])
  with pytest.raises(ValueError, match="not one of"):
    train_throughput.model_config("3b")


# ----------------------------------------------------------------------------- helpers

def test_llama_flops_match_xla_count():
  cfg = llama_lib.LlamaConfig(vocab_size=64, hidden_size=256, intermediate_size=512, num_layers=2, num_heads=4,
                              num_kv_heads=2)
  model = llama_lib.Llama(cfg)
  b, s = 2, 64
  ids = jnp.zeros((b, s), jnp.int32)
  pos = jnp.broadcast_to(jnp.arange(s), (b, s))
  mask = jnp.ones((1, s, s), bool)
  params = jax.eval_shape(lambda: model.init(jax.random.key(0), ids, positions=pos, attn_mask=mask))
  fwd = jax.jit(lambda p, x: model.apply(p, x, positions=pos, attn_mask=mask, return_logits=False)[0])
  lowered = fwd.lower(params, ids)
  xla = flops.compiled_flops(lowered.compile())
  if xla is None:
    pytest.skip("backend has no cost analysis")
  analytic = flops.llama_forward_flops(cfg, b, s)
  assert 1.0 <= xla / analytic < 1.15, (xla, analytic)
  # The count train_throughput's MFU cross-check uses (before optimization; per device).
  assert 1.0 <= flops.lowered_flops(lowered) / analytic < 1.15
  assert flops.lowered_flops(lowered, devices=4) == pytest.approx(flops.lowered_flops(lowered) / 4)


def test_lowered_flops_falls_back_to_the_host_where_the_backend_refuses():
  """The CUDA plugin refuses `Lowered.cost_analysis()` (jax returns None): on an H200 the train
  benchmark's cross-check came back null. The host's analysis of the same module must count it."""
  f = jax.jit(lambda a, b: jnp.tanh(a @ b))
  lowered = f.lower(jnp.ones((64, 32)), jnp.ones((32, 16)))
  direct = flops.lowered_flops(lowered)

  class Refusing:  # what a PJRT C-API backend's Lowered looks like to lowered_flops
    _lowering = lowered._lowering  # pylint: disable=protected-access

    def cost_analysis(self):
      return None

  assert direct is not None and direct >= 2 * 64 * 32 * 16
  assert flops.lowered_flops(Refusing()) == direct
  assert flops.lowered_flops(Refusing(), devices=2) == direct / 2

  class Opaque:  # neither path available: None, never an exception or a zero
    def cost_analysis(self):
      raise NotImplementedError

  assert flops.lowered_flops(Opaque()) is None


@pytest.mark.parametrize("head", ["tokens", "flow"])
def test_action_head_flops_match_xla_count(head):
  """The head's analytic FLOPs (K-way logits, or the flow head's in/out projections, which once
  were counted as K-way logits) against XLA's count of the head's own ops on one batch."""
  import flax.linen as nn
  cfg = vla_lib.preset("tiny", action_head=head)
  params = jax.eval_shape(lambda: nn.unbox(vla_lib.init_params(cfg, jax.random.key(0))))
  b, n = 4, cfg.action_len
  hidden = jnp.zeros((b, n, cfg.llm.hidden_size), jnp.float32)
  model = vla_lib.VLA(cfg)
  if head == "flow":
    x = jnp.zeros((b, cfg.horizon, cfg.action_dim), jnp.float32)
    fn = lambda p, h: (model.apply({"params": p}, h, method=vla_lib.VLA._head),
                       model.apply({"params": p}, x, jnp.zeros((b,)), method=vla_lib.VLA.embed_actions))
  else:
    fn = lambda p, h: model.apply({"params": p}, h, method=vla_lib.VLA._head)
  xla = flops.compiled_flops(jax.jit(fn).lower(params, hidden).compile())
  if xla is None:
    pytest.skip("backend has no cost analysis")
  analytic = flops.vla_head_flops(cfg, b * n)
  # The flow head's once-per-sample time MLP (4 d^2 per sample) is outside the per-slot count.
  extra = 4.0 * cfg.llm.hidden_size ** 2 * b if head == "flow" else 0.0
  assert 1.0 <= xla / (analytic + extra) < 1.3, (xla, analytic, extra)


@pytest.mark.parametrize("host", [True, False])
def test_random_params(host):
  abstract = {"dense": {"kernel": jax.ShapeDtypeStruct((64, 32), jnp.bfloat16),
                        "bias": jax.ShapeDtypeStruct((32,), jnp.float32)},
              "layers": [{"w": jax.ShapeDtypeStruct((64, 32), jnp.bfloat16)} for _ in range(3)],
              "norm": {"scale": jax.ShapeDtypeStruct((32,), jnp.float32)}}
  p = random_weights.random_params(abstract, seed=3, std=0.5, host=host)
  assert jax.tree.map(lambda x: (x.shape, x.dtype), p) == jax.tree.map(lambda x: (x.shape, x.dtype), abstract)
  assert np.all(np.asarray(p["norm"]["scale"]) == 1) and np.all(np.asarray(p["dense"]["bias"]) == 0)
  w = np.asarray(p["dense"]["kernel"], np.float32)
  assert 0.4 < w.std() < 0.6 and abs(w.mean()) < 0.05
  # Same-shape leaves (drawn together on the device) still get different values.
  assert not np.array_equal(np.asarray(p["layers"][0]["w"]), np.asarray(p["layers"][1]["w"]))
  again = random_weights.random_params(abstract, seed=3, std=0.5, host=host)
  assert np.array_equal(np.asarray(again["dense"]["kernel"]), np.asarray(p["dense"]["kernel"]))
  # out_shardings: one sharding for every leaf, or a tree of them; a tree of the wrong size is refused.
  sh = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  placed = random_weights.random_params(abstract, seed=3, std=0.5, host=host, out_shardings=sh)
  assert np.array_equal(np.asarray(placed["dense"]["kernel"]), np.asarray(p["dense"]["kernel"]))
  tree_sh = jax.tree.map(lambda _: sh, abstract)
  assert all(x.sharding == sh for x in jax.tree.leaves(
      random_weights.random_params(abstract, seed=3, host=host, out_shardings=tree_sh)))
  if not host:
    with pytest.raises(ValueError, match="out_shardings has 1 leaves"):
      random_weights.random_params(abstract, seed=3, host=host, out_shardings={"dense": sh})


def test_device_specs_and_overrides():
  assert hardware.device_specs("NVIDIA H100 80GB HBM3") == (3.35e12, 989e12)
  assert hardware.device_specs("NVIDIA H200") == (4.8e12, 989e12)
  assert hardware.device_specs("NVIDIA H100 80GB HBM3", hbm_bandwidth=1.0, peak_flops=2.0) == (1.0, 2.0)
  assert hardware.device_specs("cpu") == (None, None)


def test_timing_helpers():
  s = bench.summarize_ms([5.0, 1.0, 2.0, 3.0, 4.0])
  assert s["ms_median"] == 3.0 and s["ms_min"] == 1.0 and s["ms_max"] == 5.0 and s["runs"] == 5
  assert 3.0 < s["ms_p90"] <= 5.0
  step = jax.jit(lambda x: x + 1)
  per_step, carry = bench.time_windows(step, jnp.zeros(()), steps=7, windows=3, warmup=2)
  assert len(per_step) == 3 and all(_positive(t) for t in per_step)
  assert int(carry) == 9  # warm-up steps advance the carry too
  times, out = bench.time_calls(step, jnp.ones(()), repeats=4, warmup=1)
  assert len(times) == 4 and int(out) == 2
  with pytest.raises(ValueError, match="repeats"):
    bench.time_calls(step, jnp.ones(()), repeats=0)


def test_compile_all_reports_failures():
  good = jax.jit(lambda x: x * 2)
  bad = jax.jit(lambda x: x @ x)  # rank-1 @ rank-1 of mismatched length fails at trace time
  res = bench.compile_all({"good": (good, (jnp.ones(3),)), "bad": (bad, (jnp.ones((2, 3)),))}, threads=2,
                           log=lambda m: None)
  assert res["good"][0] is not None and res["good"][2] is None
  assert res["bad"][0] is None and isinstance(res["bad"][2], Exception)


# ----------------------------------------------------------------------------- full shapes (abstract)

@pytest.mark.slow
def test_full_size_policy_variants_trace_at_openvla_7b_shapes():
  """Every variant's timed function traces at the real shapes (no memory, no compile): catches shape
  bugs off-GPU."""
  import flax.linen as nn
  from ddvla_jax.models import vla as vla_lib
  for views in (1, 2):
    cfg = policy_latency.model_config(tiny=False, num_views=views, prompt_len=20)
    abstract = jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(0))
    assert 7.4e9 < random_weights.tree_size(abstract) < 7.7e9 and all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(abstract))
    assert cfg.prefix_len == 1 + 256 * views + 1 + 20 and cfg.action_len == 56
    obs = bench.random_observation(cfg, 8)
    for variant in policy_latency.VARIANTS:
      fn, args = bench.device_call(bench.latency_policy(cfg, abstract, variant, 12), obs, jax.random.key(0))
      _, _, tokens, _ = jax.eval_shape(fn, *args)
      assert tokens.shape == (8, 56) and tokens.dtype == jnp.int32, variant


@pytest.mark.slow
@pytest.mark.parametrize("weights", ["native", "int8", "fp8"])
def test_full_size_decode_only_traces_with_each_weight_format(weights):
  """decode_latency's 7B model traces for every variant with native, int8 and fp8 kernels (abstract:
  no memory), and the int8 / fp8 floors are about half the native one."""
  import flax.linen as nn
  from ddvla_jax import quantize
  cfg = decode_latency.model_config(tiny=False, prefix_len=290)
  assert cfg.prefix_len == 290 and cfg.action_len == 56 and not cfg.vision
  abstract = jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(0))
  served = jax.eval_shape(lambda p: quantize.serving_params(p, weights), abstract)
  floors = perf.chunk_floors(cfg, "dd_cache", 1, 12, perf.read_bytes(served), *perf.card_specs("NVIDIA H200"))
  assert floors["weight_read_floor_ms"] == pytest.approx(35.1 if weights == "native" else 17.6, abs=0.1)
  obs = bench.random_observation(cfg, 1)
  for variant in perf.VARIANTS:
    fn, args = bench.device_call(bench.latency_policy(cfg, served, variant, 12, weights=weights), obs,
                                 jax.random.key(0))
    _, _, tokens, _ = jax.eval_shape(fn, *args)
    assert tokens.shape == (1, 56), (weights, variant)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["small", "1b"])
def test_full_size_train_step_traces_and_flops_are_close_to_6nd(name):
  import flax.linen as nn
  from ddvla_jax import train_step as ts
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.tokenizer import ActionTokenizer
  cfg = train_throughput.model_config(name)
  abstract = jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(0))
  n = random_weights.tree_size(abstract)
  # Model FLOPs sit a little under 6 N S (embeddings, the unused LM head and the action head
  # on L tokens only are not matmuls over the whole sequence) and above 6 N_llm S.
  flops = train_throughput.model_flops_per_sample(cfg)
  assert 6 * random_weights.tree_size(abstract["llm"]) * cfg.seq_len * 0.8 < flops < 6 * n * cfg.seq_len
  tx = ts.make_optimizer(ts.OptimizerConfig())
  state = jax.eval_shape(lambda p: ts.TrainState.create(p, tx), abstract)
  batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), train_throughput.random_batch(cfg, 2))
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  step = ts.make_train_step(ts.vla_apply_fn(vla_lib.VLA(cfg)), tok, ts.ObjectiveConfig())
  new_state, metrics = jax.eval_shape(step, state, batch, jax.random.key(0))
  assert jax.tree.structure(new_state.params) == jax.tree.structure(abstract)
  assert metrics["loss"].shape == ()


@pytest.mark.slow
def test_env_throughput_tiny_report(tmp_path):
  """--tiny: one rendered MJX env compile (~1 min on CPU) and the renderer microbenchmark."""
  env_throughput = _script("env_throughput")
  out = tmp_path / "e.json"
  r = env_throughput.main(["--tiny", "--out", str(out)])
  saved = json.loads(out.read_text())
  assert saved["device"] == r["device"] and saved["anchor"]["env_steps_per_s"] == 35000
  (row,) = saved["env"]
  assert "error" not in row, row
  assert row["render"] and row["cameras"] == 2 and row["batch"] == 4 and _positive(row["steps_per_s"])
  assert all(_positive(x["ms"]) for x in saved["render"]["rows"]), saved["render"]["rows"]
  assert saved["render"]["mjx_ray_baseline"]["pixel_id_agreement"] > 0.99


def _gpu_suite(part, tmp_path, **extra_env):
  """Runs benchmarks/gpu_suite.sh PART with `python3` replaced by a logger; returns (rc, logged argv lines)."""
  import subprocess
  shim = tmp_path / "bin"
  shim.mkdir(exist_ok=True)
  log = tmp_path / "calls.txt"
  (shim / "python3").write_text(f'#!/bin/sh\necho "$*" >> {log}\n')
  (shim / "python3").chmod(0o755)
  env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"),
             JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxcache"), **extra_env)
  # cwd = tmp_path: there is no .whl/ there, so the script installs nothing.
  r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_suite.sh"), part], cwd=tmp_path, env=env,
                     capture_output=True, text=True, timeout=60)
  calls = log.read_text().splitlines() if log.exists() else []
  return r, calls


def test_gpu_suite_parts_run_their_benchmarks(tmp_path):
  r, _ = _gpu_suite("nonsense", tmp_path)
  assert r.returncode == 2 and "unknown part nonsense" in r.stdout
  parts = {"decode": ["decode_latency"], "decode_batch": ["decode_latency"] * 2,
           "decode_extra": ["decode_latency"] * 2, "quant": ["decode_latency"], "quant_operand": ["decode_latency"],
           "quant_logits": ["decode_latency"], "policy": ["policy_latency"],
           "train": ["train_throughput"]}
  parts["latency"] = parts["decode"] + parts["decode_batch"] + parts["decode_extra"] + parts["policy"]
  for part, scripts in parts.items():
    r, calls = _gpu_suite(part, tmp_path)
    assert r.returncode == 0, (part, r.stderr)
    assert [c.split()[0] for c in calls] == [f"benchmarks/{x}.py" for x in scripts], part
    # The decode parts add rows to one report; every latency step uses the compile cache.
    assert all("--append" in c and "decode_latency.json" in c for c in calls if "decode_latency" in c), part
    assert all("--compile-cache" in c for c in calls if "latency" in c), part
    (tmp_path / "calls.txt").unlink()
  # profile: the decode and train benchmarks traced, into their own reports (not decode_latency.json).
  r, calls = _gpu_suite("profile", tmp_path)
  assert r.returncode == 0, r.stderr
  assert [c.split()[0] for c in calls] == ["benchmarks/decode_latency.py", "benchmarks/train_throughput.py",
                                           "benchmarks/decode_latency.py"]
  assert all("--profile-calls" in c for c in calls) and "decode_profile.json" in calls[0] and "--batch-sizes 8" in calls[2]
  (tmp_path / "calls.txt").unlink()
  r, calls = _gpu_suite("probe", tmp_path, PROBE_STEPS="300", PROBE_ARGS="--train_tables=20")
  assert r.returncode == 0 and len(calls) == 1, r.stderr
  assert "-m ddvla_jax.evaluation.binding_probe --config=configs/mjx.py:small" in calls[0] and "--steps=300" in calls[0]
  assert calls[0].rstrip().endswith("--train_tables=20")
  (tmp_path / "calls.txt").unlink()
  r, calls = _gpu_suite("env", tmp_path)
  assert [c.split()[0] for c in calls] == ["benchmarks/env_throughput.py"] * 3
  assert "--env-render on" in calls[0] and "--env-render off" in calls[1] and "--mode render" in calls[2]


def test_gpu_suite_train_eval_runs_one_seed_after_another_in_their_own_folders(tmp_path):
  """SEEDS="1 2": two training runs with --config.seed=N, each in its own workdir, evaluated into
  its own seedN/ folder of the returned results (a shared workdir would resume seed 1 as seed 2)."""
  import shutil
  import tarfile
  (tmp_path / "benchmarks").mkdir()
  shutil.copy(os.path.join(ROOT, "benchmarks", "mjx_train_eval.sh"), tmp_path / "benchmarks")
  for s in (1, 2):  # what a finished training run leaves (the logger shim trains nothing)
    (tmp_path / f"wd_seed{s}").mkdir()
    (tmp_path / f"wd_seed{s}" / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
  r, calls = _gpu_suite("train_eval", tmp_path, SEEDS="1 2", WD=str(tmp_path / "wd"), STEPS="30", DIAGNOSE="1",
                        WEIGHTS="")
  assert r.returncode == 0, r.stdout + r.stderr
  train = [c for c in calls if c.startswith("-m ddvla_jax.train")]
  evals = [c for c in calls if c.startswith("-m ddvla_jax.eval")]
  assert len(train) == len(evals) == 2, calls
  for s, t, e in zip((1, 2), train, evals):
    assert f"--workdir={tmp_path}/wd_seed{s} " in t and f"--config.seed={s}" in t and "--config.train.steps=30" in t
    assert f"--workdir={tmp_path}/wd_seed{s} " in e and f"/seed{s}/eval_spatial" in e
  diag = [c for c in calls if c.startswith("-m ddvla_jax.diagnose")]  # DIAGNOSE=1: after each eval
  assert [f"/seed{s}/heldout_spatial.json" in d and f"wd_seed{s} " in d for s, d in zip((1, 2), diag)] == [True, True]
  with tarfile.open(tmp_path / "out" / "results.tgz") as t:
    names = set(t.getnames())
  assert {"./mjx_train_eval_seed1.log", "./mjx_train_eval_seed2.log", "./seed1/command.txt",
          "./seed2/train_metrics.jsonl"} <= names, sorted(names)


def _slow_train_shim(tmp_path):
  """benchmarks/mjx_train_eval.sh in tmp_path, and a `python3` stand-in (returns its bin dir and
  log): its train writes meta/ at its start, logs "train started WD mem=FRACTION", takes 2 s and
  logs "train ended WD"; any other call logs its argv."""
  import shutil
  (tmp_path / "benchmarks").mkdir()
  shutil.copy(os.path.join(ROOT, "benchmarks", "mjx_train_eval.sh"), tmp_path / "benchmarks")
  shim, log = tmp_path / "bin", tmp_path / "calls.txt"
  shim.mkdir()
  (shim / "python3").write_text(f"""#!/bin/bash
case "$*" in
  *ddvla_jax.train*) wd=$(printf '%s\\n' "$@" | sed -n 's/^--workdir=//p'); mkdir -p "$wd/meta"
    touch "$wd/meta/policy.json"; echo '{{"step": 1, "loss": 1.0}}' > "$wd/metrics.jsonl"
    echo "train started $wd mem=$XLA_PYTHON_CLIENT_MEM_FRACTION" >> {log}; sleep 2; echo "train ended $wd" >> {log} ;;
  *) echo "$*" >> {log} ;;
esac
""")
  (shim / "python3").chmod(0o755)
  return shim, log


def test_gpu_suite_train_eval_runs_parallel_seeds_side_by_side_on_one_gpu(tmp_path):
  """PARALLEL=1 SEEDS="0 2": both seeds train at once (one call pays the fixed costs once: the demos,
  made by the first and read by the second, the start-up, the eval compile), each in its own workdir
  and seedN/ folder, each process held to its share of GPU memory, and the eval compiled ahead only once."""
  import subprocess
  import tarfile
  shim, log = _slow_train_shim(tmp_path)
  env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"),
             JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxcache"), WD=str(tmp_path / "wd"), WEIGHTS="",
             SEEDS="0 2", PARALLEL="1")
  env.pop("XLA_PYTHON_CLIENT_MEM_FRACTION", None)
  r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_suite.sh"), "train_eval"], cwd=tmp_path,
                     env=env, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stdout + r.stderr
  calls = log.read_text().splitlines()
  starts = [i for i, c in enumerate(calls) if c.startswith("train started ")]
  ends = [i for i, c in enumerate(calls) if c.startswith("train ended ")]
  assert len(starts) == len(ends) == 2 and max(starts) < min(ends), calls  # side by side, not one after another
  assert sorted(calls[i].split()[2] for i in starts) == [f"{tmp_path}/wd_seed0", f"{tmp_path}/wd_seed2"]
  assert all(calls[i].endswith("mem=0.45") for i in starts), calls  # 0.9 of the GPU split between them
  evals = [c for c in calls if c.startswith("-m ddvla_jax.eval") and "--compile_only" not in c]
  assert sorted(e.split("--out=")[1].split()[0].rsplit("/", 2)[1] for e in evals) == ["seed0", "seed2"], evals
  assert len([c for c in calls if "--compile_only" in c]) == 1, calls  # the two evals are one program
  with tarfile.open(tmp_path / "out" / "results.tgz") as t:
    names = set(t.getnames())
  assert {"./mjx_train_eval_seed0.log", "./mjx_train_eval_seed2.log", "./seed0/command.txt",
          "./seed2/train_metrics.jsonl"} <= names, sorted(names)


def test_mjx_train_eval_evaluates_each_choice_of_params_into_its_own_folder(tmp_path):
  """WEIGHTS="ema params" (gpu_suite's default, with EMA 0.999): the EMA and the trained params of one
  run, one eval each (a paired comparison), into eval_<suite>_<w>; WEIGHTS="" one eval of the default
  choice (auto)."""
  import shutil
  (tmp_path / "benchmarks").mkdir()
  shutil.copy(os.path.join(ROOT, "benchmarks", "mjx_train_eval.sh"), tmp_path / "benchmarks")
  (tmp_path / "wd").mkdir()
  (tmp_path / "wd" / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
  r, calls = _gpu_suite("train_eval", tmp_path, WD=str(tmp_path / "wd"))  # gpu_suite's default: EMA, both
  assert r.returncode == 0, r.stdout + r.stderr
  assert any("--config.optim.ema_decay=0.999" in c for c in calls if c.startswith("-m ddvla_jax.train"))
  evals = [c for c in calls if c.startswith("-m ddvla_jax.eval")]
  assert len(evals) == 2, calls
  assert "/eval_spatial_ema " in evals[0] and "--weights=ema" in evals[0]
  assert "/eval_spatial_params " in evals[1] and "--weights=params" in evals[1]
  r, calls = _gpu_suite("train_eval", tmp_path, WD=str(tmp_path / "wd"), WEIGHTS="", EMA="0")
  assert [c for c in calls if c.startswith("-m ddvla_jax.train")][-1].split()[-1] == "--config.optim.ema_decay=0"
  evals = [c for c in calls if c.startswith("-m ddvla_jax.eval")][2:]  # the calls log is shared by both runs
  assert len(evals) == 1 and "/eval_spatial " in evals[0] and "--weights=auto" in evals[0], calls
  assert "--step=" not in evals[0]  # the latest checkpoint unless EVAL_STEPS names some
  # EVAL_STEPS: one eval per (checkpoint, params), each in its own folder; KEEP keeps the checkpoints.
  r, calls = _gpu_suite("train_eval", tmp_path, WD=str(tmp_path / "wd"), EVAL_STEPS="1000 2000", KEEP="6")
  assert r.returncode == 0, r.stdout + r.stderr
  assert "--config.train.keep=6" in [c for c in calls if c.startswith("-m ddvla_jax.train")][-1]
  evals = [c for c in calls if c.startswith("-m ddvla_jax.eval")][3:]
  assert [(e.split("--out=")[1].split()[0].rsplit("/", 1)[1], e.split("--step=")[1].split()[0]) for e in evals] == [
      ("eval_spatial_step1000_ema", "1000"), ("eval_spatial_step1000_params", "1000"),
      ("eval_spatial_step2000_ema", "2000"), ("eval_spatial_step2000_params", "2000")], evals


def test_gpu_suite_compiles_the_eval_while_the_model_trains(tmp_path):
  """PREWARM_EVAL=1 (gpu_suite's default): once train has written meta/, a second process runs
  `eval --compile_only` with the eval's own flags while training goes on, and the evals start only
  after it; with PREWARM_EVAL=0, or when train writes no meta/, no such process runs."""
  import shutil
  import subprocess
  shim, log = _slow_train_shim(tmp_path)

  def run(**extra):
    log.unlink(missing_ok=True)
    env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"),
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxcache"), WD=str(tmp_path / "wd"), WEIGHTS="ema params",
               EVAL_ARGS="--tasks=0", **extra)
    r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_suite.sh"), "train_eval"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    return log.read_text().splitlines()

  calls = run()
  prewarm = [i for i, c in enumerate(calls) if "--compile_only" in c]
  evals = [i for i, c in enumerate(calls) if c.startswith("-m ddvla_jax.eval") and "--compile_only" not in c]
  assert len(prewarm) == 1 and len(evals) == 2, calls
  # during training (before it ended), with the eval's workdir, suite and flags; the evals after it
  ended = next(i for i, c in enumerate(calls) if c.startswith("train ended"))
  assert prewarm[0] < ended < evals[0], calls
  c = calls[prewarm[0]]
  assert f"--workdir={tmp_path}/wd " in c and "--suite=spatial" in c and c.endswith("--tasks=0"), c
  assert not any("--compile_only" in c for c in run(PREWARM_EVAL="0"))
  shutil.rmtree(tmp_path / "wd")
  (shim / "python3").write_text(f'#!/bin/sh\necho "$*" >> {log}\n')  # a train that writes no meta/
  assert not any("--compile_only" in c for c in run())


def test_gpu_suite_bundles_its_files_and_carries_the_compile_cache(tmp_path):
  """The device returns at most 8 files of $OUT: the parts' files come back packed in one
  results.tgz, and the compile cache in jaxcache-<card>.tgz, which a later job on the same card
  seeds from a carried jaxcache_carry/ copy (so a fresh machine skips the compiles); another
  card's cache is left alone, and a cache over 15 MiB comes back in 15 MiB pieces."""
  import subprocess
  import tarfile
  seed = tmp_path / "seed"
  seed.mkdir()
  (seed / "entry-abc").write_text("compiled")
  carry = tmp_path / "jaxcache_carry"
  carry.mkdir()
  # No nvidia-smi here: the card is "nogpu". Another card's cache is not loaded.
  subprocess.run(["tar", "czf", str(carry / "jaxcache-nvidia_h200.tgz"), "-C", str(seed), "."], check=True)
  r, _ = _gpu_suite("train", tmp_path)
  assert r.returncode == 0, r.stderr
  assert "not seeded" in r.stdout and "this card is nogpu" in r.stdout
  (carry / "jaxcache-nvidia_h200.tgz").rename(carry / "jaxcache-nogpu.tgz")
  (tmp_path / "calls.txt").unlink()
  r, calls = _gpu_suite("train", tmp_path)
  assert r.returncode == 0, r.stderr
  assert "compile cache seeded for nogpu: 1 entries" in r.stdout
  out = tmp_path / "out"
  assert sorted(p.name for p in out.iterdir()) == ["cache_size.txt", "jaxcache-nogpu.tgz", "results.tgz"]
  with tarfile.open(out / "results.tgz") as t:
    assert "./train.log" in t.getnames()
  with tarfile.open(out / "jaxcache-nogpu.tgz") as t:
    assert "./entry-abc" in t.getnames()
  # Two steps and a cache that did not change between them: the cache is packed once.
  (tmp_path / "calls.txt").unlink()
  r, calls = _gpu_suite("decode_batch", tmp_path)
  assert r.returncode == 0 and len(calls) == 2, r.stderr
  assert r.stdout.count("MiB packed") == 1, r.stdout
  # A 20 MiB cache (incompressible) comes back as two pieces, and pieces seed the next job.
  (seed / "big").write_bytes(os.urandom(20 << 20))
  for old in carry.iterdir():
    old.unlink()
  subprocess.run(["tar", "czf", str(carry / "jaxcache-nogpu.tgz"), "-C", str(seed), "."], check=True)
  r, _ = _gpu_suite("train", tmp_path)
  assert r.returncode == 0, r.stderr
  pieces = sorted(p.name for p in out.iterdir() if p.name.startswith("jaxcache"))
  assert pieces == ["jaxcache-nogpu.tgz.part00", "jaxcache-nogpu.tgz.part01"], pieces
  assert all((out / p).stat().st_size <= 15 << 20 for p in pieces)
  for old in carry.iterdir():
    old.unlink()
  for p in pieces:
    (carry / p).write_bytes((out / p).read_bytes())
  jc = tmp_path / "jaxcache"
  for f in jc.iterdir():
    f.unlink()
  r, _ = _gpu_suite("train", tmp_path)
  assert r.returncode == 0 and "compile cache seeded for nogpu: 2 entries" in r.stdout, r.stdout
  assert (jc / "big").stat().st_size == 20 << 20


def test_gpu_suite_returns_results_without_the_videos_that_would_push_them_over_the_file_limit(tmp_path):
  """An eval with --video on a GPU without ffmpeg writes GIFs (~2.4 MB a task): on 2026-12-23 they
  made results.tgz bigger than the 16 MiB a returned file may be, and the whole run's results were
  left behind. The results come back without the videos, and the videos in pieces of their own."""
  import subprocess
  import tarfile
  shim = tmp_path / "bin"
  shim.mkdir()
  # A stand-in benchmark that writes its JSON and 20 MiB of (incompressible) videos beside it.
  (shim / "python3").write_text(
      '#!/bin/sh\nwhile [ $# -gt 0 ]; do [ "$1" = "--out" ] && d=$(dirname "$2"); shift; done\n'
      'mkdir -p "$d/eval_x" && echo "{}" > "$d/eval_x/results.json" && '
      'head -c 10485760 /dev/urandom > "$d/eval_x/task00.gif" && head -c 10485760 /dev/urandom > "$d/eval_x/task01.mp4"\n')
  (shim / "python3").chmod(0o755)
  env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"),
             JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxcache"))
  r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_suite.sh"), "train"], cwd=tmp_path, env=env,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  out = tmp_path / "out"
  assert (out / "results.tgz").stat().st_size < 1 << 20
  with tarfile.open(out / "results.tgz") as t:
    names = t.getnames()
  assert "./eval_x/results.json" in names and not any(n.endswith((".gif", ".mp4")) for n in names), names
  pieces = sorted(p.name for p in out.iterdir() if p.name.startswith("videos"))
  assert pieces == ["videos.tgz.part00", "videos.tgz.part01"], pieces
  assert all((out / p).stat().st_size <= 15 << 20 for p in pieces)
  joined = tmp_path / "videos.tgz"
  joined.write_bytes(b"".join((out / p).read_bytes() for p in pieces))
  with tarfile.open(joined) as t:
    assert sorted(t.getnames()) == ["./eval_x/task00.gif", "./eval_x/task01.mp4"]


def test_scripts_use_the_installed_library_not_sys_path():
  """Scripts run as `python benchmarks/x.py` import ddvla_jax as installed; none edits sys.path or
  keeps its own device table or report writer."""
  for name in sorted(os.listdir(os.path.join(ROOT, "benchmarks"))):
    if not name.endswith(".py"):
      continue
    text = open(os.path.join(ROOT, "benchmarks", name)).read()
    assert "sys.path" not in text and "from benchmarks" not in text, name
    assert "DEVICE_SPECS" not in text and "json.dump(" not in text, name  # hardware.py / bench.write_report


@pytest.mark.slow  # ~55 s: a server subprocess and its compiles; tests/test_serve.py covers the server in the default suite
def test_serve_load_tiny_report(tmp_path, monkeypatch):
  """One level (1 client x 3 requests) against a real server subprocess on random `tiny`
  params: a complete report, no errors, every request in a batch; the server and this
  process never preallocate the GPU they share (the user's own setting is kept)."""
  serve_load = _script("serve_load")
  monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
  assert serve_load.server_env()["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
  monkeypatch.setenv("XLA_PYTHON_CLIENT_PREALLOCATE", "true")
  assert serve_load.server_env()["XLA_PYTHON_CLIENT_PREALLOCATE"] == "true"
  monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE")
  out = tmp_path / "serve.json"
  assert serve_load.main(["--out", str(out), "--clients", "1", "--requests", "3", "--buckets", "1",
                          "--infer_repeats", "2", "--max_s", "300"]) == 0
  report = json.loads(out.read_text())
  (level,) = report["levels"]
  assert level["n"] == 3 and level["errors"] == 0 and level["batch_size_histogram"] == {"1": 3}
  assert _positive(level["p50_ms"]) and _positive(report["in_process_policy_infer_b1"]["p50_ms"])
  assert _positive(report["server_compile_s"]) and "cut_short" not in report


def _train_eval_with_train_exit(tmp_path, train_rc, **extra):
  """Runs mjx_train_eval.sh with a `python3` whose train writes metrics into its workdir and exits
  with train_rc; returns (completed process, logged argv lines of the other python3 calls)."""
  import subprocess
  shim, log = tmp_path / "bin", tmp_path / "calls.txt"
  shim.mkdir(exist_ok=True)
  log.unlink(missing_ok=True)
  (shim / "python3").write_text(f"""#!/bin/bash
case "$*" in
  *ddvla_jax.train*) wd=$(printf '%s\\n' "$@" | sed -n 's/^--workdir=//p'); mkdir -p "$wd"
    echo '{{"step": 1, "loss": 1.0}}' > "$wd/metrics.jsonl"; echo "$*" >> {log}; exit {train_rc} ;;
  *) echo "$*" >> {log} ;;
esac
""")
  (shim / "python3").chmod(0o755)
  env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"), **extra)
  r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "mjx_train_eval.sh")], cwd=tmp_path, env=env,
                     capture_output=True, text=True, timeout=60)
  return r, (log.read_text().splitlines() if log.exists() else [])


def test_mjx_train_eval_evaluates_a_cut_training_but_not_a_refused_one(tmp_path):
  """A training cut by TRAIN_TIMEOUT (124) leaves checkpoints of this run: they are evaluated. A train
  that fails (2: the workdir belongs to another run, bad flags) leaves none of this run, and an eval
  there would report another run's checkpoint as this one's (it happened on a held GPU machine)."""
  wd = str(tmp_path / "wd")
  r, calls = _train_eval_with_train_exit(tmp_path, 124, WD=wd)
  assert r.returncode == 0, r.stdout + r.stderr
  assert any(c.startswith("-m ddvla_jax.eval") for c in calls), calls
  r, calls = _train_eval_with_train_exit(tmp_path, 2, WD=wd)
  assert r.returncode == 2, r.stdout + r.stderr
  assert "train failed (exit 2); not evaluating" in r.stdout + r.stderr
  assert not any(c.startswith("-m ddvla_jax.eval") for c in calls), calls


def test_mjx_train_eval_default_workdir_names_the_demo_count(tmp_path):
  """EPISODES=150 on a machine that holds the 50-demo run's workdir: its own default workdir, not a
  resume of (or a refusal by) the other run's; an explicit WD is the user's name."""
  wds = []
  for extra in ({"EPISODES": "150", "SEED": "1"}, {"SEED": "1"}, {"EPISODES": "150", "WD": str(tmp_path / "mine")}):
    r, calls = _train_eval_with_train_exit(tmp_path, 0, CONFIG="tiny", SUITE=f"s{os.getpid()}", **extra)
    assert r.returncode == 0, r.stdout + r.stderr
    wds.append([c for c in calls if c.startswith("-m ddvla_jax.train")][0].split("--workdir=")[1].split()[0])
  suite = f"s{os.getpid()}"
  assert wds == [f"/tmp/wd_tiny_{suite}_ep150_seed1", f"/tmp/wd_tiny_{suite}_seed1", str(tmp_path / "mine")], wds
  import shutil
  for w in wds[:2]:
    shutil.rmtree(w, ignore_errors=True)


@pytest.mark.parametrize("suite", ["spatial", "all"])
def test_mjx_train_eval_says_what_a_cut_eval_had_finished(tmp_path, suite):
  """An eval killed by EVAL_TIMEOUT leaves results.partial.json (evaluation/mjx.py): the script says
  what it held and goes on (a second eval, the timing file) instead of stopping at the cut. With
  SUITE=all the file is in the folder of the suite that was rolling out."""
  sub = "/long_step3000" if suite == "all" else ""
  import subprocess
  import sys
  shim = tmp_path / "bin"
  shim.mkdir()
  (shim / "python3").write_text(f"""#!/bin/bash
case "$1 $2" in
  "-m ddvla_jax.train") wd=$(printf '%s\\n' "$@" | sed -n 's/^--workdir=//p'); mkdir -p "$wd"
    echo '{{"step": 1, "loss": 1.0}}' > "$wd/metrics.jsonl" ;;
  "-m ddvla_jax.eval") out=$(printf '%s\\n' "$@" | sed -n 's/^--out=//p'); mkdir -p "$out{sub}"
    echo '{{"partial": true, "control_step": 400, "max_steps": 520, "episodes": 500, "episodes_done": 73,
           "successes": 72, "success_rate_bounds": [0.144, 0.998]}}' > "$out{sub}/results.partial.json"; exit 124 ;;
  "-c "*) exec {sys.executable} "$@" ;;
esac
""")
  (shim / "python3").chmod(0o755)
  env = dict(os.environ, PATH=f"{shim}:{os.environ['PATH']}", OUT=str(tmp_path / "out"), WD=str(tmp_path / "wd"),
             WEIGHTS="ema params", SUITE=suite)
  r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "mjx_train_eval.sh")], cwd=tmp_path, env=env,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stdout + r.stderr
  lines = [l for l in r.stdout.splitlines() if l.startswith("partial: ")]
  assert len(lines) == 2, r.stdout  # both evals, each its own file
  assert lines[0].startswith("partial: control step 400/520, 73/500 done, 72 succeeded; success between 14.4% "
                             "and 99.8%") and f"eval_{suite}_ema{sub}/results.partial.json" in lines[0], lines


def test_slim_wheel_drops_members_and_their_record_lines(tmp_path):
  """benchmarks/slim_wheel.py: the MuJoCo wheel without what an MJX job never imports, installable as a
  whole wheel (its RECORD lists exactly what is left)."""
  import subprocess
  import sys
  import zipfile
  src, dst = tmp_path / "pkg-1.0-py3-none-any.whl", tmp_path / "out" / "pkg-1.0-py3-none-any.whl"
  dst.parent.mkdir()
  names = ["pkg/__init__.py", "pkg/core.py", "pkg/core_test.py", "pkg/experimental/viewer.py", "pkg/data/x.bin"]
  with zipfile.ZipFile(src, "w") as z:
    for n in names:
      z.writestr(n, "x = 1\n")
    z.writestr("pkg-1.0.dist-info/METADATA", "Metadata-Version: 2.1\nName: pkg\nVersion: 1.0\n")
    z.writestr("pkg-1.0.dist-info/WHEEL", "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n")
    z.writestr("pkg-1.0.dist-info/RECORD", "".join(f"{n},,\n" for n in names) + "pkg-1.0.dist-info/METADATA,,\n"
               "pkg-1.0.dist-info/WHEEL,,\npkg-1.0.dist-info/RECORD,,\n")
  r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "slim_wheel.py"), str(src), str(dst),
                      "pkg/experimental/", "pkg/data/"], capture_output=True, text=True, check=True)
  assert "3 members dropped, 5 kept" in r.stdout, r.stdout
  with zipfile.ZipFile(dst) as z:
    assert sorted(z.namelist()) == ["pkg-1.0.dist-info/METADATA", "pkg-1.0.dist-info/RECORD", "pkg-1.0.dist-info/WHEEL",
                                    "pkg/__init__.py", "pkg/core.py"]
    record = [l.split(",")[0] for l in z.read("pkg-1.0.dist-info/RECORD").decode().splitlines()]
  assert record == ["pkg/__init__.py", "pkg/core.py", "pkg-1.0.dist-info/METADATA", "pkg-1.0.dist-info/WHEEL",
                    "pkg-1.0.dist-info/RECORD"]
  # pip installs it as a whole wheel
  subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--target",
                  str(tmp_path / "site"), str(dst)], check=True, capture_output=True)
  assert (tmp_path / "site" / "pkg" / "core.py").exists() and not (tmp_path / "site" / "pkg" / "experimental").exists()


def test_load_by_phase_splits_the_sampled_load_at_the_phase_bounds(tmp_path):
  """mjx_train_eval.sh's loadavg.txt, summarised per phase for timing.json: samples on a bound count
  in both phases, a cut last line and a phase without samples are left out, no file gives {}."""
  p = tmp_path / "loadavg.txt"
  p.write_text("100 1.9\n160 2.1\n220 4.0\n280 2.0\n340 0.5\n34")
  got = bench.load_by_phase(str(p), {"train": (100, 220), "eval": (220, 340), "later": (400, 500)})
  assert got == {"train": {"median": 2.1, "max": 4.0, "samples": 3},
                 "eval": {"median": 2.0, "max": 4.0, "samples": 3}}
  assert bench.load_by_phase(str(tmp_path / "none.txt"), {"train": (0, 1)}) == {}


def test_mjx_train_eval_samples_the_load_and_keeps_the_demos_fingerprint(tmp_path):
  """The script's load sampler writes "EPOCH LOAD" lines into OUT/loadavg.txt and dies with the script
  (a sampler left behind would hold the caller's pipes open and outlive the run); the workdir's
  dataset.json is copied beside the training metrics."""
  import time
  (tmp_path / "wd" / "meta").mkdir(parents=True)
  (tmp_path / "wd" / "meta" / "dataset.json").write_text('{"fingerprint": "2f31f595cadc2073"}')
  t = time.time()
  r, _ = _train_eval_with_train_exit(tmp_path, 0, WD=str(tmp_path / "wd"))
  assert r.returncode == 0, r.stdout + r.stderr
  # The demos' fingerprint travels with the results (a rerun that logs other losses: other data?).
  assert json.loads((tmp_path / "out" / "dataset.json").read_text())["fingerprint"] == "2f31f595cadc2073"
  assert time.time() - t < 30  # subprocess.run returned: no sampler held the pipes for its 60 s sleep
  first = (tmp_path / "out" / "loadavg.txt").read_text().splitlines()[0].split()
  assert len(first) == 2 and abs(int(first[0]) - t) < 30 and float(first[1]) >= 0


def test_eval_throughput_reads_only_gpu_500_episode_diffusion_evals(tmp_path):
  et = _script("eval_throughput")
  from ddvla_jax.envs.tasks import MAX_STEPS, SUITES

  def write(name, suite, device, wall, **over):
    d = tmp_path / "mjx_x_small_y" / name
    d.mkdir(parents=True)
    r = {"benchmark": "mjx", "suite": suite, "perturbation": None, "episodes": 500, "device": device,
         "decoder": {"decoder": "diffusion", "steps": 12}, "wall_time_s": wall, "compile_time_s": 20.0,
         "compile_cache_hit": True, **over}
    (d / "results.json").write_text(json.dumps(r))
  for i, s in enumerate(SUITES):
    write(f"a_{s}", s, "gpu:H", 10.0 * (i + 1))
  write("b_spatial", "spatial", "gpu:H", 30.0)                       # spatial median of 10 and 30: 20
  write("cpu", "spatial", "cpu:cpu", 999.0)                          # skipped: not a GPU
  write("ood", "goal", "gpu:H", 999.0, perturbation="lang")          # skipped: OOD
  write("t1", "goal", "gpu:H", 999.0, decoder={"decoder": "diffusion", "steps": 1})  # skipped: another decoder
  out = tmp_path / "et.json"
  assert et.main(["--glob", str(tmp_path / "mjx_*"), "--out", str(out)]) == 0
  rep = json.loads(out.read_text())
  assert len(rep["rows"]) == 5
  spatial = next(t for t in rep["table"] if t["suite"] == "spatial")
  assert spatial["runs"] == 2 and spatial["wall_s_median"] == 20.0
  assert spatial["env_steps_per_s"] == pytest.approx(500 * MAX_STEPS["spatial"] / 20.0)
  (total,) = rep["all_four"]
  assert total["wall_s"] == pytest.approx(20 + 20 + 30 + 40) and total["episodes"] == 2000
  with pytest.raises(SystemExit, match="no GPU"):
    et.main(["--glob", str(tmp_path / "nothing_*"), "--out", str(out)])
