"""ddvla_jax.profiling: a jax.profiler trace reduced to busy / idle time, kernel counts and categories."""
import jax
import jax.numpy as jnp
import pytest

from ddvla_jax import profiling


def _meta(pid, name, tid=None):
  e = {"ph": "M", "pid": pid, "name": "thread_name" if tid is not None else "process_name", "args": {"name": name}}
  if tid is not None:
    e["tid"] = tid
  return e


def _x(pid, tid, ts, dur, name, hlo=None):
  e = {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name}
  if hlo:
    e["args"] = {"hlo_op": hlo}
  return e


def _gpu_trace():
  """Two calls on a GPU: per call a 10 us gemm and a 5 us fusion on stream 1, overlapping a 4 us memcpy
  on stream 2 by 2 us; the derived 'XLA Modules' line spans each call's 30 us with its gaps."""
  ev = [_meta(1, "/host:CPU"), _meta(2, "/device:GPU:0"), _meta(2, "Stream #1(Compute)", 11),
        _meta(2, "Stream #2(MemcpyD2D)", 12), _meta(2, "XLA Modules", 13),
        _x(1, 99, 0, 100, "PjitFunction(f)", "not a device op")]
  for t0 in (0, 100):
    ev += [_x(2, 11, t0, 10, "sm90_xmma_gemm_bf16", "custom-call.3"),
           _x(2, 11, t0 + 20, 5, "loop_add_fusion", "loop_add_fusion.1"),
           _x(2, 12, t0 + 23, 4, "memcpy32_post", "copy.2"),
           _x(2, 13, t0, 30, "jit_f", None)]
  return {"traceEvents": ev}


def test_summary_of_a_gpu_trace_counts_stream_kernels_once_and_skips_module_spans():
  s = profiling.summarize(_gpu_trace(), calls=2, wall_ms_per_call=0.05)
  assert s["source"] == "device" and s["ops_per_call"] == 3  # gemm, fusion, memcpy; not the module span, not the host event
  assert s["busy_ms_per_call"] == pytest.approx(0.017)  # 10 + (20..27): the overlap counted once
  assert s["idle_ms_per_call"] == pytest.approx(0.033) and s["busy_share"] == pytest.approx(0.34)
  cats = s["by_category"]
  assert list(cats) == ["matmul", "fusion", "copy"]  # by time, largest first
  assert cats["matmul"]["share"] == pytest.approx(10 / 19, abs=1e-4) and cats["copy"]["ms_per_call"] == pytest.approx(0.004)
  assert s["top_ops"][0]["name"] == "sm90_xmma_gemm_bf16" and s["top_ops"][0]["count_per_call"] == 1


def test_category_rules():
  assert profiling.category("cudnn_fmha_fwd", "custom-call.1") == "attention"  # before its gemm
  assert profiling.category("cutlass_80_wmma", "") == "matmul"
  assert profiling.category("input_reduce_fusion", "reduce.3") == "reduction"
  assert profiling.category("loop_multiply_fusion", "") == "fusion"
  assert profiling.category("rng_bit_generator", "") == "other"
  # Kernel names from an H100 trace of the 7B decode (command buffers hide the HLO op's name).
  assert profiling.category("nvjet_sm90_tst_128x160_64x5_2x1_v_bz_NNT", "command_buffer_889") == "matmul"
  assert profiling.category("wrapped_concatenate_31", "command_buffer_889") == "copy"
  assert profiling.category("input_concatenate_fusion", "command_buffer_889") == "copy"


def test_profile_of_a_real_cpu_call():
  """A jitted matmul + reduction traced on this machine's CPU: the host thunks are its ops, and
  the busy time fits inside the measured wall time."""
  x = jnp.ones((128, 128), jnp.float32)
  f = jax.jit(lambda a: jnp.tanh(a @ a).sum())
  s = profiling.profile(f, (x,), calls=3)
  assert s["calls"] == 3 and s["ops_per_call"] >= 1 and s["source"] == "host"
  assert 0 < s["busy_ms_per_call"] <= s["wall_ms_per_call"] and 0 < s["busy_share"] <= 1
  assert abs(sum(c["share"] for c in s["by_category"].values()) - 1) < 1e-3


def test_a_trace_without_ops_is_refused():
  with pytest.raises(ValueError, match="no op events"):
    profiling.summarize({"traceEvents": [_meta(1, "/host:CPU")]}, calls=1)
  with pytest.raises(ValueError, match="calls must be"):
    profiling.summarize(_gpu_trace(), calls=0)


def test_a_failing_profiler_keeps_the_row_timed(monkeypatch):
  """measure_variants with profile_calls: a profiler that cannot run leaves `profile_error` beside
  the timing, not an `error` row (the measurement itself stands)."""
  from ddvla_jax import benchmarking
  from ddvla_jax.models import vla as vla_lib
  cfg = vla_lib.preset("tiny")
  params = benchmarking.random_vla_params(cfg, 0)

  def broken(*a, **k):
    raise RuntimeError("no CUPTI here")
  monkeypatch.setattr(profiling, "profile", broken)
  (row,) = benchmarking.measure_variants(cfg, params, ["dd_cache"], 1, 2, repeats=1, warmup=0, bandwidth=1e11,
                                         peak=1e12, end_to_end=False, profile_calls=1, log=lambda m: None)
  assert "error" not in row and row["ms_median"] > 0 and "no CUPTI here" in row["profile_error"]
  assert "profile" not in row
