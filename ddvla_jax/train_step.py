"""Objectives, optimizer and the jitted train step (paper Eq. "masked_ce").

Five objectives share one network and one step (`LOSSES` is the one dispatch):

* `diffusion` (the paper): per example a mask ratio g = gamma(u), u ~ U(0,1),
  n = max(1, round(g L)) action inputs become [MASK]; cross-entropy on the
  masked positions only, averaged over all masked tokens in the batch.
  Attention: prefix causal, action block bidirectional.
* `parallel` (OpenVLA-OFT-style baseline): every action input is [MASK]
  (g = 1), same loss; decoded with T = 1.
* `ar` (OpenVLA-style baseline): inputs are the clean tokens shifted right by
  one ([MASK] acts as the start symbol), causal attention over the action
  block, next-token cross-entropy on every position.
* `fast` (the FAST baseline): `ar` over the FAST codec's BPE tokens
  (ddvla_jax/fast.py), the loss on the tokens up to and including the end id.
* `flow` (continuous flow matching, pi0's convention): with t ~ 0.001 + 0.999
  Beta(1.5, 1) per example and noise n ~ N(0, I), the model sees
  x_t = t n + (1 - t) a for the normalized chunk a and regresses the velocity
  u = n - a (MSE); t = 1 is pure noise, and sampling integrates from t = 1 to 0
  (decoding.decode_flow). Beta(1.5, 1) puts more of the training on the noisy
  end, where the first sampling steps are.

The action codec (ddvla_jax/tokenizer.py) turns the batch into targets, so the
losses never look at which codec a head uses.

`unmasked_loss_weight` (an option, docs/design.md; default 0) adds a loss on the
positions that were left unmasked, so the probability that re-masking reads
for committed tokens is trained. `label_sigma` (default 0: one-hot) trains the K-bin heads on
HL-Gauss targets (`ActionTokenizer.soft_targets`), so a near bin costs less than a far one.
`target_loss_weight` (default 0: off) adds the squared error of the model's target head
(`VLAConfig.target_head`) against the batch's `target`, where the gripper next closes, on the
samples whose `target_valid` is True: a direct signal for binding the instruction's item to what the
cameras see, which the action loss gives only through the approach tokens (`evaluation.binding_probe`).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ddvla_jax import masking
from ddvla_jax.policy_spec import HEADS, codec_for_objective, decoder_for_objective
from ddvla_jax.tokenizer import ActionTokenizer

OBJECTIVES = tuple(HEADS)
FLOW_T_BETA = (1.5, 1.0)  # pi0's flow-time distribution: t = 0.001 + 0.999 Beta(1.5, 1)


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
  objective: str = "diffusion"
  schedule: str = "cosine"             # training mask-ratio schedule (diffusion)
  unmasked_loss_weight: float = 0.0
  loss_on_padded_actions: bool = True  # padded chunk ends repeat the last action
  fast_vocab_size: int = 1024          # fast: BPE vocabulary, DCT scale, token block length (0: fitted)
  fast_scale: float = 10.0
  fast_max_len: int = 0
  label_sigma: float = 0.0             # K-bin heads: HL-Gauss target width in bins (0: one-hot CE)
  target_loss_weight: float = 0.0      # > 0: the target head's squared error, times this, joins the loss

  def __post_init__(self):
    if self.objective not in OBJECTIVES:
      raise ValueError(f"objective={self.objective!r} is not one of {OBJECTIVES}")
    if self.schedule not in masking.SCHEDULES:
      raise ValueError(f"schedule={self.schedule!r} is not one of {masking.SCHEDULES}")
    if self.unmasked_loss_weight < 0:
      raise ValueError(f"unmasked_loss_weight must be >= 0; got {self.unmasked_loss_weight}")
    if self.label_sigma < 0:
      raise ValueError(f"label_sigma must be >= 0; got {self.label_sigma}")
    if self.target_loss_weight < 0:
      raise ValueError(f"target_loss_weight must be >= 0; got {self.target_loss_weight}")
    if self.label_sigma > 0 and codec_for_objective(self.objective) != "bins":
      raise ValueError(f"label_sigma={self.label_sigma} smooths K-bin targets; objective={self.objective!r} "
                       f"has {codec_for_objective(self.objective)!r} targets")



def model_attention(objective: str, requested: str) -> str:
  """The attention mode a model trained with `objective` must be built with.

  The model config owns the attention mode (training and serving both read
  it); the objectives decoded left to right (ar, fast) alone need the causal
  action block, so they switch the default to `causal` and refuse a
  contradicting request.
  """
  if decoder_for_objective(objective) != "ar":
    return requested
  if requested not in ("causal", "prefix_causal_actions_bidirectional"):
    raise ValueError(f"objective={objective!r} trains a causal action block; model.attention={requested!r} "
                     "contradicts it")
  return "causal"


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
  learning_rate: float = 2e-4
  warmup_steps: int = 500
  total_steps: int = 100_000
  end_lr_ratio: float = 0.1
  weight_decay: float = 0.0
  b1: float = 0.9
  b2: float = 0.95
  grad_clip: float = 1.0
  ema_decay: float = 0.0   # 0: off; else an EMA of the params is kept, saved and served (`ema_rate`)


def ema_rate(decay: float, step) -> jax.Array:
  """The EMA's decay at optimizer step `step` (0-based): min(decay, (1 + t) / (10 + t)).

  The warm-up keeps the first updates from being dominated by the random init (with a fixed
  0.999 the EMA would still be 37% init after 1000 steps)."""
  t = jnp.asarray(step, jnp.float32)
  return jnp.minimum(jnp.float32(decay), (1.0 + t) / (10.0 + t))


def start_ema(params, shardings=None):
  """The EMA's first value: a copy of `params` in its own buffers (the step donates the state),
  placed on `shardings` (default: where params are)."""
  return jax.jit(lambda p: jax.tree_util.tree_map(jnp.copy, p), out_shardings=shardings)(params)


def lr_schedule(cfg: OptimizerConfig) -> optax.Schedule:
  """Linear warmup then cosine decay to `end_lr_ratio * learning_rate`."""
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=cfg.learning_rate, warmup_steps=max(cfg.warmup_steps, 1),
      decay_steps=max(cfg.total_steps, cfg.warmup_steps + 1),
      end_value=cfg.learning_rate * cfg.end_lr_ratio)


def _decay_mask(params):
  # No weight decay on norms, biases and 1-D params.
  return jax.tree_util.tree_map(lambda p: getattr(p, "ndim", 0) > 1, params)


def make_optimizer(cfg: OptimizerConfig, trainable_mask=None) -> optax.GradientTransformation:
  """AdamW with warmup + cosine decay and global-norm clipping.

  `trainable_mask`: optional pytree of bools like params; False leaves are
  frozen (zero updates, no optimizer moments kept for them).
  """
  tx = optax.chain(
      optax.clip_by_global_norm(cfg.grad_clip),
      optax.adamw(lr_schedule(cfg), b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay,
                  mask=_decay_mask))
  if trainable_mask is not None:
    labels = jax.tree_util.tree_map(lambda t: "train" if t else "freeze", trainable_mask)
    tx = optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()}, labels)
  return tx


@flax.struct.dataclass
class TrainState:
  """step [] int32, params, opt_state, and `ema_params` (an EMA of params, like params; None
  when `ema_decay` is 0)."""
  step: jax.Array
  params: Any
  opt_state: Any
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)
  ema_params: Any = None
  ema_decay: float = flax.struct.field(pytree_node=False, default=0.0)

  @classmethod
  def create(cls, params, tx: optax.GradientTransformation, ema_decay: float = 0.0) -> "TrainState":
    ema = start_ema(params) if ema_decay > 0 else None
    return cls(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), tx=tx,
               ema_params=ema, ema_decay=ema_decay)


def optimizer_shardings(tx: optax.GradientTransformation, params, param_shardings, replicated):
  """Shardings of `tx.init(params)`: every params-shaped subtree (Adam moments) takes
  the params' shardings, everything else (step counts, frozen-leaf placeholders) is
  replicated, so no optimizer leaf is left on one device of a multi-device mesh."""
  abstract = jax.eval_shape(tx.init, params)
  masked = lambda x: isinstance(x, optax.MaskedNode)  # a frozen leaf's empty slot (multi_transform)
  return optax.tree_map_params(tx, lambda x, sh: x if masked(x) else sh, abstract, param_shardings,
                               transform_non_params=lambda _: replicated, is_leaf=masked)


# XLA options for programs that run once (the random init): its compile is one random-number
# program per parameter leaf, and the backend's optimization passes over them cost far more
# than the run they would speed up (tiny on CPU: 24 s -> 5 s to compile, 0.03 s to run).
# Values can differ from a fully optimized compile in the last bit (fused multiply-adds).
RUN_ONCE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_run_once(jitted, *args):
  """`jitted.lower(*args).compile()` with `RUN_ONCE_COMPILER_OPTIONS`, or the default compile on a
  backend that does not take them."""
  lowered = jitted.lower(*args)
  try:
    return lowered.compile(compiler_options=RUN_ONCE_COMPILER_OPTIONS)
  except jax.errors.JaxRuntimeError:  # "No such compile option" on a backend without them
    return lowered.compile()


def init_sharded_params(model_config, rng: jax.Array, param_shardings):
  """The flax init of a VLA jitted straight into `param_shardings` (a sharding tree, or one
  sharding for every leaf, e.g. the host CPU's), compiled as a run-once program (`compile_run_once`)."""
  import flax.linen as nn
  from ddvla_jax.models import vla as vla_lib
  init = jax.jit(lambda r: nn.unbox(vla_lib.init_params(model_config, r)), out_shardings=param_shardings)
  return compile_run_once(init, rng)(rng)


# An accelerator compiles the random init as kernels per parameter leaf and Adam's zero moments
# likewise: `small` (407 leaves) spent 73-80 s compiling its train state on an H100 / H200 before
# the first step, against ~21 s to compile the flax init on a 2-core host CPU. So a state that fits host
# memory comfortably is built on the host and copied to its shardings once (measured on an H200,
# 2026-12-19: `small`'s whole train state in 33 s, cold); a bigger one (7B) is made in place on
# the devices, never whole on one host.
HOST_INIT_MAX_BYTES = 8 << 30


def init_on_host(abstract_params) -> bool:
  """Whether `create_train_state` builds the state on the host CPU: an accelerator backend, one
  process, and params plus two Adam moments within `HOST_INIT_MAX_BYTES`."""
  if jax.default_backend() == "cpu" or jax.process_count() > 1:
    return False
  nbytes = sum(x.size * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(abstract_params))
  return 3 * nbytes <= HOST_INIT_MAX_BYTES


def create_train_state(model_config, opt_cfg: OptimizerConfig, mesh, rng: jax.Array, *,
                       init_params: Optional[Callable[[Any, Any], Any]] = None,
                       trainable: Optional[Callable[[Any], Any]] = None,
                       host: Optional[bool] = None) -> Tuple["TrainState", "TrainState"]:
  """(state, state shardings) of a VLA on `mesh`, the one builder of training state
  (train.py, benchmarks/train_throughput.py, tests).

  eval_shape of the init -> param shardings from the logical-axis rules -> params
  made straight into them (no full host or single-device copy) -> optimizer state
  jitted into `optimizer_shardings`; the step counter is replicated. With `host` (default
  `init_on_host`) the flax init and the optimizer init run on the host CPU instead and their
  results are copied onto the same shardings: the same values, far less compiling on a GPU.

  Args:
    model_config: `VLAConfig`.
    init_params: optional `(abstract_params, shardings) -> params` replacing the
      flax init (a pretrained-weights loader; random values for timing); `shardings` are
      the param shardings, or the host CPU's on the host path, and the result is placed on
      the param shardings.
    trainable: optional `params -> bool pytree` (False leaves are frozen).
    host: build the state on the host CPU (None: `init_on_host`).
  """
  import flax.linen as nn
  from ddvla_jax import sharding
  from ddvla_jax.models import vla as vla_lib
  boxed = jax.eval_shape(lambda r: vla_lib.init_params(model_config, r), rng)
  param_sh = sharding.param_shardings(boxed, mesh)
  host = init_on_host(nn.unbox(boxed)) if host is None else host
  rep = sharding.replicated(mesh)
  # Where the inits run: the host CPU (then one copy to the shardings) or the shardings themselves.
  cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0]) if host else None
  if host:
    rng = jax.device_put(rng, cpu)
  init_sh = cpu if host else param_sh
  if init_params is None:
    params = init_sharded_params(model_config, rng, init_sh)
  else:
    # On the host path the loader makes its params on the host CPU, where the optimizer init runs:
    # one copy to the mesh below instead of mesh -> host -> mesh.
    load_sh = jax.tree_util.tree_map(lambda _: cpu, param_sh) if host else param_sh
    params = jax.device_put(init_params(nn.unbox(boxed), load_sh), init_sh)
  tx = make_optimizer(opt_cfg, None if trainable is None else trainable(params))
  opt_sh = optimizer_shardings(tx, params, param_sh, rep)
  opt_state = compile_run_once(jax.jit(tx.init, out_shardings=cpu if host else opt_sh), params)(params)
  if host:
    params, opt_state = jax.device_put((params, opt_state), (param_sh, opt_sh))
  ema = ema_sh = None
  if opt_cfg.ema_decay > 0:  # its own buffers (the step donates the state): starts equal to params
    ema, ema_sh = start_ema(params, param_sh), param_sh
  state = TrainState(step=jax.device_put(jnp.zeros((), jnp.int32), rep), params=params, opt_state=opt_state, tx=tx,
                     ema_params=ema, ema_decay=opt_cfg.ema_decay)
  return state, TrainState(step=rep, params=param_sh, opt_state=opt_sh, tx=tx, ema_params=ema_sh,
                           ema_decay=opt_cfg.ema_decay)


def make_action_inputs(cfg: ObjectiveConfig, tokens: jax.Array, rng: jax.Array,
                       mask_id: int) -> Tuple[jax.Array, jax.Array]:
  """Network inputs and loss mask for clean `tokens: [B, L]` under the objective."""
  if decoder_for_objective(cfg.objective) == "ar":
    start = jnp.full(tokens.shape[:1] + (1,), mask_id, tokens.dtype)
    return jnp.concatenate([start, tokens[:, :-1]], axis=1), jnp.ones(tokens.shape, bool)
  schedule = "constant_one" if cfg.objective == "parallel" else cfg.schedule
  return masking.corrupt(tokens, rng, mask_id, schedule)


def masked_cross_entropy(logits: jax.Array, targets: jax.Array, loss_mask: jax.Array,
                         weights: jax.Array | None = None,
                         soft_targets: jax.Array | None = None) -> Tuple[jax.Array, jax.Array]:
  """Mean CE and accuracy over `loss_mask` positions (mean over tokens in the batch).

  logits [B, L, K] float32, targets [B, L] int32, loss_mask [B, L] bool,
  weights [B, L] optional extra per-token weights (0 drops a token),
  soft_targets [B, L, K] optional target distributions (`ActionTokenizer.soft_targets`): the CE is
  then -sum_k p_k log softmax(logits)_k; the accuracy is still argmax == `targets`.
  """
  w = loss_mask.astype(jnp.float32)
  if weights is not None:
    w = w * weights
  if soft_targets is None:
    ce = optax.softmax_cross_entropy_with_integer_labels(logits.astype(jnp.float32), targets)
  else:
    ce = optax.softmax_cross_entropy(logits.astype(jnp.float32), soft_targets)
  denom = jnp.maximum(w.sum(), 1.0)
  acc = (jnp.argmax(logits, -1) == targets).astype(jnp.float32)
  return (ce * w).sum() / denom, (acc * w).sum() / denom


ApplyFn = Callable[..., jax.Array]


def _step_weights(batch, cfg: ObjectiveConfig):
  """`[B, H]` float weights of the chunk steps, or None for all: 0 past an episode's end (unless
  `loss_on_padded_actions`) and where `action_label_mask` is False (a label after injected noise)."""
  w = None
  if not cfg.loss_on_padded_actions and "action_pad_mask" in batch:
    w = batch["action_pad_mask"].astype(jnp.float32)
  if "action_label_mask" in batch:
    label = batch["action_label_mask"].astype(jnp.float32)
    w = label if w is None else w * label
  return w


def token_loss(params, apply_fn: ApplyFn, batch, rng, tokenizer, cfg: ObjectiveConfig):
  """Cross-entropy of the token heads (diffusion, parallel, ar, fast)."""
  tokens, weights = tokenizer.targets(batch, _step_weights(batch, cfg))
  inputs, loss_mask = make_action_inputs(cfg, tokens, rng, tokenizer.mask_id)
  if "action_label_mask" in batch and decoder_for_objective(cfg.objective) == "diffusion":  # K-bin tokens: [B, H*D]
    # A label after injected noise is no context either: kept masked, as at inference before it is decoded.
    # (Labels are valid on a prefix of the chunk, so AR teacher forcing never sees an invalid one.)
    keep = jnp.repeat(batch["action_label_mask"], tokenizer.action_dim, axis=1)
    inputs = jnp.where(keep, inputs, tokenizer.mask_id)
  logits, target_term, target_metrics = _apply(apply_fn, params, batch, inputs, cfg)
  soft = tokenizer.soft_targets(batch["actions"], cfg.label_sigma) if cfg.label_sigma > 0 else None  # K-bin only
  loss, acc = masked_cross_entropy(logits, tokens, loss_mask, weights, soft)
  total = loss + target_term
  if cfg.unmasked_loss_weight > 0 and decoder_for_objective(cfg.objective) == "diffusion":
    unmasked, _ = masked_cross_entropy(logits, tokens, ~loss_mask, weights, soft)
    total = total + cfg.unmasked_loss_weight * unmasked
  metrics = {"loss": loss, "masked_token_accuracy": acc,
             "mask_ratio": loss_mask.astype(jnp.float32).mean(), **target_metrics}
  return total, metrics


def flow_loss(params, apply_fn: ApplyFn, batch, rng, tokenizer, cfg: ObjectiveConfig):
  """Flow-matching MSE of the continuous head (module docstring); weights over chunk steps."""
  actions, weights = tokenizer.targets(batch, _step_weights(batch, cfg))   # [B, H, D], [B, H] | None
  rng_t, rng_n = jax.random.split(rng)
  b = actions.shape[0]
  t = 0.001 + 0.999 * jax.random.beta(rng_t, *FLOW_T_BETA, (b,), jnp.float32)   # [B]
  noise = jax.random.normal(rng_n, actions.shape, jnp.float32)
  x_t = t[:, None, None] * noise + (1.0 - t[:, None, None]) * actions
  velocity, target_term, target_metrics = _apply(apply_fn, params, batch, x_t, cfg, time=t)  # [B, H, D]
  err = jnp.mean(jnp.square(velocity - (noise - actions)), axis=-1)            # [B, H]
  w = jnp.ones_like(err) if weights is None else weights
  loss = (err * w).sum() / jnp.maximum(w.sum(), 1.0)
  return loss + target_term, {"loss": loss, "flow_time": t.mean(), **target_metrics}


def _apply(apply_fn: ApplyFn, params, batch, inputs, cfg: ObjectiveConfig, time=None):
  """`apply_fn`'s output, the weighted target-head loss to add (0.0 when `target_loss_weight` is 0) and
  its metrics: target_loss, the mean squared error over the samples with a grasp ahead, and
  target_valid, their share of the batch."""
  kw = {} if time is None else {"time": time}
  if cfg.target_loss_weight <= 0:
    return apply_fn(params, batch, inputs, **kw), 0.0, {}
  out, pred = apply_fn(params, batch, inputs, with_target=True, **kw)       # pred [B, 3] float32
  err = jnp.sum(jnp.square(pred - batch["target"].astype(jnp.float32)), axis=-1)    # [B]
  w = batch["target_valid"].astype(jnp.float32)
  mse = (err * w).sum() / jnp.maximum(w.sum(), 1.0)
  return out, cfg.target_loss_weight * mse, {"target_loss": mse, "target_valid": w.mean()}


# objective -> loss; the heads' decoder and codec are policy_spec.HEADS.
LOSSES = {"diffusion": token_loss, "parallel": token_loss, "ar": token_loss, "fast": token_loss, "flow": flow_loss}


def loss_fn(params, apply_fn: ApplyFn, batch: Dict[str, jax.Array], rng: jax.Array,
            tokenizer: ActionTokenizer, cfg: ObjectiveConfig):
  """Loss and metrics for one batch.

  `apply_fn(params, batch, action_inputs, time=None)` -> logits `[B, L, K]` (velocity
  `[B, H, D]` for flow), with the model's own attention mode (see `model_attention`).
  `batch["actions"]`: [B, H, D] float (raw; the codec makes the targets), optional
  `batch["action_pad_mask"]` [B, H] bool (True = real step), and what the codec's
  `host_targets` added (FAST: `action_tokens` [B, L]).
  `tokenizer`: the head's action codec.
  """
  return LOSSES[cfg.objective](params, apply_fn, batch, rng, tokenizer, cfg)


def train_step(state: TrainState, batch: Dict[str, jax.Array], rng: jax.Array, *,
               apply_fn: ApplyFn, tokenizer: ActionTokenizer, cfg: ObjectiveConfig,
               schedule: optax.Schedule | None = None):
  """One optimizer step: returns (new_state, metrics).

  Pure; jit it with `functools.partial` over the keyword args and
  `donate_argnums=0` (see `make_train_step`).
  """
  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
  (_, metrics), grads = grad_fn(state.params, apply_fn, batch, rng, tokenizer, cfg)
  updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = dict(metrics, grad_norm=optax.tree.norm(grads))
  if schedule is not None:
    metrics["lr"] = schedule(state.step)
  ema = state.ema_params
  if ema is not None:
    d = ema_rate(state.ema_decay, state.step)
    ema = jax.tree_util.tree_map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema), metrics


@dataclasses.dataclass(frozen=True, eq=False)
class BoundStep:
  """A jitted `(state, batch, rng, *codec_args)` step called and lowered as `(state, batch, rng)`.

  `codec_args` is `(codec,)` when the codec is a pytree of arrays (the K-bin tokenizer, the
  continuous head's bounds): its normalization bounds are then arguments of the compiled program
  instead of constants in it, so the program depends on the data's shapes but not on its
  statistics (a compile cache made on one demo set serves another). FAST's fitted BPE is not a
  pytree and stays closed over (`codec_args == ()`). A compiled executable from `lower(...)`
  takes `(state, batch, rng, *codec_args)`.
  """
  jitted: Callable
  codec_args: tuple

  def __call__(self, state, batch, rng):
    return self.jitted(state, batch, rng, *self.codec_args)

  def lower(self, state, batch, rng):
    return self.jitted.lower(state, batch, rng, *self.codec_args)


def make_train_step(apply_fn: ApplyFn, tokenizer: ActionTokenizer, cfg: ObjectiveConfig,
                    schedule: optax.Schedule | None = None, codec_sharding=None, **jit_kwargs) -> BoundStep:
  """`train_step` jitted with the state donated (extra kwargs go to `jax.jit`), the codec an
  argument of the program where it can be (`BoundStep`), placed once with `codec_sharding`
  (e.g. the mesh's replicated sharding) rather than sent from the host at every step."""
  leaves = jax.tree_util.tree_leaves(tokenizer)
  if leaves and all(isinstance(x, (np.ndarray, jax.Array)) for x in leaves):
    if codec_sharding is not None:
      tokenizer = jax.device_put(tokenizer, codec_sharding)
    fn = lambda state, batch, rng, tok: train_step(state, batch, rng, apply_fn=apply_fn, tokenizer=tok, cfg=cfg,
                                                   schedule=schedule)
    return BoundStep(jax.jit(fn, donate_argnums=(0,), **jit_kwargs), (tokenizer,))
  fn = lambda state, batch, rng: train_step(state, batch, rng, apply_fn=apply_fn,
                                           tokenizer=tokenizer, cfg=cfg, schedule=schedule)
  return BoundStep(jax.jit(fn, donate_argnums=(0,), **jit_kwargs), ())


def vla_apply_fn(model) -> ApplyFn:
  """Adapts a `models.vla.VLA` module to the `apply_fn` signature above (the
  attention mask is the one `model.config.attention` names); `with_target=True` also returns the
  target head's [B, 3] (`VLA.action_and_target`)."""
  from ddvla_jax.models import vla as vla_lib

  def apply(params, batch, action_inputs, time=None, with_target=False):
    return model.apply({"params": params}, batch["images"], batch["view_valid"], batch["proprio"],
                       batch["prompt_ids"], batch["prompt_valid"], action_inputs, time=time,
                       method=vla_lib.VLA.action_and_target if with_target else None)
  return apply
