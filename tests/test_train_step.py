"""Masked-CE train step: learning on a synthetic task, loss semantics, objectives."""
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ddvla_jax import decoding, train_step as ts
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.tokenizer import ActionTokenizer

NUM_TASKS, PROMPT, H = 8, 4, 2


def _task(seed=0):
  """Actions are a deterministic function of the prompt (8 prompts)."""
  rng = np.random.default_rng(seed)
  prompts = rng.integers(3, 500, size=(NUM_TASKS, PROMPT)).astype(np.int32)
  actions = rng.uniform(-0.9, 0.9, size=(NUM_TASKS, H, 7)).astype(np.float32)
  actions[..., 6] = np.where(rng.uniform(size=(NUM_TASKS, H)) < 0.5, -1.0, 1.0)
  return prompts, actions


@functools.lru_cache(maxsize=None)
def _init(cfg):
  """The key-0 init of `cfg`, once per config for the module (each init runs the network)."""
  return jax.jit(lambda r: nn.unbox(vla_lib.init_params(cfg, r)))(jax.random.key(0))


def _setup(objective="diffusion", lr=3e-3, steps=200, attention="prefix_causal_actions_bidirectional",
           target_loss_weight=0.0):
  cfg = vla_lib.VLAConfig(llm=llama_lib.LlamaConfig.tiny(), vision=(), num_views=1, proprio_dim=0,
                          horizon=H, max_prompt_len=PROMPT,
                          attention=ts.model_attention(objective, attention), target_head=target_loss_weight > 0)
  model = vla_lib.VLA(cfg)
  params = jax.tree_util.tree_map(jnp.array, _init(cfg))  # fresh buffers: the step donates its state
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  ocfg = ts.ObjectiveConfig(objective=objective, target_loss_weight=target_loss_weight)
  opt = ts.OptimizerConfig(learning_rate=lr, warmup_steps=20, total_steps=steps, b2=0.99)
  state = ts.TrainState.create(params, ts.make_optimizer(opt))
  step = ts.make_train_step(ts.vla_apply_fn(model), tok, ocfg, ts.lr_schedule(opt))
  return cfg, model, tok, state, step


def _batch(prompts, actions, idx):
  b = len(idx)
  return {"images": jnp.zeros((b, 1, 1, 1, 3), jnp.uint8), "view_valid": jnp.ones((b, 1), bool),
          "proprio": jnp.zeros((b, 1)), "prompt_ids": jnp.asarray(prompts[idx]),
          "prompt_valid": jnp.ones((b, PROMPT), bool), "actions": jnp.asarray(actions[idx])}


def _train(objective, steps=200):
  prompts, actions = _task()
  cfg, model, tok, state, step = _setup(objective, steps=steps)
  rng = np.random.default_rng(1)
  history = []
  for i in range(steps):
    idx = rng.integers(0, NUM_TASKS, size=32)
    state, m = step(state, _batch(prompts, actions, idx), jax.random.key(i))
    history.append({k: float(v) for k, v in m.items()})
  return cfg, model, tok, state, history, prompts, actions


def test_diffusion_objective_learns_and_decodes_targets():
  cfg, model, tok, state, hist, prompts, actions = _train("diffusion")
  assert hist[-1]["loss"] < hist[0]["loss"] * 0.2
  assert np.mean([h["masked_token_accuracy"] for h in hist[-20:]]) > 0.9
  assert 0 < hist[-1]["lr"] <= 3e-3 and np.isfinite(hist[-1]["grad_norm"])
  batch = _batch(prompts, actions, np.arange(NUM_TASKS))
  target = tok.tokenize_chunk(batch["actions"])
  inputs = (batch["images"], batch["view_valid"], batch["proprio"], batch["prompt_ids"], batch["prompt_valid"])
  st = model.apply({"params": state.params}, *inputs, method=vla_lib.VLA.prefix)
  logits_fn = lambda t: model.apply({"params": state.params}, st, t, method=vla_lib.VLA.actions)[0]
  out, trace = jax.jit(lambda r: decoding.decode(logits_fn, r, batch_size=NUM_TASKS, length=cfg.action_len,
                                                 num_classes=256, config=decoding.DecodeConfig(tau0=0.0)))(
      jax.random.key(0))
  assert np.mean(np.asarray(out) == np.asarray(target)) > 0.97
  # Decoded tokens map back to the target actions within a bin.
  np.testing.assert_allclose(np.asarray(tok.detokenize_chunk(out)), actions, atol=0.05)


def test_ar_objective_learns():
  _, _, _, _, hist, _, _ = _train("ar", steps=100)
  assert hist[-1]["loss"] < hist[0]["loss"] * 0.3


def test_parallel_objective_masks_everything():
  prompts, actions = _task()
  _, _, _, state, step = _setup("parallel", steps=5)
  _, m = step(state, _batch(prompts, actions, np.arange(8)), jax.random.key(0))
  assert float(m["mask_ratio"]) == 1.0


def test_loss_ignores_unmasked_targets_and_only_reads_action_logits():
  rng = jax.random.key(0)
  logits = jax.random.normal(rng, (2, 14, 256))
  targets = jax.random.randint(jax.random.key(1), (2, 14), 0, 256)
  loss_mask = jnp.arange(14)[None].repeat(2, 0) < 5
  base, _ = ts.masked_cross_entropy(logits, targets, loss_mask)
  changed_targets = jnp.where(loss_mask, targets, (targets + 7) % 256)
  again, _ = ts.masked_cross_entropy(logits, changed_targets, loss_mask)
  assert float(base) == float(again)
  changed_logits = jnp.where(loss_mask[..., None], logits, 0.0)
  assert float(ts.masked_cross_entropy(changed_logits, targets, loss_mask)[0]) == float(base)
  # A masked target changes the loss.
  assert float(ts.masked_cross_entropy(logits, (targets + 1) % 256, loss_mask)[0]) != float(base)


def test_loss_does_not_depend_on_prefix_labels_or_future_actions():
  """Prefix tokens carry no labels; with the per-segment mask, prefix hidden
  states never see the actions (so changing actions leaves prefix outputs alone)."""
  cfg, model, tok, state, _ = _setup("diffusion", steps=1)
  prompts, actions = _task()
  batch = _batch(prompts, actions, np.arange(2))
  inputs = (batch["images"], batch["view_valid"], batch["proprio"], batch["prompt_ids"], batch["prompt_valid"])
  st1 = model.apply({"params": state.params}, *inputs, method=vla_lib.VLA.prefix)
  logits = model.apply({"params": state.params}, *inputs, jnp.full((2, cfg.action_len), 256))
  assert logits.shape == (2, cfg.action_len, 256)  # only action positions produce logits
  lg1, _ = model.apply({"params": state.params}, st1, jnp.full((2, cfg.action_len), 256), method=vla_lib.VLA.actions)
  np.testing.assert_allclose(np.asarray(lg1), np.asarray(logits), atol=1e-5)


def test_unmasked_loss_weight_and_bad_config():
  with pytest.raises(ValueError, match="objective='bert'"):
    ts.ObjectiveConfig(objective="bert")
  with pytest.raises(ValueError, match="unmasked_loss_weight"):
    ts.ObjectiveConfig(unmasked_loss_weight=-1)
  prompts, actions = _task()
  cfg, model, tok, state, _ = _setup()
  batch = _batch(prompts, actions, np.arange(4))
  apply = ts.vla_apply_fn(model)
  l0, _ = ts.loss_fn(state.params, apply, batch, jax.random.key(0), tok, ts.ObjectiveConfig())
  l1, m1 = ts.loss_fn(state.params, apply, batch, jax.random.key(0), tok,
                      ts.ObjectiveConfig(unmasked_loss_weight=0.5))
  assert float(l1) > float(l0) and float(m1["loss"]) == pytest.approx(float(l0))


def test_training_uses_the_model_configs_attention():
  """The model config owns the attention mode: a full_bidirectional model
  trains with that mask (the step once always used the objective's mask)."""
  prompts, actions = _task()
  cfg, model, tok, state, _ = _setup(steps=1)
  full = vla_lib.VLA(cfg.replace(attention="full_bidirectional"))
  batch = _batch(prompts, actions, np.arange(4))
  rng, ocfg = jax.random.key(0), ts.ObjectiveConfig()
  l_default, _ = ts.loss_fn(state.params, ts.vla_apply_fn(model), batch, rng, tok, ocfg)
  l_full, _ = ts.loss_fn(state.params, ts.vla_apply_fn(full), batch, rng, tok, ocfg)
  assert float(l_full) != pytest.approx(float(l_default), rel=1e-6)
  # The AR objective alone switches to causal, and refuses a contradicting mode.
  assert ts.model_attention("ar", "prefix_causal_actions_bidirectional") == "causal"
  assert ts.model_attention("diffusion", "full_bidirectional") == "full_bidirectional"
  with pytest.raises(ValueError, match="full_bidirectional"):
    ts.model_attention("ar", "full_bidirectional")


def test_ema_params_follow_the_warmed_up_recurrence_and_are_absent_when_off():
  """ema_{t+1} = d_t ema_t + (1 - d_t) params_{t+1}, d_t = min(decay, (1 + t) / (10 + t)); the
  trained params are those of a run without EMA (the EMA only watches). A one-table model
  (logits = a row per input token) keeps the compiles short; the step is the shipped one."""
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  apply_fn = lambda params, batch, inputs, time=None: jnp.take(params["table"], inputs, axis=0)  # [B, L, K]
  params = {"table": jax.random.normal(jax.random.key(0), (tok.mask_id + 1, 256)) * 0.1}
  opt = ts.OptimizerConfig(learning_rate=1e-2, warmup_steps=1, total_steps=20)
  step = ts.make_train_step(apply_fn, tok, ts.ObjectiveConfig())
  state = ts.TrainState.create({"table": jnp.array(params["table"])},
                               ts.make_optimizer(opt))
  ema_state = ts.TrainState.create({"table": jnp.array(params["table"])}, ts.make_optimizer(opt), ema_decay=0.5)
  assert state.ema_params is None
  np.testing.assert_array_equal(ema_state.ema_params["table"], params["table"])
  ref = np.asarray(params["table"])
  actions = np.random.default_rng(0).uniform(-1, 1, (4, H, 7)).astype(np.float32)
  for i in range(12):
    batch = {"actions": jnp.asarray(actions)}
    state, _ = step(state, batch, jax.random.key(i))
    ema_state, _ = step(ema_state, batch, jax.random.key(i))
    d = min(0.5, (1 + i) / (10 + i))  # the warm-up for the first 8 steps, then the decay itself
    ref = d * ref + (1 - d) * np.asarray(state.params["table"])
  assert state.ema_params is None
  np.testing.assert_array_equal(np.asarray(state.params["table"]), np.asarray(ema_state.params["table"]))
  np.testing.assert_allclose(np.asarray(ema_state.ema_params["table"]), ref, rtol=1e-5, atol=1e-6)
  assert not np.allclose(ref, np.asarray(state.params["table"]))  # the EMA lags the params
  assert float(ts.ema_rate(0.999, 0)) == pytest.approx(0.1) and float(ts.ema_rate(0.999, 10 ** 6)) == pytest.approx(0.999)


def test_the_compiled_step_does_not_depend_on_the_action_statistics():
  """The K-bin codec is an argument of the train step's program, not constants in it: two demo sets
  with other q01/q99 lower to the same program (a compile cache made on one serves the other), and
  the step computes what its codec says (other bounds, other targets, another loss)."""
  cfg, model, tok, state, _ = _setup()
  prompts, actions = _task()
  batch = _batch(prompts, actions, np.arange(NUM_TASKS))
  other = ActionTokenizer.from_stats(-2 * np.ones(7), 0.5 * np.ones(7))
  schedule = ts.lr_schedule(ts.OptimizerConfig(learning_rate=3e-3, warmup_steps=20, total_steps=200))
  make = lambda codec: ts.make_train_step(ts.vla_apply_fn(model), codec, ts.ObjectiveConfig(), schedule)
  step_a, step_b = make(tok), make(other)
  assert step_a.codec_args == (tok,) and step_b.codec_args == (other,)
  rng = jax.random.key(0)
  assert step_a.lower(state, batch, rng).as_text() == step_b.lower(state, batch, rng).as_text()
  fresh = lambda: jax.tree_util.tree_map(jnp.array, state)  # the step donates its state
  loss = lambda step: float(step(fresh(), batch, rng)[1]["loss"])
  assert loss(step_a) == loss(make(tok)) != loss(step_b)


def test_labels_after_injected_noise_neither_supervise_nor_condition_the_diffusion_head():
  """`action_label_mask` False (a label after a DART push): changing those actions changes
  neither the loss nor the logits of the valid positions, since they are dropped from the loss
  and kept masked in the inputs; with the mask all True the same change moves the loss."""
  cfg, model, tok, state, _ = _setup("diffusion", steps=1)
  prompts, actions = _task()
  batch = _batch(prompts, actions, np.arange(8))
  label = jnp.asarray(np.array([[True, False]] * 8))                    # [B, H=2]: step 1 follows a push
  moved = actions.copy()
  moved[:, 1, :6] = -moved[:, 1, :6]
  apply_fn, ocfg = ts.vla_apply_fn(model), ts.ObjectiveConfig(objective="diffusion")
  loss = lambda b: float(ts.loss_fn(state.params, apply_fn, b, jax.random.key(3), tok, ocfg)[0])
  masked = dict(batch, action_label_mask=label)
  masked_moved = dict(_batch(prompts, moved, np.arange(8)), action_label_mask=label)
  assert loss(masked) == pytest.approx(loss(masked_moved), rel=1e-6)
  every = jnp.ones_like(label)
  assert abs(loss(dict(batch, action_label_mask=every)) -
             loss(dict(_batch(prompts, moved, np.arange(8)), action_label_mask=every))) > 1e-3
  # All True is the same loss as no mask at all (clean demos train exactly as before).
  assert loss(dict(batch, action_label_mask=every)) == pytest.approx(loss(batch), rel=1e-6)


def _table_loss_setup(seed=0):
  """A one-table model (logits = a row per input token) and a batch whose non-binary actions lie
  inside their bins (a tenth of a bin or more from an edge) and whose gripper is -1 / +1."""
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  apply_fn = lambda params, batch, inputs, time=None: jnp.take(params["table"], inputs, axis=0)  # [B, L, K]
  params = {"table": jax.random.normal(jax.random.key(seed), (tok.mask_id + 1, 256)) * 2.0}
  rng = np.random.default_rng(seed)
  u = rng.integers(0, 256, (4, H, 7)) + rng.uniform(0.1, 0.9, (4, H, 7))
  actions = (u / 128.0 - 1.0).astype(np.float32)
  actions[..., 6] = rng.choice([-1.0, 1.0], (4, H))
  return tok, apply_fn, params, {"actions": jnp.asarray(actions)}


def test_label_sigma_zero_is_the_integer_label_cross_entropy():
  tok, apply_fn, params, batch = _table_loss_setup()
  rng = jax.random.key(3)
  for ocfg in (ts.ObjectiveConfig(), ts.ObjectiveConfig(objective="ar")):
    loss, m = ts.loss_fn(params, apply_fn, batch, rng, tok, ocfg)
    tokens = tok.tokenize_chunk(batch["actions"])
    inputs, mask = ts.make_action_inputs(ocfg, tokens, rng, tok.mask_id)
    ce = optax.softmax_cross_entropy_with_integer_labels(apply_fn(params, batch, inputs), tokens)
    w = mask.astype(jnp.float32)
    assert float(loss) == float((ce * w).sum() / jnp.maximum(w.sum(), 1.0)) == float(m["loss"])


def test_label_sigma_soft_loss_tends_to_one_hot_and_weights_the_unmasked_term_alike():
  tok, apply_fn, params, batch = _table_loss_setup()
  rng = jax.random.key(3)
  hard, mh = ts.loss_fn(params, apply_fn, batch, rng, tok, ts.ObjectiveConfig())
  sharp, ms = ts.loss_fn(params, apply_fn, batch, rng, tok, ts.ObjectiveConfig(label_sigma=1e-3))
  assert float(sharp) == pytest.approx(float(hard), abs=1e-5)
  assert float(ms["masked_token_accuracy"]) == float(mh["masked_token_accuracy"])
  # sigma = 2: -sum_k p_k log softmax_k on the masked positions, and the unmasked term on the same targets.
  ocfg = ts.ObjectiveConfig(label_sigma=2.0, unmasked_loss_weight=0.5)
  total, m = ts.loss_fn(params, apply_fn, batch, rng, tok, ocfg)
  tokens = tok.tokenize_chunk(batch["actions"])
  inputs, mask = ts.make_action_inputs(ocfg, tokens, rng, tok.mask_id)
  logp = np.asarray(jax.nn.log_softmax(apply_fn(params, batch, inputs)))
  p = np.asarray(tok.soft_targets(batch["actions"], 2.0))
  ce = -(p * logp).sum(-1)
  mask = np.asarray(mask)
  assert float(m["loss"]) == pytest.approx(ce[mask].mean(), rel=1e-5)
  assert float(total) == pytest.approx(ce[mask].mean() + 0.5 * ce[~mask].mean(), rel=1e-5)
  assert abs(float(m["loss"]) - float(hard)) > 0.1


def test_label_sigma_needs_k_bin_targets():
  with pytest.raises(ValueError, match="label_sigma must be >= 0"):
    ts.ObjectiveConfig(label_sigma=-1.0)
  for objective in ("fast", "flow"):
    with pytest.raises(ValueError, match=f"label_sigma=2.0 .*objective='{objective}'"):
      ts.ObjectiveConfig(objective=objective, label_sigma=2.0)
    ts.ObjectiveConfig(objective=objective)
  for objective in ("diffusion", "parallel", "ar"):
    ts.ObjectiveConfig(objective=objective, label_sigma=2.0)


def test_target_loss_learns_where_the_prompt_says_and_skips_samples_without_a_grasp():
  """A target head trained on a target that the prompt alone decides (each task its own x, y, z) fits
  it; samples marked target_valid=False carry a huge target that would dominate the loss if counted.
  Off by default: no target metrics, no head."""
  prompts, actions = _task()
  targets = np.random.default_rng(2).uniform(-1, 1, size=(NUM_TASKS, 3)).astype(np.float32)
  valid = np.arange(NUM_TASKS) % 4 != 3
  targets[~valid] = 1e3
  cfg, model, tok, state, step = _setup(steps=150, target_loss_weight=1.0)
  assert "target_out" in state.params
  rng = np.random.default_rng(1)
  hist = []
  for i in range(150):
    idx = rng.integers(0, NUM_TASKS, size=32)
    batch = dict(_batch(prompts, actions, idx), target=jnp.asarray(targets[idx]), target_valid=jnp.asarray(valid[idx]))
    state, m = step(state, batch, jax.random.key(i))
    hist.append({k: float(v) for k, v in m.items()})
  first, last = np.mean([h["target_loss"] for h in hist[:5]]), np.mean([h["target_loss"] for h in hist[-10:]])
  assert first > 0.3 and last < 0.1 * first, (first, last)
  assert 0.6 < np.mean([h["target_valid"] for h in hist]) < 0.9      # 6 of 8 tasks have a grasp
  _, _, _, state0, step0 = _setup(steps=5)
  _, m0 = step0(state0, _batch(prompts, actions, np.arange(8)), jax.random.key(0))
  assert "target_loss" not in m0 and "target_out" not in state0.params
  with pytest.raises(ValueError, match="target_loss_weight"):
    ts.ObjectiveConfig(target_loss_weight=-1.0)


def test_the_target_head_reads_the_prompts_last_token_and_never_the_action_block():
  cfg, model, _, state, _ = _setup(target_loss_weight=1.0)
  prompts, _ = _task()
  b = 4
  ids = jnp.asarray(prompts[:b])
  valid = jnp.asarray(np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0]], bool))
  acts = jax.random.randint(jax.random.key(0), (b, cfg.action_len), 0, 257)
  base = (jnp.zeros((b, 1, 1, 1, 3), jnp.uint8), jnp.ones((b, 1), bool), jnp.zeros((b, 1)))
  run = lambda i, v, a: model.apply({"params": state.params}, *base, i, v, a, method=vla_lib.VLA.action_and_target)
  logits, target = run(ids, valid, acts)
  assert target.shape == (b, 3) and target.dtype == jnp.float32
  # The same pass's action logits are __call__'s.
  np.testing.assert_allclose(np.asarray(logits), np.asarray(model.apply({"params": state.params}, *base, ids, valid, acts)),
                             rtol=1e-5, atol=1e-5)
  # Other action tokens, other ids in the padded prompt slots: the same target.
  _, t2 = run(jnp.where(valid, ids, 7), valid, (acts + 5) % 257)
  np.testing.assert_allclose(np.asarray(t2), np.asarray(target), rtol=1e-5, atol=1e-6)
  # Another last valid token: another target, row by row.
  last = valid.sum(1) - 1
  changed = ids.at[jnp.arange(b), last].set((ids[jnp.arange(b), last] + 11) % 500)
  _, t3 = run(changed, valid, acts)
  assert np.all(np.abs(np.asarray(t3) - np.asarray(target)).max(1) > 1e-4)
