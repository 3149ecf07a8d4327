"""OpenVLA / Prismatic checkpoint -> `ddvla_jax.models.vla.VLA` params.

The checkpoint is HF's `OpenVLAForActionPrediction` (`dinosiglip-vit-so-224px`
+ Llama-2), as one safetensors file or a sharded directory with
`model.safetensors.index.json`. Key map (sources checked against
`prismatic/extern/hf/modeling_prismatic.py` of openvla/openvla):

  language_model.model.* , language_model.lm_head.weight
      -> llm                       (weights/llama.py, prefix 'language_model.')
  vision_backbone.featurizer.*        timm `vit_large_patch14_reg4_dinov2` (DINOv2-reg)
      -> the config's dinov2 tower (weights/vit.py `timm_to_flax`)
  vision_backbone.fused_featurizer.*  timm `vit_so400m_patch14_siglip_224` (SigLIP)
      -> the config's siglip tower
  projector.fc1.{weight,bias} [4*Din, Din], fc2 [d, 4*Din], fc3 [d, d]
      -> projector/fc{1,2,3}/{kernel (transposed), bias}

NB: the *featurizer* is DINOv2 and the *fused* featurizer SigLIP, and OpenVLA's
projector sees `concat([dinov2, siglip], -1)`. Our towers are concatenated in
`VLAConfig.vision` order (tower_i); any order of the two kinds is accepted and
the rows of fc1's kernel are permuted to match. The timm towers' unused parts
(blocks after the feature layer, the final norm, SigLIP's `attn_pool.*` head)
are dropped by name and listed in the report.

Action tokens. OpenVLA's ActionTokenizer (`prismatic/vla/action_tokenizer.py`)
digitizes a normalized value a in [-1, 1] with `np.digitize(a, linspace(-1, 1,
256))` -> d in [1, 256] and emits token id `V_text - d`, where V_text is the
text tokenizer's base vocab (32000 for Llama-2, without the added <PAD> or the
padding to 32064). Our bin b in [0, 256) (b = 0 the lowest value) therefore maps
to OpenVLA's d = b + 1:

    token_id(b) = V_text - 1 - b        (b = 0 -> 31999, b = 255 -> 31744)

so `action_embed[b] = embed_tokens[token_id(b)]` and `action_head[:, b] =
lm_head[token_id(b)]` (slicing the LM head). The grids differ slightly:
OpenVLA has 255 bin intervals over [-1, 1] (its d = 256 only for a == 1), we
have 256 equal bins, so a fine-tuned model re-learns the bin boundaries.
V_text: the `text_vocab_size` argument, else `config.json` next to the
weights (`text_config.vocab_size - pad_to_multiple_of`, OpenVLA's own rule),
else `llm.vocab_size - 64`.

Not in OpenVLA, initialized and listed in `OpenVLAImportReport.initialized`:
the [MASK] row `action_embed[K]` (`mask_init='mean'`: mean of the text
embedding rows [0, V_text), a neutral in-distribution input; `'random'`: the
model's own random init), the proprio MLP (`proprio_in`, `proprio_out`) and
FiLM (`film_proj`, zero-init) from `VLA.init` with a seed, or kept from a given
param tree (`init`). Missing, unexpected
and mis-shaped checkpoint names raise ONE `WeightImportError` listing all of
them (over the LLM, both towers, the projector and unknown prefixes).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ddvla_jax.weights import common
from ddvla_jax.weights import llama as llama_w
from ddvla_jax.weights import vit as vit_w

LLM_PREFIX = "language_model."
PROJECTOR_PREFIX = "projector."
TOWER_PREFIX = dict(vit_w.OPENVLA_PREFIX)   # kind -> 'vision_backbone.(fused_)featurizer.'
OPENVLA_TOWER_ORDER = ("dinov2", "siglip")  # projector input order in OpenVLA
NUM_BINS = 256
DEFAULT_VOCAB_PAD = 64                      # OpenVLA's pad_to_multiple_of
MASK_INITS = ("mean", "random")


def action_token_ids(text_vocab_size: int, num_bins: int = NUM_BINS) -> np.ndarray:
  """[K] int64: OpenVLA token id of our bin b (= text_vocab_size - 1 - b)."""
  if text_vocab_size <= num_bins:
    raise ValueError(f"text_vocab_size={text_vocab_size} must exceed num_bins={num_bins}")
  return text_vocab_size - 1 - np.arange(num_bins)


@dataclasses.dataclass
class OpenVLAImportReport:
  """What the import did, per param path of ours (`'/'`-joined)."""
  source: str
  text_vocab_size: int
  action_token_ids: np.ndarray                      # [K], bin b -> OpenVLA token id
  from_checkpoint: List[str] = dataclasses.field(default_factory=list)
  derived: Dict[str, str] = dataclasses.field(default_factory=dict)
  initialized: Dict[str, str] = dataclasses.field(default_factory=dict)
  dropped: List[str] = dataclasses.field(default_factory=list)  # checkpoint names not used

  def summary(self) -> str:
    lines = [f"OpenVLA import from {self.source}: {len(self.from_checkpoint)} params from the "
             f"checkpoint, {len(self.derived)} derived, {len(self.initialized)} initialized, "
             f"{len(self.dropped)} checkpoint tensors dropped; action ids "
             f"{int(self.action_token_ids[0])}..{int(self.action_token_ids[-1])} (bin 0..K-1)"]
    lines += [f"  derived     {k}: {v}" for k, v in self.derived.items()]
    lines += [f"  initialized {k}: {v}" for k, v in self.initialized.items()]
    return "\n".join(lines)

  __str__ = summary


# ----------------------------------------------------------------------------- names

def _check_config(config) -> Tuple[Any, ...]:
  kinds = tuple(v.kind for v in config.vision)
  if sorted(kinds) != sorted(OPENVLA_TOWER_ORDER):
    raise ValueError(f"OpenVLA import needs exactly one dinov2 and one siglip tower (the fused "
                     f"dinosiglip backbone); VLAConfig.vision has kinds {kinds}")
  if config.num_bins != NUM_BINS:
    raise ValueError(f"OpenVLA has {NUM_BINS} action-bin tokens; VLAConfig.num_bins={config.num_bins}")
  return kinds


def projector_shapes(config) -> Dict[str, tuple]:
  """OpenVLA's fused projector names and shapes for `config`."""
  din = sum(v.hidden_size for v in config.vision)
  d = config.llm.hidden_size
  p = PROJECTOR_PREFIX
  return {p + "fc1.weight": (4 * din, din), p + "fc1.bias": (4 * din,),
          p + "fc2.weight": (d, 4 * din), p + "fc2.bias": (d,),
          p + "fc3.weight": (d, d), p + "fc3.bias": (d,)}


def siglip_attn_pool_shapes(cfg, prefix: str) -> Dict[str, tuple]:
  """timm's `AttentionPoolLatent` head of the SigLIP featurizer (in the checkpoint, unused)."""
  d, f = cfg.hidden_size, cfg.intermediate_size
  p = prefix + "attn_pool."
  return {p + "latent": (1, 1, d), p + "q.weight": (d, d), p + "q.bias": (d,),
          p + "kv.weight": (2 * d, d), p + "kv.bias": (2 * d,), p + "proj.weight": (d, d),
          p + "proj.bias": (d,), p + "norm.weight": (d,), p + "norm.bias": (d,),
          p + "mlp.fc1.weight": (f, d), p + "mlp.fc1.bias": (f,), p + "mlp.fc2.weight": (d, f),
          p + "mlp.fc2.bias": (d,)}


def checkpoint_shapes(config) -> Dict[str, tuple]:
  """Every tensor name and shape of an OpenVLA checkpoint with `config`'s shapes
  (all ViT blocks, final norms, SigLIP's attn_pool head, HF-patched LayerScale
  names `ls{1,2}.scale_factor`). The writer of tiny test checkpoints uses it."""
  _check_config(config)
  shapes = dict(llama_w.hf_shapes(config.llm, LLM_PREFIX))
  if config.llm.tie_embeddings:
    shapes.pop(LLM_PREFIX + "lm_head.weight")
  for cfg in config.vision:
    prefix = TOWER_PREFIX[cfg.kind]
    for k, s in vit_w.source_shapes(cfg, "timm", prefix).items():
      shapes[re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", k)] = s
    if cfg.kind == "siglip":
      shapes.update(siglip_attn_pool_shapes(cfg, prefix))
  shapes.update(projector_shapes(config))
  return shapes


def _tower_dropped(state: Mapping[str, Any], cfg, prefix: str) -> List[str]:
  out = []
  for k in state:
    if not k.startswith(prefix):
      continue
    rest = k[len(prefix):]
    m = re.match(r"blocks\.(\d+)\.", rest)
    if ((m and int(m.group(1)) >= cfg.num_blocks) or rest.startswith(("attn_pool.", "fc_norm.", "head."))
        or (rest.startswith("norm.") and not cfg.final_norm)):
      out.append(k)
  return sorted(out)


def text_vocab_from_config_json(path: str) -> Optional[int]:
  """`text_config.vocab_size - pad_to_multiple_of` from an OpenVLA `config.json` next to `path`."""
  d = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
  f = os.path.join(d, "config.json")
  if not os.path.isfile(f):
    return None
  with open(f) as fh:
    cfg = json.load(fh)
  v, pad = cfg.get("text_config", {}).get("vocab_size"), cfg.get("pad_to_multiple_of")
  if v is None or pad is None:
    return None
  return int(v) - int(pad)


# ----------------------------------------------------------------------------- conversion

@functools.lru_cache(maxsize=8)
def _param_template(config):
  import flax.linen as nn
  import jax

  from ddvla_jax.models import vla as vla_lib
  return nn.meta.unbox(jax.eval_shape(lambda: vla_lib.init_params(config, jax.random.key(0))))


@functools.lru_cache(maxsize=8)
def _init_subset_fn(config, paths: Tuple[str, ...]):
  import flax.linen as nn
  import jax

  from ddvla_jax.models import vla as vla_lib

  def pick(key):
    flat = common.flatten(nn.meta.unbox(vla_lib.init_params(config, key)))
    return {k: flat[k] for k in paths}

  return jax.jit(pick)


def _init_subset(config, rng, paths: List[str]) -> Dict[str, np.ndarray]:
  """Values of `paths` in `init_params(config, rng)`, without materializing the rest
  (the jitted init returns only these leaves; XLA drops everything else)."""
  if not paths:
    return {}
  out = _init_subset_fn(config, tuple(paths))(rng)
  return {k: np.asarray(v) for k, v in out.items()}


def openvla_to_params(state: Mapping[str, np.ndarray], config, init=0, *,
                      text_vocab_size: Optional[int] = None, mask_init: str = "mean",
                      source: str = "<state dict>") -> Tuple[dict, OpenVLAImportReport]:
  """OpenVLA state dict (numpy) -> (VLA params: nested numpy in the param dtypes, report).

  config: a `VLAConfig` with one dinov2 and one siglip tower and num_bins == 256.
  init: where the params OpenVLA lacks come from (see module docstring): an int seed or
    a jax PRNG key (`VLA.init`, only those leaves are computed), or an existing param
    tree of `config` (plain or boxed arrays, e.g. the trainer's random init), whose
    leaves are kept.
  text_vocab_size: V_text of the action-token map (default llm.vocab_size - 64).
  mask_init: 'mean' | 'random' for the [MASK] row action_embed[K].
  """
  import jax

  kinds = _check_config(config)
  if mask_init not in MASK_INITS:
    raise ValueError(f"mask_init={mask_init!r}; expected one of {MASK_INITS}")
  c, k_bins = config, config.num_bins
  v_text = int(text_vocab_size) if text_vocab_size is not None else c.llm.vocab_size - DEFAULT_VOCAB_PAD
  if not k_bins < v_text <= c.llm.vocab_size:
    raise ValueError(f"text_vocab_size={v_text} must be in ({k_bins}, llm.vocab_size={c.llm.vocab_size}]")
  ids = action_token_ids(v_text, k_bins)
  report = OpenVLAImportReport(source=source, text_vocab_size=v_text, action_token_ids=ids)

  # Convert every part, collecting all key problems into one error.
  errors: List[str] = []
  prefixes = (LLM_PREFIX, PROJECTOR_PREFIX) + tuple(TOWER_PREFIX[k] for k in kinds)
  unknown = sorted(k for k in state if not k.startswith(prefixes))
  if unknown:
    errors.append(f"{len(unknown)} names outside the OpenVLA prefixes {list(prefixes)}:\n" +
                  "\n".join(f"  {k} {common._fmt_shape(np.shape(state[k]))}" for k in unknown))

  def attempt(fn):
    try:
      return fn()
    except common.WeightImportError as e:
      errors.append(str(e))
      return None

  llm = attempt(lambda: llama_w.hf_to_params(state, c.llm, prefix=LLM_PREFIX))
  towers = [attempt(lambda cfg=cfg: vit_w.timm_to_flax(state, cfg, prefix=TOWER_PREFIX[cfg.kind]))
            for cfg in c.vision]
  proj_expected = projector_shapes(c)
  attempt(lambda: common.check_keys(
      proj_expected, {k: tuple(np.shape(v)) for k, v in state.items() if k.startswith(PROJECTOR_PREFIX)},
      what="OpenVLA projector"))
  if errors:
    raise common.WeightImportError(f"OpenVLA checkpoint {source} does not match the VLAConfig:\n\n"
                                   + "\n\n".join(errors))

  flat: Dict[str, np.ndarray] = {}
  flat.update({"llm/" + k: v for k, v in common.flatten(llm).items()})
  for i, (cfg, tp) in enumerate(zip(c.vision, towers)):
    flat.update({f"tower_{i}/" + k: v for k, v in common.flatten(tp).items()})
    report.dropped += _tower_dropped(state, cfg, TOWER_PREFIX[cfg.kind])
  report.from_checkpoint = sorted(flat)

  # Projector: fc1's input rows follow OpenVLA's [dinov2, siglip] order; reorder to ours.
  dims = {cfg.kind: cfg.hidden_size for cfg in c.vision}
  start = {"dinov2": 0, "siglip": dims["dinov2"]}
  rows = np.concatenate([np.arange(start[k], start[k] + dims[k]) for k in kinds])
  a = lambda n: np.asarray(state[PROJECTOR_PREFIX + n])  # noqa: E731
  for n in ("fc1", "fc2", "fc3"):
    flat[f"projector/{n}/kernel"] = a(f"{n}.weight").T
    flat[f"projector/{n}/bias"] = a(f"{n}.bias")
  flat["projector/fc1/kernel"] = flat["projector/fc1/kernel"][rows]
  report.from_checkpoint += sorted(k for k in flat if k.startswith("projector/"))
  if kinds != OPENVLA_TOWER_ORDER:
    report.derived["projector/fc1/kernel"] = f"rows permuted from OpenVLA's {OPENVLA_TOWER_ORDER} to {kinds}"

  # Action embedding / head from the action-bin token rows (token heads). The flow head's
  # projections (action_in, time MLP, action_out) have no counterpart in a language model:
  # they come from `init` with the other params OpenVLA lacks.
  tokens = c.action_head != "flow"
  if tokens:
    embed = np.asarray(state[LLM_PREFIX + "model.embed_tokens.weight"])
    head_src = "model.embed_tokens.weight" if c.llm.tie_embeddings else "lm_head.weight"
    lm_head = np.asarray(state[LLM_PREFIX + head_src])
    action_embed = np.concatenate([embed[ids], np.zeros((1, embed.shape[1]), embed.dtype)], axis=0)
    flat["action_head/kernel"] = lm_head[ids].T
    report.derived["action_embed[0:K]"] = f"{LLM_PREFIX}model.embed_tokens.weight rows V_text-1-b"
    report.derived["action_head/kernel"] = f"{LLM_PREFIX}{head_src} rows V_text-1-b, transposed"

  template = _param_template(c)
  flat_t = common.flatten(template)
  missing = sorted(k for k in flat_t if k not in flat and k != "action_embed")
  wanted = missing + (["action_embed"] if tokens and mask_init == "random" else [])
  if isinstance(init, Mapping):
    given = common.flatten(init)
    absent = [k for k in wanted if k not in given]
    if absent:
      raise ValueError(f"init params lack {absent}; pass the full param tree of this VLAConfig")
    base = {k: np.asarray(given[k]) for k in wanted}
    how = "kept from the given init params"
  else:
    key = jax.random.key(init) if isinstance(init, (int, np.integer)) else init
    base = _init_subset(c, key, wanted)
    how = "random (VLA.init with rng)"
  for k in missing:
    flat[k] = base[k]
    report.initialized[k] = f"{how} (VLA.init zero-inits FiLM: identity at start)" if k.startswith("film_proj/") else how
  if tokens:
    if mask_init == "mean":
      action_embed[k_bins] = embed[:v_text].astype(np.float64).mean(0).astype(embed.dtype)
      report.initialized[f"action_embed[{k_bins}]"] = f"[MASK]: mean of embed_tokens rows [0, {v_text})"
    else:
      action_embed[k_bins] = base["action_embed"][k_bins]
      report.initialized[f"action_embed[{k_bins}]"] = f"[MASK]: {how}"
    flat["action_embed"] = action_embed

  params = common.assign(template, common.unflatten(flat), what=f"VLA params from {source}")
  return params, report


def load_openvla(path: str, config, init=0, *, text_vocab_size: Optional[int] = None,
                 mask_init: str = "mean") -> Tuple[dict, OpenVLAImportReport]:
  """Read an OpenVLA safetensors file / sharded directory -> (VLA params, report).

  text_vocab_size: default from `config.json` next to the weights, else
  llm.vocab_size - 64. See `openvla_to_params` for the rest.
  """
  if text_vocab_size is None:
    text_vocab_size = text_vocab_from_config_json(path)
  state = common.load_safetensors(path)
  return openvla_to_params(state, config, init, text_vocab_size=text_vocab_size,
                           mask_init=mask_init, source=path)
