"""Training entry point.

    python -m ddvla_jax.train --config=configs/mjx.py[:PRESET] --workdir=DIR [--config.x=y ...]

Runs the same way on one CPU, one GPU, a multi-GPU host or a multi-host pod
(`jax.distributed.initialize()` is called when launched as several
processes; see launch/). The workdir is self-contained: meta/ holds the
config, model config, tokenizers and normalization stats, checkpoints/ the
orbax steps; a rerun with the same workdir resumes from the latest complete
checkpoint (params, optimizer state, step, data-iterator position), and
`python -m ddvla_jax.eval --workdir=DIR` needs nothing else.

A resume first checks that the workdir is this run's (dataset fingerprint,
norm stats, tokenizers, model config) and writes nothing to meta/; a
checkpoint that does not restore stops the run naming it and the other
complete steps (`--step=N` picks one, `--fallback` takes the newest that
restores); no step is saved unless its params are finite. Errors a user can
fix exit 2 with one line, a run stopped by the NaN guard exits 3
(docs/reliability.md).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from typing import Any, Dict, Optional

from absl import app, flags, logging
from ml_collections import config_flags

import ddvla_jax  # noqa: F401  (XLA flag fix-ups before jax starts)
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from ddvla_jax import checkpoints, compile_cache, decoding, fileio, sharding, text, train_step as ts
from ddvla_jax.data import stats as data_stats
from ddvla_jax.data.spec import ACTION_DIM, STATE_DIM
from ddvla_jax.models import vit as vit_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.policy_spec import PolicySpec, codec_for_objective
from ddvla_jax.tokenizer import ActionTokenizer, ContinuousActions, codec_from_dict

_CONFIG = config_flags.DEFINE_config_file("config", None, "Training config file (configs/mjx.py[:PRESET] or configs/libero.py[:PRESET]).",
                                          lock_config=True)


def _shared_flag(define, name, *args, **kwargs):
  """`define(name, ...)`, or the flag of that name another CLI module already defined (eval has
  --workdir and --step of the same types): importing both in one process (the test suite) must
  not raise DuplicateFlagError."""
  if name in flags.FLAGS:
    return flags.FlagHolder(flags.FLAGS, flags.FLAGS[name])
  return define(name, *args, **kwargs)


_WORKDIR = _shared_flag(flags.DEFINE_string, "workdir", None, "Directory for checkpoints, metadata and TensorBoard logs.")
_STEP = _shared_flag(flags.DEFINE_integer, "step", None, "Resume from this complete checkpoint step instead of the "
                     "latest (later steps are moved to WORKDIR/checkpoints_discarded/).")
_FALLBACK = flags.DEFINE_bool("fallback", False, "If the latest checkpoint does not restore, resume from the newest "
                              "one that does (the failing ones are moved to WORKDIR/checkpoints_discarded/).")


class TrainingError(RuntimeError):
  """A run that cannot start or must stop, with the reason."""


class Diverged(TrainingError):
  """The NaN guard stopped the run (exit 3): nothing non-finite was saved."""


# ---------------------------------------------------------------------- data

def _demo_seed(cfg) -> int:
  """MJX demo init-state seed (data.demo_seed, default 1), never the seed-0
  tables the evaluation uses, so a policy is never scored on its own demos."""
  seed = int(cfg.data.get("demo_seed", 1))
  if seed == 0:
    raise TrainingError("data.demo_seed=0 would train on the evaluation init states; use another seed")
  return seed


def _mjx_dataset_name(cfg) -> str:
  return "ddvla_mjx_" + cfg.data.suite.replace(",", "_")


def _demo_noise(cfg) -> tuple[float, int]:
  """(data.action_noise, data.noise_burst), default (0, 0): clean demos; refused before any demo is
  made when the std is outside [0, 1] or the burst not a whole number of steps in [0, 100]."""
  noise = float(cfg.data.get("action_noise", 0.0))
  if not 0.0 <= noise <= 1.0:
    raise TrainingError(f"data.action_noise={noise}: the std of the demos' executed-action noise must be in [0, 1]")
  from ddvla_jax.envs.expert import check_noise_burst
  try:
    return noise, check_noise_burst(cfg.data.get("noise_burst", 0), "data.noise_burst")
  except ValueError as e:
    raise TrainingError(str(e)) from e


def _mjx_demo_dir(cfg, demo_seed: int, suite: Optional[str] = None) -> str:
  """The demo cache of `suite` (default: the config's whole data.suite spec) under data.cache_dir."""
  root = cfg.data.cache_dir or os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")),
                                            "ddvla_jax", "mjx_demos")
  noise, burst = _demo_noise(cfg)
  suite = cfg.data.suite if suite is None else suite
  return os.path.join(root, f"{suite.replace(',', '_')}_ep{cfg.data.episodes_per_task}_px{cfg.data.render_size}"
                            f"_s{demo_seed}" + (f"_an{noise:g}" if noise else "") + (f"_b{burst}" if noise and burst else ""))


def _demo_cache_dirs(cfg, demo_seed: int) -> list:
  """Where the config's MJX demos are cached: one `_npz` folder per suite of data.suite for in-memory
  runs, in the spec's order, else the one RLDS dataset folder of the whole spec."""
  if cfg.data.get("in_memory", False):
    from ddvla_jax.envs import generate
    return [_mjx_demo_dir(cfg, demo_seed, name) + "_npz" for name in generate.suite_names(cfg.data.suite)]
  return [_mjx_demo_dir(cfg, demo_seed)]


def resolve_data(cfg):
  """Dataset directory (or, with data.in_memory, a list of episodes) for the config.

  MJX demos are generated once and cached on disk as an RLDS dataset; with
  `data.in_memory=True` they are held in host memory instead and cached as raw
  `.npz` arrays beside it (GPU runs on machines without tensorflow-datasets).
  """
  if cfg.data.source == "rlds":
    if not cfg.data.rlds_dir:
      raise TrainingError("data.source='rlds' needs --config.data.rlds_dir=/path/to/<dataset>/<version>")
    if not os.path.exists(cfg.data.rlds_dir):
      raise TrainingError(f"data.rlds_dir={cfg.data.rlds_dir!r} does not exist")
    return cfg.data.rlds_dir
  if cfg.data.source != "mjx":
    raise TrainingError(f"data.source={cfg.data.source!r} is not one of ('mjx', 'rlds')")
  from ddvla_jax.envs import generate  # the env package is only needed for MJX data
  try:
    generate.suite_names(cfg.data.suite)
  except ValueError as e:
    raise TrainingError(f"data.suite={cfg.data.suite!r}: {e}") from e
  demo_seed = _demo_seed(cfg)
  noise, burst = _demo_noise(cfg)
  if noise and burst and not cfg.data.get("in_memory", False):
    raise TrainingError("data.noise_burst needs data.in_memory=True: the loss masks labels past a push by the "
                        "demos' per-step noise flags, which the RLDS layout has no field for")
  gen = lambda suite=cfg.data.suite: generate.generate_episodes(
      suite, cfg.data.episodes_per_task, demo_seed, cfg.data.render_size, progress=jax.process_index() == 0,
      action_noise=noise, noise_burst=burst)
  out = _mjx_demo_dir(cfg, demo_seed)
  if cfg.data.get("in_memory", False):
    # Raw arrays on disk (no TFDS needed), so a resume reads the demos its first start made.
    if jax.process_count() > 1:
      return gen()  # each host makes its own (check_hosts_agree refuses copies that differ); no cache
    # One cache per suite, concatenated in the spec's order (the list `gen()` makes: each suite's demos
    # come from its own env and seeds): a joint run's 2000 demos take longer than one 10-minute GPU
    # job, and a job cut mid-way keeps the suites it finished for the next one on the same machine.
    return [ep for name, cache in zip(generate.suite_names(cfg.data.suite), _demo_cache_dirs(cfg, demo_seed))
            for ep in generate.cached_episodes(cache, lambda name=name: gen(name))]
  done = os.path.join(out, "COMPLETE")
  # A complete cache is never written again: no lock to read it (it may be on a read-only volume).
  if jax.process_index() == 0 and os.path.exists(done):
    generate.warn_if_stale(out)
  elif jax.process_index() == 0:
    with fileio.exclusive(out + ".lock"):  # another run making the same demos: wait, then read them
      if not os.path.exists(done):
        from ddvla_jax.data import rlds
        logging.info("generating MJX demos for suite %r into %s (once; cached)", cfg.data.suite, out)
        info = generate.generator_info()
        rlds.write_episodes(out, gen(), name=_mjx_dataset_name(cfg), image_size=cfg.data.render_size,
                            overwrite=True)
        generate.write_generator_info(out, info)
        with open(done, "w") as f:
          f.write("ok\n")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("mjx_demos")
  return os.path.join(out, _mjx_dataset_name(cfg), "1.0.0")


def check_hosts_agree(fingerprint: str, cfg) -> None:
  """Every host must train on the same demos: each derives the norm statistics and tokenizer
  bounds from its own copy, so copies that differ would train on silently different
  normalizations. `fingerprint` is `checkpoints.data_fingerprint`'s 16 hex digits."""
  if jax.process_count() == 1:
    return
  from jax.experimental import multihost_utils
  mine = np.frombuffer(bytes.fromhex(fingerprint), np.uint32)  # (2,)
  every = np.asarray(multihost_utils.process_allgather(mine)).reshape(jax.process_count(), -1)
  differ = [i for i in range(len(every)) if not np.array_equal(every[i], every[0])]
  if differ:
    hint = (" (in-memory MJX demos are made on each host, and MJX on a GPU is not bitwise reproducible: "
            "write them once with data.in_memory=False to a filesystem all hosts share)"
            if cfg.data.source == "mjx" and cfg.data.get("in_memory", False) else "")
    raise TrainingError(f"the hosts' training data differ: process(es) {differ} read other episodes than "
                        f"process 0 (dataset fingerprint){hint}")


def _build_text_tokenizer(cfg, instructions):
  """The tokenizer a first start builds (on resume meta/text_tokenizer/ defines the ids and
  this one is only compared with it)."""
  if cfg.model.text_tokenizer == "builtin":
    return text.BuiltinTextTokenizer.build_for_prompts(list(instructions), template=cfg.model.prompt_template)
  if not cfg.model.text_tokenizer:
    raise TrainingError("model.text_tokenizer is empty: give 'builtin' or a local Hugging Face tokenizer dir")
  return text.HFTextTokenizer.from_directory(cfg.model.text_tokenizer)


PROMPT_HEADROOM = 8  # ids beyond the longest training prompt (paraphrases at eval), rounded up to a multiple of 8


def prompt_length(cfg, text_tokenizer, instructions) -> int:
  """`model.max_prompt_len`, or (0, the default) the longest templated training
  instruction plus headroom, so no training prompt is ever cut."""
  fixed = int(cfg.model.get("max_prompt_len", 0) or 0)
  longest = text.longest_prompt(text_tokenizer, instructions, cfg.model.prompt_template)
  if fixed:
    if fixed < longest:
      raise TrainingError(f"model.max_prompt_len={fixed} would cut the longest training prompt "
                          f"({longest} tokens); raise it or leave it 0 to derive it from the data")
    return fixed
  return int(math.ceil((longest + PROMPT_HEADROOM) / 8) * 8)


def build_action_codec(cfg, bins: ActionTokenizer, dataset, workdir: str, resuming: bool):
  """The action codec of the objective's head (policy_spec.HEADS) on the data's q01/q99 `bins`.
  FAST's BPE is fitted on every training chunk of `dataset` (a `pipeline.WindowDataset`) at the
  first start; on resume meta/action_tokenizer.json defines it (a refit need not give the same ids)."""
  kind = codec_for_objective(cfg.objective.objective)
  if kind == "bins":
    return bins
  if kind == "continuous":
    return ContinuousActions.of(bins)
  if resuming:
    return codec_from_dict(checkpoints.read_meta(workdir, "action_tokenizer.json"))
  from ddvla_jax.fast import FastTokenizer
  o = cfg.objective
  return FastTokenizer.fit(dataset.action_chunks(), bins, vocab_size=o.fast_vocab_size, scale=o.fast_scale,
                           max_len=o.fast_max_len)


def _resized_llm(llm, m):
  """The preset's LlamaConfig `llm` at `m.llm_width` x `m.llm_layers` (0: unchanged). The head
  size stays, and the heads, KV heads and FFN scale with the width, so that a wider `mini` is
  the same architecture with more channels rather than a different one."""
  width, layers = int(m.llm_width), int(m.llm_layers)
  if width < 0 or layers < 0:
    raise TrainingError(f"model.llm_width={width} / model.llm_layers={layers}: use a positive size, or 0 for the preset's")
  if not (width or layers):
    return llm
  if m.init_from:
    raise TrainingError("model.llm_width / model.llm_layers resize a randomly initialized LLM; "
                        f"model.init_from={m.init_from!r} brings its own shape")
  out = llm.replace(num_layers=layers or llm.num_layers)
  if width and width != llm.hidden_size:
    if width % llm.head_dim or (width // llm.head_dim) % (llm.num_heads // llm.num_kv_heads):
      raise TrainingError(f"model.llm_width={width} must be a multiple of the preset's head size "
                          f"{llm.head_dim} x its {llm.num_heads // llm.num_kv_heads} query heads per KV head")
    heads = width // llm.head_dim
    out = out.replace(hidden_size=width, num_heads=heads,
                      num_kv_heads=heads * llm.num_kv_heads // llm.num_heads, head_dim=llm.head_dim,
                      intermediate_size=int(round(llm.intermediate_size * width / llm.hidden_size / 8)) * 8)
  return out


def build_model_config(cfg, text_tokenizer, instructions, codec=None) -> vla_lib.VLAConfig:
  """The network shapes of this run: the preset, resized for the tokenizer's
  vocabulary and the data's prompts, with the attention mode the objective needs
  and the action block the head's `codec` fixes (its `model_fields`)."""
  m = cfg.model
  base = vla_lib.preset(m.preset)
  dtype = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}.get(m.dtype)
  if dtype is None:
    raise TrainingError(f"model.dtype={m.dtype!r} is not one of ('float32', 'bfloat16')")
  vocab = base.llm.vocab_size
  if text_tokenizer.vocab_size > vocab:
    if m.init_from:
      raise TrainingError(f"text tokenizer has {text_tokenizer.vocab_size} ids but the pretrained LLM only {vocab}")
    vocab = int(math.ceil(text_tokenizer.vocab_size / 64) * 64)
  llm = _resized_llm(base.llm, m).replace(vocab_size=vocab, dtype=dtype, remat=m.remat, scan_layers=m.scan_layers)
  stem = str(m.get("vision_stem", "patch"))
  if stem not in vit_lib.STEMS:
    raise TrainingError(f"model.vision_stem={stem!r} is not one of {vit_lib.STEMS}")
  if stem != "patch" and m.init_from:
    raise TrainingError(f"model.vision_stem={stem!r} has no pretrained weights; drop model.init_from or use 'patch'")
  patch = int(m.get("patch_size", 0))
  if patch < 0:
    raise TrainingError(f"model.patch_size={patch}: use a positive size, or 0 for the preset's")
  if patch and m.init_from and any(v.patch_size != patch for v in base.vision):
    raise TrainingError(f"model.patch_size={patch} changes the towers of a pretrained init; "
                        f"drop model.init_from={m.init_from!r} or the patch size")
  if patch and any(v.image_size % patch for v in base.vision):
    sizes = "/".join(sorted({str(v.image_size) for v in base.vision}))
    raise TrainingError(f"model.patch_size={patch} does not tile the towers' {sizes} px images")
  try:
    vision = tuple(v.replace(dtype=m.dtype, remat=m.remat, stem=stem, patch_size=patch or v.patch_size)
                   for v in base.vision)
  except ValueError as e:  # e.g. a conv stem on a patch size that is not a power of 2
    raise TrainingError(f"model.vision_stem={stem!r}: {e}") from None
  return base.replace(llm=llm, vision=vision, num_views=m.num_views, horizon=m.horizon,
                      proprio_dim=_proprio_dim(m, base.action_dim), prev_action=_prev_action(m),
                      film=m.film,
                      # the head the objective's target loss trains (off: no head, the config as before)
                      target_head=float(cfg.objective.get("target_loss_weight", 0.0)) > 0,
                      attention=ts.model_attention(cfg.objective.objective, m.attention),
                      max_prompt_len=prompt_length(cfg, text_tokenizer, instructions),
                      bos_id=base.bos_id if text_tokenizer.bos_id is None else int(text_tokenizer.bos_id),
                      **({} if codec is None else codec.model_fields()))


def _prev_action(m) -> bool:
  """`model.prev_action`, refused without the proprio token it rides on."""
  prev = bool(m.get("prev_action", False))
  if prev and not m.proprio:
    raise TrainingError("model.prev_action=True feeds the previous action through the proprio token; "
                        "it needs model.proprio=True")
  return prev


def _proprio_dim(m, action_dim: int) -> int:
  """The proprio token's input dims: the robot state's, plus the previous action's with prev_action."""
  prev = _prev_action(m)  # (refuses prev_action without the token first)
  return (STATE_DIM + (action_dim if prev else 0)) if m.proprio else 0


def _token_frequency(src, action_tok: ActionTokenizer) -> np.ndarray:
  """[D, K] training-set token frequencies of the K-bin tokenizer `action_tok`, for the
  decoding-order figure at eval."""
  from ddvla_jax import figures
  actions = np.concatenate([np.asarray(src.lowdim(i)["action"]) for i in range(len(src))])
  return figures.token_frequency(np.asarray(action_tok.encode(actions)), action_tok.num_bins)


def _tokenizer_diff(fresh, template: str, instructions):
  """callable(saved tokenizer) -> why it differs from `fresh` on this data, or None."""
  def diff(saved):
    if saved.vocab_size != fresh.vocab_size:
      return f"vocabulary of {saved.vocab_size} ids; this run's has {fresh.vocab_size}"
    for instr in instructions:
      prompt = text.format_prompt(instr, template)
      if saved.encode(prompt) != fresh.encode(prompt):
        return f"encodes the training prompt {instr!r} differently"
    return None
  return diff


def _device_batch(batch: Dict[str, np.ndarray], prompt_ids, prompt_valid, num_views: int,
                  codec, target: bool = False) -> Dict[str, np.ndarray]:
  """The pipeline's batch as the train step takes it (`train_startup.batch_spec`); `target`: with the
  grasp target and its mask (a model with the target head), else without (the step's inputs as before)."""
  idx = batch["instruction_ids"]
  b = idx.shape[0]
  images = batch["images"][:, :num_views]
  extra = {"target": batch["target"], "target_valid": batch["target_valid"]} if target else {}
  return {"images": images, "view_valid": np.ones((b, images.shape[1]), bool), "proprio": batch["proprio"],
          "prompt_ids": prompt_ids[idx], "prompt_valid": prompt_valid[idx], "actions": batch["actions"],
          "action_pad_mask": batch["action_pad_mask"], "action_label_mask": batch["action_label_mask"],
          **codec.host_targets(batch["actions"]), **extra}


# --------------------------------------------------------------------- train

def _config_dict(cfg) -> dict:
  return json.loads(cfg.to_json_best_effort()) if hasattr(cfg, "to_json_best_effort") else cfg.to_dict()


def _bounds_mode(cfg) -> str:
  """`data.action_bounds` (configs from before the key: "quantile"), refused unless a data.stats.ACTION_BOUNDS key."""
  bounds = cfg.data.get("action_bounds", "quantile")
  if bounds not in data_stats.ACTION_BOUNDS:
    raise TrainingError(f"data.action_bounds={bounds!r} is not one of {', '.join(data_stats.ACTION_BOUNDS)}")
  return bounds


def _check_config(cfg) -> None:
  for section in ("model", "objective", "decode", "optim", "data", "mesh", "train"):
    if section not in cfg:
      raise TrainingError(f"config lacks the {section!r} section (see configs/base.py)")
  _bounds_mode(cfg)
  if cfg.train.batch_size % jax.process_count():
    raise TrainingError(f"train.batch_size={cfg.train.batch_size} is not divisible by the "
                        f"{jax.process_count()} processes")


def _check_optimizer(cfg) -> None:
  """Refuses optimizer settings that would make the first update non-finite: the step runs in
  float32, where 1e39 is inf (and the warmup's 0 * inf is NaN), so check the float32 values."""
  o = cfg.optim
  for key in ("learning_rate", "end_lr_ratio", "weight_decay", "b1", "b2", "grad_clip"):
    v = o.get(key)
    if v is None:
      continue
    with np.errstate(over="ignore", invalid="ignore"):
      ok = bool(np.isfinite(np.float32(v))) and bool(np.isfinite(np.float32(v) * np.float32(o.learning_rate)))
    if not ok:
      raise TrainingError(f"optim.{key}={v!r} is not finite in float32 (the training precision); "
                          "give a finite value")
  if o.learning_rate < 0 or o.get("weight_decay", 0.0) < 0 or o.get("end_lr_ratio", 0.0) < 0:
    raise TrainingError(f"optim.learning_rate, weight_decay and end_lr_ratio must be >= 0; got "
                        f"{o.learning_rate}, {o.get('weight_decay')}, {o.get('end_lr_ratio')}")
  for key in ("b1", "b2"):
    if not 0.0 <= o[key] < 1.0:
      raise TrainingError(f"optim.{key}={o[key]} must be in [0, 1)")
  if o.grad_clip <= 0:
    raise TrainingError(f"optim.grad_clip={o.grad_clip} must be > 0")
  if not 0.0 <= o.get("ema_decay", 0.0) < 1.0:
    raise TrainingError(f"optim.ema_decay={o.ema_decay} must be in [0, 1) (0: no EMA)")
  if o.warmup_steps < 0 or o.total_steps < 1:
    raise TrainingError(f"optim.warmup_steps={o.warmup_steps} must be >= 0 and optim.total_steps="
                        f"{o.total_steps} >= 1")


def _prepare_workdir(workdir: str) -> None:
  """Fails with one line on a workdir that cannot hold a run, before any data is read."""
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise TrainingError(f"--workdir={workdir} is a file, not a directory")
  try:
    os.makedirs(workdir, exist_ok=True)
    # A probe write: os.access() says yes to root on a read-only mount or an immutable dir.
    with tempfile.NamedTemporaryFile(dir=workdir, prefix=".write_probe_"):
      pass
  except OSError as e:
    raise TrainingError(f"--workdir={workdir} is not writable ({e.strerror or e})") from e


def _trim_metrics(workdir: str, last_step: int) -> None:
  """Drops metrics.jsonl lines past the resumed step (logged by the killed run after its last
  checkpoint; the resumed run logs them again) and a torn last line, so a resumed run's history
  has every logged step once. Rewritten atomically, and only when something is dropped."""
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return
  with open(path) as f:
    lines = f.readlines()
  keep = []
  for line in lines:
    try:
      m = json.loads(line)
    except ValueError:
      continue  # a line cut by a kill; always past the last checkpoint (a step logs before it saves)
    if isinstance(m, dict) and int(m.get("step", 0)) <= last_step:
      keep.append(line if line.endswith("\n") else line + "\n")
  if keep != lines:
    checkpoints._atomic_write(path, "".join(keep))


@jax.jit
def _all_finite(params) -> jax.Array:
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(params)]))


def _params_finite(params) -> bool:
  # One jitted function for the run: a jit of a fresh lambda here recompiled at every save.
  return bool(_all_finite(params))


def _warn_if_too_big_for_cpu(cfg) -> None:
  if jax.default_backend() == "cpu" and cfg.model.preset in ("small", "openvla_7b") and jax.process_index() == 0:
    print(f"note: no accelerator found (jax backend 'cpu'); the {cfg.model.preset!r} config needs a GPU or TPU "
          f"to train in reasonable time. On a CPU use --config=configs/mjx.py:mini (the laptop recipe, "
          f"about an hour on 2 cores; see README) or :tiny (a smoke run).", file=sys.stderr, flush=True)


def train(cfg: ml_collections.ConfigDict, workdir: str, max_steps: Optional[int] = None,
          step: Optional[int] = None, fallback: bool = False) -> Dict[str, float]:
  """Trains (or resumes) and returns the last logged metrics.

  `max_steps` stops early after that global step (tests use it to emulate
  an interrupted run); the schedule still follows `train.steps`. `step`
  resumes from that checkpoint instead of the latest; `fallback` resumes
  from the newest one that restores (see the module docstring).
  """
  _check_config(cfg)
  _check_optimizer(cfg)
  clock = [("start", time.perf_counter())]  # start-up phases, reported once the first step is compiled
  workdir = os.path.abspath(workdir)
  _prepare_workdir(workdir)
  _warn_if_too_big_for_cpu(cfg)
  mesh = sharding.make_mesh(cfg.mesh.data, cfg.mesh.fsdp, cfg.mesh.tensor)
  n_batch_shards = mesh.shape["data"] * mesh.shape["fsdp"]
  if cfg.train.batch_size % n_batch_shards:
    raise TrainingError(f"train.batch_size={cfg.train.batch_size} is not divisible by the data x fsdp mesh "
                        f"size {n_batch_shards}")
  objective = ts.ObjectiveConfig(**cfg.objective.to_dict())
  decode_cfg = decoding.DecodeConfig.from_dict(cfg.decode.to_dict())
  opt_cfg = ts.OptimizerConfig(**{**cfg.optim.to_dict(), "total_steps": cfg.optim.total_steps})

  # Data and everything derived from it (stats, tokenizers, prompt table).
  early = _start_early_build(cfg, workdir, mesh, opt_cfg, objective)
  data_path = resolve_data(cfg)
  clock.append(("data", time.perf_counter()))
  from ddvla_jax.data import pipeline
  base_cfg = vla_lib.preset(cfg.model.preset)
  iterator = pipeline.make_iterator(
      data_path, horizon=cfg.model.horizon, batch_size=cfg.train.batch_size // jax.process_count(),
      image_size=base_cfg.image_size or None, filter_noops=cfg.data.filter_noops, seed=cfg.seed,
      num_workers=cfg.data.num_workers, prev_action=_prev_action(cfg.model))
  stats = iterator.stats
  bins = ActionTokenizer.from_stats(*data_stats.action_bounds(stats, _bounds_mode(cfg)),
                                    binary_dims=stats["action"].get("gripper_dims", (6,)))
  fresh_tok = _build_text_tokenizer(cfg, iterator.instructions)
  resuming = os.path.isdir(os.path.join(workdir, checkpoints.META_DIR))
  action_tok = build_action_codec(cfg, bins, iterator.dataset, workdir, resuming)
  # On resume the saved tokenizer defines the prompt ids (and is compared with the fresh one below).
  text_tok = checkpoints.load_text_tokenizer(workdir) if resuming else fresh_tok
  model_config = build_model_config(cfg, text_tok, iterator.instructions, action_tok)
  text.check_vocab(text_tok, model_config)
  # The iterator's own episode source: its low-dim data is already parsed (a new one re-reads every record).
  source = getattr(getattr(iterator, "dataset", None), "source", None) or pipeline.as_source(data_path)
  dataset = dict(checkpoints.data_fingerprint(source),
                 path=data_path if isinstance(data_path, str) else "(in memory)")
  check_hosts_agree(dataset["fingerprint"], cfg)
  if resuming:
    # The workdir's identity is checked before anything is written: a run on other data
    # must not redescribe the existing checkpoints (or train on with other statistics).
    diffs = checkpoints.identity_diff(workdir, {
        "dataset.json": {k: v for k, v in dataset.items() if k != "path"},
        "norm_stats.json": stats, "action_tokenizer.json": action_tok.to_dict(),
        "text_tokenizer": _tokenizer_diff(fresh_tok, cfg.model.prompt_template, iterator.instructions),
        "model_config.json": model_config.to_dict()})
    if diffs:
      hint = ""
      if cfg.data.source == "mjx" and any(d.startswith("the dataset") for d in diffs):
        hint = (f" (MJX demos made again on a GPU differ from the first set: keep "
                f"{', '.join(_demo_cache_dirs(cfg, _demo_seed(cfg)))} between the runs)")
      raise checkpoints.CheckpointError(
          f"workdir {workdir!r} belongs to another run: {'; '.join(diffs)} differ from this run's; nothing was "
          "changed. Resume it with its original data and config, or start a new run with another --workdir" + hint)
    if jax.process_index() == 0:
      changed = checkpoints._leaf_diff(checkpoints.read_meta(workdir, "config.json"),
                                       checkpoints._json_roundtrip(_config_dict(cfg)))
      if changed:
        print(f"note: resuming with config changes at {', '.join(changed[:8])}; meta/config.json keeps the "
              "first start's values (eval reads its decode/data settings)", file=sys.stderr, flush=True)
  prompt_ids, prompt_valid = text.encode_prompts(text_tok, iterator.instructions, model_config.max_prompt_len,
                                                 template=cfg.model.prompt_template, on_overflow="error")
  if jax.process_index() == 0 and not resuming:
    config_dict = _config_dict(cfg)
    # Once, whole (temp dir + rename): a kill here leaves no meta/ and the next start writes it.
    checkpoints.write_meta_dir(
        workdir, {"config.json": config_dict, "model_config.json": model_config.to_dict(),
                  "policy.json": PolicySpec.from_training(config_dict, model_config, action_tok, stats).to_dict(),
                  "action_tokenizer.json": action_tok.to_dict(), "norm_stats.json": stats,
                  "dataset.json": dataset,
                  "token_frequency.json": _token_frequency(source, bins).tolist()},
        text_tokenizer=text_tok)

  # Params, optimizer and their shardings (made during the demos when they could be: train_startup.py).
  clock.append(("stats, tokenizers, meta", time.perf_counter()))
  rng = jax.random.key(cfg.seed)
  built = early.take(model_config) if early is not None else None
  if built is None:
    state, state_sh = _build_state(cfg, model_config, mesh, opt_cfg)
    step_fn = _make_step(model_config, action_tok, objective, opt_cfg, state_sh)
  else:
    state, state_sh, step_fn = built
    step_fn = dataclasses.replace(step_fn, codec_args=(jax.device_put(action_tok, state_sh.step),))
  rep = state_sh.step
  params, opt_state, param_sh, opt_sh = state.params, state.opt_state, state_sh.params, state_sh.opt_state

  ckpt = checkpoints.Checkpointer(workdir, max_to_keep=cfg.train.keep, async_save=cfg.train.async_checkpoints)
  try:
    start = _restore(ckpt, step, fallback, checkpoints.abstract_like(params, param_sh),
                     checkpoints.abstract_like(opt_state, opt_sh))
    if start is not None:
      s, params, opt_state, extra = start
      iterator.set_state(extra["data"])  # hosts move in lockstep: one position serves all
      state = state.replace(step=jnp.asarray(extra["step"], jnp.int32), params=params, opt_state=opt_state)
      if state.ema_params is not None:
        if ckpt.has_ema(s):
          ema, _, _ = ckpt.restore(s, checkpoints.abstract_like(params, param_sh), item="ema_params")
        else:  # EMA switched on at resume: it starts from the restored params
          print(f"note: checkpoint step {s} has no EMA params; the EMA starts from its params", file=sys.stderr,
                flush=True)
          ema = ts.start_ema(params, param_sh)
        state = state.replace(ema_params=ema)
      logging.info("resumed from step %d", s)
  except BaseException:
    # The manager's clean-up of temporary paths runs in a thread: closed here, it cannot race the
    # interpreter's shutdown (a traceback under the one-line error of a refused --step).
    ckpt.close()
    raise
  step0 = int(state.step)
  clock.append(("train state" + (" + restore" if start is not None else ""), time.perf_counter()))
  if jax.process_index() == 0:
    _trim_metrics(workdir, step0)

  augment_fn = None
  if cfg.data.augment:
    from ddvla_jax.data.augment import augment
    augment_fn = jax.jit(lambda r, x: augment(r, x, crop_scale=cfg.data.crop_scale))

  writer = None
  if jax.process_index() == 0:
    from tensorboardX import SummaryWriter
    writer = SummaryWriter(os.path.join(workdir, "tb"))
  from tqdm import tqdm
  total = cfg.train.steps if max_steps is None else min(cfg.train.steps, max_steps)
  bar = tqdm(total=cfg.train.steps, initial=step0, desc="train", disable=jax.process_index() != 0,
             dynamic_ncols=True, mininterval=2.0)
  last = {}
  all_finite = jnp.ones((), bool)
  t_last, n_last = time.perf_counter(), step0

  def save(step):
    extra = {"step": step, "data": iterator.get_state(), "seed": cfg.seed}
    ckpt.save(step, state.params, state.opt_state, extra, force=True, ema_params=state.ema_params)

  try:
    for step in range(step0, total):
      host = _device_batch(next(iterator), prompt_ids, prompt_valid, model_config.num_views, action_tok,
                           target=model_config.target_head)
      batch = sharding.shard_batch(host, mesh)
      step_rng = jax.random.fold_in(rng, step)
      if augment_fn is not None:
        batch["images"] = augment_fn(jax.random.fold_in(step_rng, 1), batch["images"])
      state, metrics = step_fn(state, batch, step_rng)
      if step == step0 and jax.process_index() == 0:  # the call returns once compiled (it runs async)
        clock.append(("first step (compile)", time.perf_counter()))
        bar.write(_startup_line(clock), file=sys.stderr)
      all_finite = all_finite & jnp.isfinite(metrics["loss"]) & jnp.isfinite(metrics["grad_norm"])
      done = step + 1
      should_log = done % cfg.train.log_every == 0 or done == total
      should_save = done % cfg.train.save_every == 0 or done == total
      if should_log or should_save:
        if not bool(all_finite):
          raise Diverged(f"non-finite loss or gradient before step {done}; stopping. The last good "
                         f"checkpoint (step {ckpt.latest_step()}) in {ckpt.directory} is untouched.")
      if should_log:
        m = {k: float(v) for k, v in jax.device_get(metrics).items()}
        now = time.perf_counter()
        m["samples_per_s"] = (done - n_last) * cfg.train.batch_size / max(now - t_last, 1e-9)
        t_last, n_last = now, done
        m["step"] = done
        last = m
        if jax.process_index() == 0:  # appended as logged, so a killed run keeps its curve
          with open(os.path.join(workdir, "metrics.jsonl"), "a") as f:
            f.write(json.dumps(m) + "\n")
        if writer is not None:
          for k, v in m.items():
            if k != "step":
              writer.add_scalar(f"train/{k}", v, done)
        acc = {"acc": f"{m['masked_token_accuracy']:.3f}"} if "masked_token_accuracy" in m else {}  # token heads
        bar.set_postfix(loss=f"{m['loss']:.3f}", **acc, lr=f"{m['lr']:.2e}", sps=f"{m['samples_per_s']:.1f}")
      if should_save:
        # loss and grad norm come from the params before this update; the update itself is
        # checked here, so a non-finite step is never written (nor lets `keep` drop a good one).
        if not _params_finite(state.params):
          raise Diverged(f"the update of step {done} made the params non-finite; not saved. The last good "
                         f"checkpoint (step {ckpt.latest_step()}) in {ckpt.directory} is untouched.")
        save(done)
      bar.update(1)
  finally:
    bar.close()
    ckpt.close()
    iterator.close() if hasattr(iterator, "close") else None
    if writer is not None:
      writer.close()
  return last


def _build_state(cfg, model_config, mesh, opt_cfg):
  """(state, state shardings) of a first start: the random init of `cfg.seed` (or the
  `model.init_from` weights on it), `model.freeze_vision` applied (ts.create_train_state)."""
  rng = jax.random.key(cfg.seed)
  init_params = None
  if cfg.model.init_from:
    def init_params(abstract, param_sh):
      # Random init first (what the checkpoint lacks stays random), then the loaded weights.
      params = jax.device_get(ts.init_sharded_params(model_config, rng, param_sh))
      if cfg.model.init_from.endswith(".gguf"):  # a llama.cpp LLM (e.g. SmolLM2 for the smol preset)
        from ddvla_jax.weights import gguf
        loaded, report = gguf.load_vla_from_gguf(cfg.model.init_from, model_config, params)
      else:
        from ddvla_jax.weights import openvla
        loaded, report = openvla.load_openvla(cfg.model.init_from, model_config, params)
      logging.info("initialized from %s; not in the checkpoint (kept random): %s", cfg.model.init_from, report)
      return loaded
  trainable = None
  if cfg.model.freeze_vision:
    trainable = lambda p: {k: jax.tree_util.tree_map(lambda _: not k.startswith("tower_"), v) for k, v in p.items()}
  return ts.create_train_state(model_config, opt_cfg, mesh, rng, init_params=init_params, trainable=trainable)


def _make_step(model_config, codec, objective, opt_cfg, state_sh) -> ts.BoundStep:
  rep = state_sh.step
  return ts.make_train_step(ts.vla_apply_fn(vla_lib.VLA(model_config)), codec, objective, ts.lr_schedule(opt_cfg),
                            codec_sharding=rep, out_shardings=(state_sh, rep))


def _start_early_build(cfg, workdir: str, mesh, opt_cfg, objective):
  """The train state and the first step's compile in a thread while the MJX demos are made
  (train_startup.py), or None: only a first start (no meta/) that must generate its demos, with
  a codec that needs no data to shape it (not FAST) and no pretrained init; `train.build_during_demos`
  "auto" (the default) does it on accelerators only, where it saves ~130 s of a cold start
  (on a 2-core CPU both would share the same cores), "on" / "off" always / never."""
  mode = str(cfg.train.get("build_during_demos", "auto"))
  if mode not in ("auto", "on", "off"):
    raise TrainingError(f"train.build_during_demos={mode!r} is not one of ('auto', 'on', 'off')")
  if mode == "off" or (mode == "auto" and jax.default_backend() == "cpu"):
    return None
  if (cfg.data.source != "mjx" or cfg.model.init_from or jax.process_count() > 1
      or codec_for_objective(cfg.objective.objective) == "fast"
      or os.path.isdir(os.path.join(workdir, checkpoints.META_DIR))):
    return None
  # Both demo caches (RLDS, and the in-memory runs' npz) are trusted only with their COMPLETE marker.
  if all(os.path.exists(os.path.join(d, "COMPLETE")) for d in _demo_cache_dirs(cfg, _demo_seed(cfg))):
    return None  # cached demos: nothing to overlap
  from ddvla_jax import train_startup
  from ddvla_jax.envs import generate, tasks
  instructions = [t.instruction for s in generate.suite_names(cfg.data.suite) for t in tasks.get_suite(s).tasks]
  # Stand-in bounds: the codec's arrays are arguments of the step, so only their shapes matter.
  codec = build_action_codec(cfg, ActionTokenizer.from_stats(-np.ones(ACTION_DIM), np.ones(ACTION_DIM)), None,
                             workdir, False)
  model_config = build_model_config(cfg, _build_text_tokenizer(cfg, instructions), instructions, codec)

  def build():
    state, state_sh = _build_state(cfg, model_config, mesh, opt_cfg)
    step_fn = _make_step(model_config, codec, objective, opt_cfg, state_sh)
    spec = train_startup.batch_spec(cfg.train.batch_size, model_config, codec)
    step_fn.lower(state, train_startup.abstract_batch(spec, mesh), jax.random.key(0)).compile()
    return state, state_sh, step_fn
  return train_startup.EarlyBuild(model_config, build)


def _startup_line(clock) -> str:
  """'start-up 251 s: data 110.2 s, ... , first step (compile) 76.0 s' from (name, time) marks."""
  parts = [f"{name} {t - t_prev:.1f} s" for (_, t_prev), (name, t) in zip(clock, clock[1:])]
  return f"start-up {clock[-1][1] - clock[0][1]:.0f} s: " + ", ".join(parts)


def _restore(ckpt, step: Optional[int], fallback: bool, abstract_params, abstract_opt):
  """(step, params, opt_state, extra) of the checkpoint to resume from, or None for a fresh run.

  The latest complete step, or `step`; with `fallback` the newest one that restores. Steps after
  the one chosen are moved aside (not deleted), so the resumed run can save over their numbers.
  """
  steps = sorted(ckpt.all_steps())
  if step is not None and step not in steps:
    raise TrainingError(f"--step={step} is not among the complete checkpoints {steps} in {ckpt.directory}")
  candidates = [step] if step is not None else (steps[::-1] if fallback else steps[-1:])
  for s in candidates:
    try:
      params, opt_state, extra = ckpt.restore(s, abstract_params, abstract_opt)
      if not _params_finite(params):  # written before the guard existed
        others = [t for t in steps if t != s]
        raise checkpoints.CheckpointError(f"checkpoint step {s} holds non-finite params; other complete steps in "
                                          f"{ckpt.directory}: {others or 'none'}"
                                          + (" (choose one with --step=N)" if others else ""))
    except checkpoints.CheckpointError as e:
      if not fallback:
        raise TrainingError(f"{e}; or pass --fallback to resume from the newest step that restores (later "
                            "steps are moved to checkpoints_discarded/)") from e
      print(f"warning: {e}; trying an older step", file=sys.stderr, flush=True)
      continue
    later = [t for t in steps if t > s]
    if later:
      if jax.process_index() == 0:  # one process renames; the others wait and re-list
        dest = ckpt.move_aside(later)
        print(f"note: resuming from step {s}; later steps {later} moved to {dest}", file=sys.stderr, flush=True)
      if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("move_aside")
        ckpt.manager.reload()
    return s, params, opt_state, extra
  if candidates:
    raise TrainingError(f"no checkpoint in {ckpt.directory} restores (tried {candidates}); start a new run with "
                        "another --workdir")
  return None


def _parse_flags(argv):
  """absl's parser, with one line instead of a traceback for a bad flag or --config.x override."""
  try:
    return flags.FLAGS(argv)
  except Exception as e:  # absl raises flags.Error, ml_collections KeyError/AttributeError/TypeError
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    bad = [a for a in argv[1:] if a.startswith("--config.") and a[9:].split("=")[0].split(".")[-1] in msg]
    if bad and isinstance(e, (KeyError, AttributeError)):
      msg = f"{bad[0]}: the config has no key {bad[0][9:].split('=')[0]!r} (see configs/base.py)"
    elif bad:
      msg = f"{bad[0]}: {msg}"
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


def main(argv):
  def usage_error(msg):
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)
  if len(argv) > 1:
    usage_error(f"unexpected arguments {argv[1:]}")
  if _CONFIG.value is None:
    usage_error("--config=configs/mjx.py[:PRESET] (MJX demos) or configs/libero.py[:PRESET] (LIBERO RLDS) is required")
  if not _WORKDIR.value:
    usage_error("--workdir=DIR is required")
  sharding.maybe_initialize_distributed()
  # orbax logs every file operation at INFO through absl; keep the console for the progress bar.
  logging.set_verbosity(logging.WARNING)
  compile_cache.enable()  # a resume or a rerun loads its compiled step instead of compiling it again
  try:
    train(_CONFIG.value, _WORKDIR.value, step=_STEP.value, fallback=_FALLBACK.value)
  except Diverged as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(3)
  except (TrainingError, checkpoints.CheckpointError, ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  app.run(main, flags_parser=_parse_flags)
