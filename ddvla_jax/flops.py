"""Model FLOPs: analytic counts for Llama / ViT / VLA passes, and XLA's count of a program.

Used by the benchmarks' MFU and roofline numbers and by the tests that check
the formulas against XLA's counts (`lowered_flops`, `compiled_flops`).
"""
from __future__ import annotations

import math
from typing import Any, Optional


def _flops(program: Any) -> Optional[float]:
  """`program.cost_analysis()['flops']` of a lowered or compiled program, or None."""
  try:
    cost = program.cost_analysis()
  except Exception:  # noqa: BLE001  (not every backend implements it)
    return None
  return _cost_flops(cost)


def _cost_flops(cost: Any) -> Optional[float]:
  """The positive, finite 'flops' entry of a cost analysis (a dict, or a list of one), or None."""
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost or "flops" not in cost:
    return None
  flops = float(cost["flops"])
  return flops if flops > 0 and math.isfinite(flops) else None


def compiled_flops(compiled: Any) -> Optional[float]:
  """XLA's FLOP count of a compiled executable (per device for SPMD programs), or None.

  On GPUs it misses most of the work: for train steps of `small` and the 1B config on an H200
  (2026-12-15) it was 0.06-0.08x the model FLOPs, as if the cuBLAS / cuDNN calls that matmuls
  and attention become were not costed. `lowered_flops` cross-checks FLOP formulas on every
  backend."""
  return _flops(compiled)


def _host_flops(lowered: Any) -> Optional[float]:
  """XLA's HLO cost analysis of a lowered program's module, run by the CPU client, or None.

  Backends behind the PJRT C API (the CUDA plugin of jax 0.11 among them) refuse
  `Lowered.cost_analysis()` (NotImplementedError, which jax turns into None). The unoptimized
  module is the same HLO whatever the target, so the host's analysis counts the same dots.
  Uses jax internals (`_lowering.hlo()`, `hlo_module_cost_analysis`): any failure is a None."""
  try:
    from jax._src import xla_bridge
    from jax._src.lib import _jax
    module = lowered._lowering.hlo().as_hlo_module()  # pylint: disable=protected-access
    cost = _jax.hlo_module_cost_analysis(xla_bridge.get_backend("cpu"), module)
  except Exception:  # noqa: BLE001  (internals moved, or no CPU client)
    return None
  return _cost_flops(cost)


def lowered_flops(lowered: Any, devices: int = 1) -> Optional[float]:
  """XLA's FLOP count of a lowered program before compiler optimization, per device (the global
  count / `devices`), or None. Every dot is still an HLO op here, on any backend; remat recompute
  is counted (it is explicit in the lowered program). Where the backend does not cost lowered
  programs (GPUs through the PJRT C API), the host CPU client costs the same module."""
  flops = _flops(lowered)
  if flops is None:
    flops = _host_flops(lowered)
  return None if flops is None else flops / max(int(devices), 1)


# # Model FLOPs count only matrix multiplies, 2 FLOPs per multiply-add:
#   dense layers     2 * (params in matmuls) * tokens               (forward)
#   attention        4 * q_len * kv_len * (heads * head_dim)        (forward, per layer: QK^T and PV)
#   training         3 x forward (the backward costs two forwards: grads of inputs and of weights),
#                    i.e. 6 * N * tokens + 12 * layers * seq^2 * width per sample.
# Masked attention is counted in full (the kernels compute every score); rematerialization is
# NOT counted (model FLOPs, not hardware FLOPs), embedding gathers and elementwise ops are free.
# Configs are duck-typed: a Llama config needs hidden_size, intermediate_size, num_layers,
# num_heads, num_kv_heads, head_dim; a ViT config hidden_size, intermediate_size, num_heads,
# patch_size, num_patches, num_prefix_tokens and num_blocks (blocks actually run).

def llama_layer_matmul_params(llm) -> int:
  """Params in the matmuls of one Llama block (q, k, v, o projections and the SwiGLU MLP)."""
  d, dh = llm.hidden_size, llm.head_dim
  return d * (llm.num_heads + 2 * llm.num_kv_heads) * dh + llm.num_heads * dh * d + 3 * d * llm.intermediate_size


def llama_forward_flops(llm, batch: int, q_len: int, kv_len: Optional[int] = None) -> float:
  """One forward pass of the decoder blocks: `batch` rows of `q_len` new tokens over `kv_len` keys."""
  kv_len = q_len if kv_len is None else kv_len
  width = llm.num_heads * llm.head_dim
  per_layer = 2 * llama_layer_matmul_params(llm) * q_len + 4 * q_len * kv_len * width
  return float(batch * llm.num_layers * per_layer)


def vit_matmul_params(vit) -> int:
  """Params in the matmuls of the blocks a ViT runs, plus the patch embedding (a matmul per patch)."""
  d = vit.hidden_size
  return vit.num_blocks * (4 * d * d + 2 * d * vit.intermediate_size) + vit.patch_size ** 2 * 3 * d


def vit_forward_flops(vit, images: int) -> float:
  """One forward pass of a ViT over `images` images (prefix tokens included in the blocks)."""
  d, t = vit.hidden_size, vit.num_patches + vit.num_prefix_tokens
  blocks = vit.num_blocks * (2 * (4 * d * d + 2 * d * vit.intermediate_size) * t + 4 * t * t * d)
  patch = 2 * vit.patch_size ** 2 * 3 * d * vit.num_patches
  return float(images * (blocks + patch))


def vla_vision_flops(cfg, batch: int) -> float:
  """Forward FLOPs of a VLA's non-LLM prefix work: towers on every view, projector, proprio MLP.

  `cfg` is a `models.vla.VLAConfig` (vision towers, num_views, llm, proprio_dim).
  """
  d = cfg.llm.hidden_size
  flops = 0.0
  if cfg.vision:
    images = batch * cfg.num_views
    flops += sum(vit_forward_flops(v, images) for v in cfg.vision)
    dv = sum(v.hidden_size for v in cfg.vision)
    flops += 2.0 * (dv * 4 * dv + 4 * dv * d + d * d) * images * cfg.num_patches
  if cfg.proprio_dim:
    flops += 2.0 * (cfg.proprio_dim * d + d * d) * batch
  return flops


def vla_head_flops(cfg, tokens: int) -> float:
  """Forward FLOPs of the action head on `tokens` action slots: the K-way logits (d -> K) of the
  token heads, or the flow head's two projections (D -> d in, d -> D out; its time MLP runs once
  per sample, not per slot, and is left out)."""
  d = cfg.llm.hidden_size
  if getattr(cfg, "action_head", "tokens") == "flow":
    return 2.0 * (cfg.action_dim * d + d * cfg.action_dim) * tokens
  return 2.0 * d * cfg.num_bins * tokens
