"""Floor formulas (ddvla_jax/perf.py): units, pass counts, and the 7B numbers the issue quotes."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from ddvla_jax import flops, perf
from ddvla_jax.models import vla as vla_lib

H100, H200 = "NVIDIA H100 80GB HBM3", "NVIDIA H200"


def test_basic_formulas():
  # 10 GB once per pass over 5 passes plus 1 GB once at 2 TB/s: 25.5 ms.
  assert perf.weight_read_ms(10e9, 5, 2e12, bytes_once=1e9) == pytest.approx(25.5)
  assert perf.compute_ms(989e12, 989e12) == pytest.approx(1e3)
  # A memory-bound stage and a compute-bound one: each counts its larger side.
  assert perf.roofline_ms([(2e9, 1e12), (1e6, 1e13)], 1e12, 1e15) == pytest.approx(2.0 + 10.0)
  with pytest.raises(ValueError):
    perf.weight_read_ms(1.0, 1, 0.0)
  with pytest.raises(ValueError):
    perf.compute_ms(1.0, 0.0)
  assert perf.ratios(50.0, {"floor_ms": 40.0, "weight_read_floor_ms": 25.0}) == {"x_floor": 1.25, "x_weight_read": 2.0}
  assert perf.ratios(50.0, {"floor_ms": None, "weight_read_floor_ms": None}) == {"x_floor": None, "x_weight_read": None}


def test_card_specs_come_from_the_device_table():
  assert perf.card_specs(H100) == (3.35e12, 989e12)
  assert perf.card_specs(H200) == (4.8e12, 989e12)
  assert perf.card_specs("cpu") == (None, None)
  assert perf.card_specs("cpu", hbm_bandwidth=1e11, peak_flops=1e12) == (1e11, 1e12)


@pytest.mark.parametrize("variant,passes", [("dd_cache", 13), ("dd_full", 12), ("parallel", 2), ("ar", 57)])
def test_llm_passes(variant, passes):
  ps = perf.llm_passes(variant, 290, 56, 12)
  assert len(ps) == passes
  if variant != "dd_full":
    assert ps[0] == perf.Pass(290, 346, 0)  # the prefix pass over the P + L buffer, no head
  assert sum(p.head for p in ps) == (56 if variant == "ar" else 56 * (passes - (variant != "dd_full")))
  d = perf.variant_decoding(variant, 12)
  assert d["decoder"] == ("ar" if variant == "ar" else "diffusion")
  assert perf.decode_config(variant, 12).steps == (1 if variant == "parallel" else 12)
  with pytest.raises(ValueError, match="not one of"):
    perf.variant_decoding("beam", 12)


def _decode_only_7b():
  """Towerless openvla_7b VLA (bf16) with P = 290 and its abstract params (scan: one layer to trace)."""
  base = vla_lib.preset("openvla_7b")
  cfg = base.replace(llm=base.llm.replace(param_dtype=jnp.bfloat16, dtype=jnp.bfloat16, scan_layers=True),
                     vision=(), num_views=1, proprio_dim=0, max_prompt_len=289)
  return cfg, jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(0))


def test_7b_decode_floors_match_the_measured_report():
  """The H200 floors of benchmarks/results/decode_latency_h200.md (35.1 ms for T = 12 at B = 1,
  153.8 ms for AR) follow from the served bytes; H100's are 4.8 / 3.35 times larger."""
  cfg, abstract = _decode_only_7b()
  assert cfg.prefix_len == 290 and cfg.action_len == 56
  parts = perf.read_bytes(abstract)
  assert parts["vision_once"] == 0 and parts["embedding_table"] == 32064 * 4096 * 2
  # Blocks + final norm + action head, 2 bytes each (the unused LM head is not read).
  per_layer = flops.llama_layer_matmul_params(cfg.llm) + 2 * 4096
  assert parts["llm_per_pass"] == 2 * (32 * per_layer + 4096 + 4096 * 256)
  f200 = perf.chunk_floors(cfg, "dd_cache", 1, 12, parts, *perf.card_specs(H200))
  assert f200["llm_passes"] == 13 and f200["weight_read_floor_ms"] == pytest.approx(35.1, abs=0.05)
  assert f200["weight_read_floor_ms"] <= f200["floor_ms"] <= 1.05 * f200["weight_read_floor_ms"]  # memory bound
  assert f200["floor"] == "roofline" and f200["floor_ms"] >= f200["compute_floor_ms"]
  ar = perf.chunk_floors(cfg, "ar", 1, 12, parts, *perf.card_specs(H200))
  assert ar["weight_read_floor_ms"] == pytest.approx(153.8, abs=0.1)
  f100 = perf.chunk_floors(cfg, "dd_cache", 1, 12, parts, *perf.card_specs(H100))
  assert f100["weight_read_floor_ms"] == pytest.approx(f200["weight_read_floor_ms"] * 4.8 / 3.35, rel=1e-3)
  # B = 32: the 13 passes are compute bound; the floor exceeds the weight reads.
  big = perf.chunk_floors(cfg, "dd_cache", 32, 12, parts, *perf.card_specs(H200))
  assert big["compute_floor_ms"] > big["weight_read_floor_ms"] and big["floor_ms"] >= big["compute_floor_ms"]
  # Unknown specs give no floor rather than a wrong one.
  none = perf.chunk_floors(cfg, "dd_cache", 1, 12, parts, None, None)
  assert none["floor_ms"] is None and none["weight_read_floor_ms"] is None and none["model_gflops"] > 0
  table = perf.card_floor_table(cfg, ["dd_cache", "ar"], [1, 8], 12, parts)
  assert len(table) == 2 * 2 * 2 and {r["card"] for r in table} == set(perf.CARDS)
