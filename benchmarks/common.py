"""Old home of the benchmark helpers, kept only as re-exports while benchmarks/train_throughput.py
still imports it; the helpers live in the library now:

  ddvla_jax.benchmarking     CLI flags, timing, compiling, errors, reports (write_report, markdown_table)
  ddvla_jax.flops            analytic model FLOPs and XLA's count (compiled_flops)
  ddvla_jax.hardware         the device table (device_specs) and device_info()
  ddvla_jax.weights.random   random_params, tree_bytes, tree_size

New code imports those modules; delete this file once nothing imports it.
"""
from ddvla_jax.benchmarking import (  # noqa: F401
    add_common_args, apply_common_args, compile_all, compiled_memory, error_text, is_oom, log, markdown_table,
    parse_list, percentile, sci, smoke_compiler_options, summarize_ms, time_calls, time_windows, write_report)
from ddvla_jax.flops import (  # noqa: F401
    compiled_flops, llama_forward_flops, llama_layer_matmul_params, vit_forward_flops, vit_matmul_params,
    vla_head_flops, vla_vision_flops)
from ddvla_jax.hardware import DEVICE_SPECS, device_info, device_specs, jaxlib_version  # noqa: F401
from ddvla_jax.weights.random import random_params, tree_bytes, tree_size  # noqa: F401
