"""Performance floors: the least time a decode can take on a card, and how far a measurement is from it.

One action chunk is a sequence of LLM passes (`llm_passes`), plus the vision
towers once when the policy has them. For each pass the card must at least
read the weights that pass uses from HBM and execute its matmul FLOPs:

  weight-read floor  = (bytes read once + passes x bytes read per pass) / HBM bandwidth
  compute floor      = model FLOPs of the chunk / peak dense bf16 FLOP/s
  roofline floor     = sum over the stages (towers once, then each pass) of
                       max(bytes of the stage / bandwidth, FLOPs of the stage / peak)

The roofline floor is >= both others; it is what a row is measured against
(`floor_ms`, ratio `x_floor` = measured / floor). At B = 1 it is within a few
percent of the weight-read floor (every pass is memory bound); at B >= 8 the
prefix pass and the bidirectional action passes turn compute bound.

Bytes are those of the param tree as served (`read_bytes`): int8 / fp8
weights (`ddvla_jax.quantize`) count 1 byte plus their scales. Not read per
pass: the token embedding table (only B x S rows are gathered) and the LM
head (the K-way action head replaces it). KV-cache reads are not counted (at
B = 1 they are < 2% of the weights; at B = 32 with a 534-token prefix they
are comparable, so large-B floors are optimistic). FLOPs are
`ddvla_jax.flops` model FLOPs (matmuls only, masked attention in full).

Per-card numbers come from `hardware.DEVICE_SPECS` (H100 SXM 3.35 TB/s, H200
4.8 TB/s, both 989 TFLOP/s dense bf16), through `card_specs`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ddvla_jax import decoding, flops, hardware
from ddvla_jax.weights.random import tree_bytes

# The decode variants every latency benchmark measures, by how `policy.generate` runs them.
VARIANTS = ("dd_cache", "dd_full", "parallel", "ar")
DESCRIPTIONS = {
    "dd_cache": "discrete diffusion T={T}, exact prefix KV cache",
    "dd_full": "discrete diffusion T={T}, full recompute (full_bidirectional)",
    "parallel": "parallel decoding T=1, prefix KV cache",
    "ar": "autoregressive, KV cache",
}
# Cards a report gives floors for even when it ran elsewhere (a CPU smoke run states the targets).
CARDS = ("NVIDIA H100 80GB HBM3", "NVIDIA H200")


@dataclasses.dataclass(frozen=True)
class Pass:
  """One LLM pass per batch row: `queries` new tokens over `keys` key slots, `head` action-head tokens."""
  queries: int
  keys: int
  head: int


def variant_decoding(variant: str, steps: int) -> Dict[str, Any]:
  """`Policy` / `generate` settings of a variant: {decoder, attention, steps} (attention None = the model's)."""
  if variant not in VARIANTS:
    raise ValueError(f"variant={variant!r} is not one of {VARIANTS}")
  return dict(decoder="ar" if variant == "ar" else "diffusion",
              attention="full_bidirectional" if variant == "dd_full" else None,
              steps=1 if variant == "parallel" else steps)


def llm_passes(variant: str, prefix_len: int, action_len: int, steps: int) -> List[Pass]:
  """The LLM passes of one chunk, with key lengths as `VLA.prefix` / `VLA.actions` compute them.

  The prefix pass attends over the whole P + L cache buffer; a read-only
  diffusion pass (`actions(write_cache=False)`) over that buffer plus its own
  L tokens; an AR pass over the buffer; a full recompute over P + L.
  """
  p, l = prefix_len, action_len
  t = variant_decoding(variant, steps)["steps"]
  if variant == "dd_full":
    return [Pass(p + l, p + l, l)] * t
  prefix = [Pass(p, p + l, 0)]
  if variant == "ar":
    return prefix + [Pass(1, p + l, 1)] * l
  return prefix + [Pass(l, p + 2 * l, l)] * t


def read_bytes(params: Any) -> Dict[str, int]:
  """Bytes of a VLA param tree (plain, served: possibly quantized) split by what reads them.

  vision_once: towers, projector, proprio MLP and FiLM (run once per chunk);
  llm_per_pass: Llama blocks, final norm and the action head (every pass);
  embedding_table, unused_lm_head: not read per pass; total: everything.
  """
  llm = dict(params["llm"])
  table = tree_bytes(llm.pop("embed_tokens", {}))
  lm_head = tree_bytes(llm.pop("lm_head", {}))
  vision = sum(tree_bytes(v) for k, v in params.items()
               if k.startswith("tower_") or k in ("projector", "proprio_in", "proprio_out", "film_proj"))
  per_pass = tree_bytes(llm) + tree_bytes(params.get("action_head", {}))
  return dict(total=tree_bytes(params), vision_once=int(vision), llm_per_pass=int(per_pass),
              embedding_table=int(table), unused_lm_head=int(lm_head))


def card_specs(kind: Optional[str] = None, hbm_bandwidth: Optional[float] = None,
               peak_flops: Optional[float] = None) -> Tuple[Optional[float], Optional[float]]:
  """(HBM bytes/s, peak dense bf16 FLOP/s) of a card (`hardware.device_specs`; explicit values win)."""
  return hardware.device_specs(kind, hbm_bandwidth, peak_flops)


def weight_read_ms(bytes_per_pass: float, passes: int, bandwidth: float, bytes_once: float = 0.0) -> float:
  """(bytes_once + passes x bytes_per_pass) / bandwidth, in ms."""
  if bandwidth <= 0 or passes < 0:
    raise ValueError(f"bandwidth must be > 0 and passes >= 0; got {bandwidth}, {passes}")
  return (bytes_once + passes * bytes_per_pass) / bandwidth * 1e3


def compute_ms(model_flops: float, peak: float) -> float:
  """model_flops / peak FLOP/s, in ms."""
  if peak <= 0:
    raise ValueError(f"peak must be > 0; got {peak}")
  return model_flops / peak * 1e3


def roofline_ms(stages: Sequence[Tuple[float, float]], bandwidth: float, peak: float) -> float:
  """Sum over stages of max(bytes / bandwidth, flops / peak), in ms; stages: [(bytes, flops)]."""
  return sum(max(weight_read_ms(b, 1, bandwidth), compute_ms(f, peak)) for b, f in stages)


def chunk_floors(cfg, variant: str, batch: int, steps: int, part_bytes: Dict[str, int],
                 bandwidth: Optional[float], peak: Optional[float]) -> Dict[str, Any]:
  """Floors (ms) and model FLOPs of one chunk of `batch` rows; a floor needing an unknown spec is None.

  `cfg`: a `VLAConfig` (towers counted once when it has them); `part_bytes`: `read_bytes(params)`.
  """
  passes = llm_passes(variant, cfg.prefix_len, cfg.action_len, steps)
  vis_flops = flops.vla_vision_flops(cfg, batch)
  pass_flops = [flops.llama_forward_flops(cfg.llm, batch, p.queries, p.keys) + flops.vla_head_flops(cfg, batch * p.head)
                for p in passes]
  total = vis_flops + sum(pass_flops)
  out = dict(llm_passes=len(passes), model_gflops=round(total / 1e9, 3), weight_read_floor_ms=None,
             compute_floor_ms=None, roofline_floor_ms=None, floor="roofline", floor_ms=None)
  if bandwidth:
    out["weight_read_floor_ms"] = round(weight_read_ms(part_bytes["llm_per_pass"], len(passes), bandwidth,
                                                       part_bytes["vision_once"]), 3)
  if peak:
    out["compute_floor_ms"] = round(compute_ms(total, peak), 3)
  if bandwidth and peak:
    stages = [(part_bytes["vision_once"], vis_flops)] + [(part_bytes["llm_per_pass"], f) for f in pass_flops]
    out["roofline_floor_ms"] = out["floor_ms"] = round(roofline_ms(stages, bandwidth, peak), 3)
  return out


def ratios(ms: float, floors: Dict[str, Any]) -> Dict[str, Optional[float]]:
  """x_floor = ms / floor_ms and x_weight_read = ms / weight_read_floor_ms (None where a floor is unknown)."""
  r = lambda f: None if not f else round(ms / f, 3)
  return dict(x_floor=r(floors.get("floor_ms")), x_weight_read=r(floors.get("weight_read_floor_ms")))


def card_floor_table(cfg, variants: Sequence[str], batches: Sequence[int], steps: int,
                     part_bytes: Dict[str, int], cards: Sequence[str] = CARDS) -> List[Dict[str, Any]]:
  """Floors of every (card, variant, batch) for the report header: the targets a run on those cards meets."""
  rows = []
  for card in cards:
    bw, peak = card_specs(card)
    for v in variants:
      for b in batches:
        rows.append(dict(card=card, variant=v, batch=b, **chunk_floors(cfg, v, b, steps, part_bytes, bw, peak)))
  return rows


def decode_config(variant: str, steps: int, base: Optional[decoding.DecodeConfig] = None) -> decoding.DecodeConfig:
  """The `DecodeConfig` of a variant (`base` with its steps replaced)."""
  base = base or decoding.DecodeConfig()
  return dataclasses.replace(base, steps=variant_decoding(variant, steps)["steps"])
