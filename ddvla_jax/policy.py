"""The serving API: observations in, un-normalized action chunks out.

    policy = Policy.from_checkpoint("workdir")          # params + meta, nothing else
    actions = policy.infer({"images": images,           # [B, V, H, W, 3] uint8
                            "proprio": proprio,         # [B, P] float32 (raw)
                            "instruction": ["put the bowl on the plate", ...]})
    # (a model trained with model.prev_action=True also takes "prev_action": [B, 7] float32,
    #  the last executed action, zeros at an episode's start)
    # actions: [B, H, 7] float32 numpy

`generate` is the one function that turns model inputs into the decoder's
output for every decoder (`SAMPLERS`: discrete diffusion with the exact prefix
cache, full recompute for `full_bidirectional`, parallel = T 1, random order;
AR with the KV cache, for the K-bin and the FAST tokens; Euler steps of the
flow head over the prefix cache), and the policy's action codec turns that
output into actions (`Policy.act`). `Policy.infer`, the MJX rollouts
(`Policy.policy_fn`) and the server's batcher all call `Policy.act`, so what
is evaluated is what is served.
"""
from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable, Dict, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax import decoding, quantize
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.normalize import Normalizer
from ddvla_jax.policy_spec import DecoderSpec, ImageSpec, PolicySpec

Array = jax.Array


def _sample_diffusion(apply, args, rng, c, b, decode_config, attention):
  l, k = c.action_len, c.num_bins
  if attention == "full_bidirectional":
    logits_fn = lambda t: apply(*args, t, "full_bidirectional")
    return decoding.decode(logits_fn, rng, batch_size=b, length=l, num_classes=k, config=decode_config)
  prefix_fn = lambda: apply(*args, method=vla_lib.VLA.prefix)
  # Read-only cache: the T passes never copy the loop-invariant prefix cache.
  actions_fn = lambda st, t: apply(st, t, write_cache=False, method=vla_lib.VLA.actions)[0]
  return decoding.decode_with_prefix(prefix_fn, actions_fn, rng, batch_size=b, length=l, num_classes=k,
                                     config=decode_config)


def _sample_autoregressive(apply, args, rng, c, b, decode_config, attention):
  state = apply(*args, method=vla_lib.VLA.prefix)

  def step_fn(st, prev, i):
    logits, st = apply(st, prev[:, None], i, "causal", method=vla_lib.VLA.actions)
    return logits[:, 0], st

  tokens, _ = decoding.decode_autoregressive(step_fn, rng, state, batch_size=b, length=c.action_len,
                                             num_classes=c.num_bins, temperature=0.0)
  return tokens, None


def _sample_flow(apply, args, rng, c, b, decode_config, attention):
  shape, steps = (b, c.horizon, c.action_dim), decode_config.steps
  if attention == "full_bidirectional":
    velocity_fn = lambda x, t: apply(*args, x, "full_bidirectional", time=t)
    return decoding.decode_flow(velocity_fn, rng, shape=shape, steps=steps), None
  prefix_fn = lambda: apply(*args, method=vla_lib.VLA.prefix)
  velocity_fn = lambda st, x, t: apply(st, x, write_cache=False, time=t, method=vla_lib.VLA.actions)[0]
  return decoding.decode_flow_with_prefix(prefix_fn, velocity_fn, rng, shape=shape, steps=steps), None


# decoder kind -> sampler `(apply, model args, rng, VLAConfig, B, DecodeConfig, attention) -> (output, trace)`.
SAMPLERS = {"diffusion": _sample_diffusion, "ar": _sample_autoregressive, "flow": _sample_flow}
WEIGHTS = ("auto", "ema", "params")  # from_checkpoint's choice of params (checkpoints.Checkpointer.restore)


def generate(model: vla_lib.VLA, params, inputs: Dict[str, Array], rng: Array, *,
             decode_config: decoding.DecodeConfig, decoder: str = "diffusion",
             attention: Optional[str] = None):
  """The decoder's output and trace (None for AR and flow).

  The output is action tokens `[B, L]` int32 (diffusion, ar) or the flow head's normalized
  chunk `[B, H, D]` float32; the policy's action codec turns either into actions.

  Args:
    inputs: `images [B, V, S, S, 3] uint8`, `view_valid [B, V]`, `proprio [B, P]`
      (normalized), `prompt_ids [B, Tp]`, `prompt_valid [B, Tp]`.
    decoder: `diffusion` (covers parallel T=1 and random order through
      `decode_config`), `ar` (left to right, causal action block, cache) or `flow`
      (`decode_config.steps` Euler steps over the prefix cache).
    attention: the training attention (`full_bidirectional` decodes by full
      recompute, since its prefix sees the actions and has no exact cache).
  """
  if decoder not in SAMPLERS:
    raise ValueError(f"decoder={decoder!r} is not one of {tuple(SAMPLERS)}")
  # Serving weight format (int8 / fp8 / bf16); a no-op for params `Policy` already converted at load.
  params = quantize.serving_params(params, decode_config.weights)
  args = (inputs["images"], inputs["view_valid"], inputs["proprio"], inputs["prompt_ids"],
          inputs["prompt_valid"])
  apply = functools.partial(model.apply, {"params": params})
  return SAMPLERS[decoder](apply, args, rng, model.config, inputs["prompt_ids"].shape[0], decode_config,
                           attention or model.config.attention)


def proprio_input(config: vla_lib.VLAConfig, state, prev_action=None):
  """The model's raw proprio `[B, proprio_dim]` from an observation's parts: the robot state
  `[B, state_dim]` and, for a model that reads it (`config.prev_action`), the previous executed
  action `[B, action_dim]` (zeros at an episode's start; data/source.previous_actions) after it.
  numpy in, numpy out (the server); jax in (a jitted rollout), jax out. None when the model has
  no proprio token."""
  if not config.proprio_dim:
    return None
  if not config.prev_action:
    return state
  if prev_action is None:
    raise ValueError(f"this policy reads the previous action: pass obs['prev_action'] [B, {config.action_dim}] "
                     "float32, the last executed action (zeros at an episode's start)")
  xp = np if isinstance(state, np.ndarray) and isinstance(prev_action, np.ndarray) else jnp
  return xp.concatenate([xp.asarray(state, xp.float32), xp.asarray(prev_action, xp.float32)], axis=-1)


def preprocess_images(images: Array, image_size: int, crop_scale: float = 1.0) -> Array:
  """`[B, V, H, W, 3] uint8` -> `[B, V, S, S, 3] uint8`: eval center crop, then resize to S."""
  if crop_scale < 1.0:
    from ddvla_jax.data.augment import center_crop  # the training augmentation's eval counterpart
    images = center_crop(images, scale=crop_scale)
  if images.shape[2] != image_size or images.shape[3] != image_size:
    shape = images.shape[:2] + (image_size, image_size, 3)
    images = jnp.clip(jnp.round(jax.image.resize(images.astype(jnp.float32), shape, "bilinear")), 0, 255)
    images = images.astype(jnp.uint8)
  return images


@dataclasses.dataclass
class Policy:
  """A trained network with everything needed to act.

  Attributes:
    params: network params (plain arrays).
    config: `VLAConfig`.
    action_tokenizer: the action codec (tokenizer.py; holds the action q01/q99): `ActionTokenizer`,
      `ContinuousActions` (flow) or `fast.FastTokenizer`.
    text_tokenizer: a `ddvla_jax.text` tokenizer.
    norm_stats: dataset stats (data/stats.py layout), only to build `normalizer` when that is not given.
    normalizer: the proprio `Normalizer` (the training pipeline's, mask included).
    decode_config: decoder settings (can be replaced per call of `with_decoding`).
    decoder: `diffusion`, `ar` or `flow` (policy_spec.HEADS: from the objective it was trained with).
    crop_scale: eval center-crop scale (< 1 when trained with random crops).
    prompt_template: OpenVLA-style template with `{instruction}`.
    source_image_size: side of the camera images it was trained on (MJX demos are rendered at
      `data.render_size`; evaluation renders at this size), 0 = unknown.
    step: checkpoint step (for result files).
    weights: which params of the checkpoint these are: "params" (as trained) or "ema" (their
      EMA, `optim.ema_decay`); recorded in result files.
    on_bad_prompt: 'warn' (once per kind and policy) or 'error' (ValueError) for an empty
      instruction, one whose words are all out of the vocabulary, or one cut at max_prompt_len;
      `infer(..., return_info=True)` reports them per row either way.
  """
  params: Any
  config: vla_lib.VLAConfig
  action_tokenizer: Any
  text_tokenizer: Any
  norm_stats: Optional[dict] = None
  normalizer: Optional[Normalizer] = None
  decode_config: decoding.DecodeConfig = dataclasses.field(default_factory=decoding.DecodeConfig)
  decoder: str = "diffusion"
  attention: Optional[str] = None
  crop_scale: float = 1.0
  prompt_template: Optional[str] = None
  step: Optional[int] = None
  weights: str = "params"
  on_bad_prompt: str = "warn"
  source_image_size: int = 0

  def __post_init__(self):
    if self.decoder not in SAMPLERS:
      raise ValueError(f"decoder={self.decoder!r} is not one of {tuple(SAMPLERS)}")
    if self.weights not in WEIGHTS[1:]:
      raise ValueError(f"weights={self.weights!r} is not one of {WEIGHTS[1:]}")
    if self.on_bad_prompt not in ("warn", "error"):
      raise ValueError(f"on_bad_prompt={self.on_bad_prompt!r} is not one of ('warn', 'error')")
    self._warned = set()
    self.model = vla_lib.VLA(self.config)
    # Converted once here (decode_config.weights: int8 / fp8 / bf16), not per call.
    self.params = quantize.serving_params(nn.unbox(self.params), self.decode_config.weights)
    c = self.config
    if self.normalizer is None and c.proprio_dim and self.norm_stats is not None and "proprio" in self.norm_stats:
      self.normalizer = Normalizer.from_stats(self.norm_stats["proprio"])
    if self.normalizer is not None and c.proprio_dim and self.normalizer.dim != c.proprio_dim:
      raise ValueError(f"the proprio normalizer has {self.normalizer.dim} dims; the model takes {c.proprio_dim}")
    self._infer = jax.jit(self._infer_impl)

  # ------------------------------------------------------------ properties
  @property
  def image_size(self) -> int:
    return self.config.image_size

  @property
  def num_views(self) -> int:
    return self.config.num_views

  @property
  def horizon(self) -> int:
    return self.config.horizon

  def with_decoding(self, **changes) -> "Policy":
    """A copy with other decoder settings (e.g. `steps=1`, `ranking='random'`, `decoder='ar'`)."""
    decoder = changes.pop("decoder", self.decoder)
    cfg = dataclasses.replace(self.decode_config, **changes)
    return dataclasses.replace(self, decode_config=cfg, decoder=decoder)

  # ------------------------------------------------------------- inference
  def encode_instructions(self, instructions: Sequence[str]):
    """list[str] -> (prompt_ids [B, Tp] int32, prompt_valid [B, Tp] bool) numpy."""
    from ddvla_jax import text
    kwargs = {} if self.prompt_template is None else {"template": self.prompt_template}
    return text.encode_prompts(self.text_tokenizer, list(instructions), self.config.max_prompt_len, **kwargs)

  def model_inputs(self, images: Array, proprio: Optional[Array], prompt_ids: Array,
                   prompt_valid: Array) -> Dict[str, Array]:
    """Device-side preprocessing shared by `infer` and `policy_fn` (jit-able). `proprio` is the
    model's raw proprio `[B, proprio_dim]` (`proprio_input`: the state, then the previous action
    for a `prev_action` model)."""
    c = self.config
    b, v = images.shape[:2]
    if c.image_size:
      images = preprocess_images(images, c.image_size, self.crop_scale)
    view_valid = jnp.ones((b, c.num_views), bool)
    if v < c.num_views:  # fewer cameras than the model has slots: pad and mark invalid
      pad = jnp.zeros((b, c.num_views - v) + images.shape[2:], images.dtype)
      images = jnp.concatenate([images, pad], axis=1)
      view_valid = jnp.arange(c.num_views)[None] < v
      view_valid = jnp.broadcast_to(view_valid, (b, c.num_views))
    if c.proprio_dim:
      proprio = jnp.asarray(proprio, jnp.float32)
      if self.normalizer is not None:
        proprio = self.normalizer(proprio)
    else:
      proprio = jnp.zeros((b, 1), jnp.float32)
    return {"images": images, "view_valid": view_valid, "proprio": proprio,
            "prompt_ids": jnp.asarray(prompt_ids, jnp.int32), "prompt_valid": jnp.asarray(prompt_valid, bool)}

  def act(self, params, inputs: Dict[str, Array], rng: Array):
    """Model inputs (`model_inputs`) -> (actions `[B, H, D]` float32, decoded `[B]` bool, the
    decoder's output, its trace); jit-able. `decoded` is False where the codec could not read
    the output (a FAST sequence that is not H x D coefficients) and fell back (fast.py)."""
    out, trace = generate(self.model, params, inputs, rng, decode_config=self.decode_config,
                          decoder=self.decoder, attention=self.attention)
    actions, ok = self.action_tokenizer.decode_status(out)
    return actions, ok, out, trace

  def act_per_row(self, params, inputs: Dict[str, Array], keys: Array):
    """`act` with a PRNG key per row (`keys`: key array [B]): row i is what `act` gives for
    that row alone with keys[i], whoever its batch mates are (a vmap of batch-of-one calls).
    Returns (actions [B, H, D] float32, decoded [B] bool, decoder output [B, ...]); no trace."""
    def row(inp, key):
      actions, ok, out, _ = self.act(params, jax.tree.map(lambda x: x[None], inp), key)
      return actions[0], ok[0], jax.tree.map(lambda x: x[0], out)
    return jax.vmap(row)(inputs, keys)

  def _infer_impl(self, params, images, proprio, prompt_ids, prompt_valid, rng):
    return self.act(params, self.model_inputs(images, proprio, prompt_ids, prompt_valid), rng)

  def validate(self, obs: Dict[str, Any]) -> None:
    """Raises ValueError naming the bad field, its shape/dtype and the expected one."""
    c = self.config
    lowdim = dict(([("proprio", c.state_dim)] if c.proprio_dim else []) +
                  ([("prev_action", c.action_dim)] if c.prev_action else []))  # key -> its dims
    for key in ("images", "instruction", *lowdim):
      if key not in obs:
        extra = f", prev_action [B, {c.action_dim}] float32 (zeros at an episode's start)" if c.prev_action else ""
        raise ValueError(f"obs lacks {key!r}; expected keys images [B, V, H, W, 3] uint8, "
                         f"proprio [B, {c.state_dim}] float32, instruction list[str]{extra}")
    images = obs["images"]
    shape, dtype = tuple(np.shape(images)), getattr(images, "dtype", None) or np.asarray(images).dtype
    if len(shape) != 5 or shape[-1] != 3 or not 1 <= shape[1] <= c.num_views:
      raise ValueError(f"obs['images'] must be [B, V<= {c.num_views}, H, W, 3] uint8; got shape {shape}")
    if 0 in shape:  # the resize would divide by the zero extent
      raise ValueError(f"obs['images'] has a zero-size dimension: shape {shape} (B, H and W must be >= 1)")
    if dtype != np.uint8:
      raise ValueError(f"obs['images'] must be uint8; got dtype {dtype}")
    b = shape[0]
    instr = obs["instruction"]
    if isinstance(instr, str) or len(instr) != b or not all(isinstance(s, str) for s in instr):
      raise ValueError(f"obs['instruction'] must be a list of {b} strings (one per image row); got {instr!r:.80}")
    for key, dim in lowdim.items():
      p = obs[key]
      if tuple(np.shape(p)) != (b, dim):
        raise ValueError(f"obs[{key!r}] must be [B={b}, {dim}] float32; got shape {tuple(np.shape(p))}")
      if not np.all(np.isfinite(np.asarray(p))):
        raise ValueError(f"obs[{key!r}] contains NaN or Inf")

  def check_prompts(self, instructions: Sequence[str]) -> Dict[str, Any]:
    """Per-row prompt report: {"prompt_tokens", "max_prompt_len", "empty", "all_oov", "truncated",
    "warnings"}. Warns once per kind (or raises ValueError with on_bad_prompt='error'): the model
    acts on such prompts without complaint, so nothing else would tell the caller."""
    from ddvla_jax import text
    tok, limit = self.text_tokenizer, int(self.config.max_prompt_len)
    template = self.prompt_template or text.OPENVLA_PROMPT
    unk = getattr(tok, "unk_id", None)  # byte-level BPE tokenizers have no out-of-vocabulary words
    info = {"prompt_tokens": [], "max_prompt_len": limit, "empty": [], "all_oov": [], "truncated": [],
            "warnings": []}
    for i, instr in enumerate(instructions):
      n = len(tok.encode(text.format_prompt(instr, template)))
      words = tok.encode(instr) if instr.strip() else []
      flags = {"empty": not instr.strip(),
               "all_oov": unk is not None and bool(words) and all(w == unk for w in words),
               "truncated": n > limit}
      info["prompt_tokens"].append(n)
      for kind, bad in flags.items():
        info[kind].append(bad)
        if not bad:
          continue
        msg = {"empty": f"obs['instruction'][{i}] is empty",
               "all_oov": f"obs['instruction'][{i}]={instr!r:.60}: every word is outside the text tokenizer's "
                          "vocabulary (the model sees only unknown-word ids)",
               "truncated": f"obs['instruction'][{i}] has {n} prompt tokens > max_prompt_len={limit}; "
                            f"cut to the first {limit}"}[kind]
        info["warnings"].append(msg)
        if self.on_bad_prompt == "error":
          raise ValueError(msg)
        if kind not in self._warned and kind != "truncated":  # text.encode_prompts warns for that one
          self._warned.add(kind)
          warnings.warn(msg + " (warned once per policy; see infer(..., return_info=True))", stacklevel=3)
    return info

  def infer(self, obs: Dict[str, Any], rng: Optional[Array] = None, return_trace: bool = False,
            return_info: bool = False):
    """obs -> actions `[B, H, 7]` float32 numpy (un-normalized bin centers).

    `rng` defaults to a fixed key, so repeated calls are deterministic.
    With `return_trace=True` also returns (the decoder's output: tokens [B, L], or the flow
    head's normalized chunk [B, H, D]; decoder trace).
    With `return_info=True` the prompt report of `check_prompts` comes last, with
    "decode_failures": the rows whose output the codec could not read (decoded to its fallback).
    """
    self.validate(obs)
    info = self.check_prompts(obs["instruction"])
    ids, valid = self.encode_instructions(obs["instruction"])  # warns once per process on truncation
    rng = jax.random.key(0) if rng is None else rng
    proprio = proprio_input(self.config, obs.get("proprio"), obs.get("prev_action"))
    actions, ok, tokens, trace = self._infer(self.params, jnp.asarray(obs["images"]), proprio, ids, valid, rng)
    actions = np.asarray(actions, np.float32)
    info["decode_failures"] = np.flatnonzero(~np.asarray(ok)).tolist()
    out = (actions, np.asarray(tokens), trace) if return_trace else (actions,)
    out += (info,) if return_info else ()
    return out if len(out) > 1 else out[0]

  def policy_fn(self, instructions: Optional[Sequence[str]] = None, params=None,
                with_status: bool = False, prompt=None) -> Callable[[Dict[str, Array], Array], Any]:
    """A pure `(obs {"images", "proprio"[, "prev_action"]}, rng) -> actions [B, H, 7]` for jitted rollouts
    (`with_status`: `(actions, decoded [B] bool)`, see `act`; envs.rollout counts the failures).
    `rng` is one key for the batch, or a key array [B] (what envs.rollout passes): then each
    row decodes with its own key (`act_per_row`).

    The instructions come as strings (tokenized here, once: strings cannot enter jit) or as
    `prompt=(ids [B, P] int32, valid [B, P] bool)` from `encode_instructions`. Inside a jitted
    rollout pass both the params (`params`) and the prompt in as the jitted function's
    arguments: closed over, the params (the default, `self.params`) embed every weight in the
    executable (a slow compile tied to one checkpoint), and the token arrays of a
    500-episode eval become constants that XLA spends its compile folding over.
    """
    if (instructions is None) == (prompt is None):
      raise ValueError("policy_fn takes the instructions or prompt=(ids, valid), exactly one of them")
    ids, valid = self.encode_instructions(instructions) if prompt is None else prompt
    ids, valid = jnp.asarray(ids), jnp.asarray(valid)
    params = self.params if params is None else params

    def fn(obs, rng):
      inputs = self.model_inputs(obs["images"], proprio_input(self.config, obs.get("proprio"),
                                                              obs.get("prev_action")), ids, valid)
      per_row = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) and rng.ndim == 1
      actions, ok = (self.act_per_row(params, inputs, rng) if per_row else self.act(params, inputs, rng))[:2]
      return (actions, ok) if with_status else actions
    return fn

  # ---------------------------------------------------------- the spec
  @property
  def spec(self) -> PolicySpec:
    """This policy's serving contract (what `meta/policy.json` holds)."""
    return PolicySpec(model=self.config, action_tokenizer=self.action_tokenizer, normalizer=self.normalizer,
                      decoder=DecoderSpec(kind=self.decoder, attention=self.attention or self.config.attention,
                                          settings=self.decode_config),
                      image=ImageSpec(size=self.config.image_size, crop_scale=self.crop_scale,
                                      source_size=self.source_image_size),
                      prompt_template=self.prompt_template)

  @classmethod
  def from_spec(cls, spec: PolicySpec, params, text_tokenizer, step: Optional[int] = None, **overrides) -> "Policy":
    """A policy from its spec, params and text tokenizer; `overrides` replace fields (e.g. on_bad_prompt)."""
    kwargs = dict(config=spec.model, action_tokenizer=spec.action_tokenizer, normalizer=spec.normalizer,
                  decode_config=spec.decoder.settings, decoder=spec.decoder.kind, attention=spec.decoder.attention,
                  crop_scale=spec.image.crop_scale, source_image_size=spec.image.source_size,
                  prompt_template=spec.prompt_template, step=step)
    kwargs.update(overrides)
    return cls(params=params, text_tokenizer=text_tokenizer, **kwargs)

  # ---------------------------------------------------------- checkpoints
  @classmethod
  def from_checkpoint(cls, workdir: str, step: Optional[int] = None, weights: str = "auto",
                      **overrides) -> "Policy":
    """Params (latest complete step by default) + `meta/policy.json` + the text tokenizer of a
    training workdir; nothing else is read (see policy_spec.py for workdirs without a spec).

    weights: "auto" (the EMA params where the checkpoint has them, else the trained ones),
    "ema" (an error without them) or "params" (the trained ones)."""
    from ddvla_jax import checkpoints
    spec = PolicySpec.load(workdir)
    text_tok = checkpoints.load_text_tokenizer(workdir)
    if weights not in WEIGHTS:
      raise ValueError(f"weights={weights!r} is not one of {WEIGHTS}")
    with checkpoints.Checkpointer(workdir, read_only=True) as ckpt:  # closed on errors too
      steps = ckpt.all_steps()
      if not steps:
        raise checkpoints.CheckpointError(f"no complete checkpoint in {ckpt.directory}")
      step = max(steps) if step is None else int(step)
      if weights == "auto":
        weights = "ema" if step in steps and ckpt.has_ema(step) else "params"
      params, _, _ = ckpt.restore(step, _abstract_params(spec), item="ema_params" if weights == "ema" else "params")
    return cls.from_spec(spec, params, text_tok, step=step, weights=weights, **overrides)

  @classmethod
  def stand_in(cls, workdir: str, **overrides) -> "Policy":
    """The workdir's policy with zero params of its checkpoints' shapes, from `meta/` alone (which
    a training run writes before its first step). Params are arguments of every compiled program,
    never constants, so its programs are the trained policy's: compiling them with the persistent
    cache on (`eval --compile_only`) lets the eval that follows load them instead of compiling."""
    from ddvla_jax import checkpoints
    spec = PolicySpec.load(workdir)
    params = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype, device=x.sharding), _abstract_params(spec))
    return cls.from_spec(spec, params, checkpoints.load_text_tokenizer(workdir), **overrides)


def _abstract_params(spec: PolicySpec):
  """Shapes, dtypes and the single-device sharding of the params a checkpoint of `spec` holds
  (what `Policy.from_checkpoint` restores into and `Policy.stand_in` fills with zeros)."""
  abstract = jax.eval_shape(lambda: nn.unbox(vla_lib.init_params(spec.model, jax.random.key(0))))
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract)
