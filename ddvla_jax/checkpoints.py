"""Orbax checkpoints plus the metadata that makes a workdir self-contained.

Layout of a workdir:

    workdir/
      meta/                      written once at the start of training
        policy.json              the serving contract (policy_spec.PolicySpec): what Policy, eval
                                 and the server are built from, with the params and text_tokenizer/
        config.json              the full training config (ml_collections -> JSON; training only)
        model_config.json        VLAConfig.to_dict()
        action_tokenizer.json    ActionTokenizer.to_dict()
        norm_stats.json          dataset normalization stats (data/stats.py layout)
        text_tokenizer/          text.py backend files
        format.json              {"format": META_FORMAT}
      checkpoints/<step>/        orbax CheckpointManager steps, items:
        params                   model params (eval restores only this)
        opt_state                optimizer state and step counter
        ema_params               an EMA of params (only with optim.ema_decay > 0; served by default)
        extra                    JSON: step, rng key data, data-iterator state

Orbax writes each step into a temporary directory and renames it when
complete, and `latest_step()` lists finalized steps only, so a checkpoint
interrupted by a crash or SIGKILL is never picked up on resume.

meta/ is written the same way: built complete in a hidden sibling
directory and renamed into place once (`write_meta_dir`), so a workdir has
either no meta/ or a whole one, and nothing in it changes on resume
(`identity_diff` compares instead). Files get the umask's normal mode
(0644 under umask 022), not mkstemp's 0600, so a shared workdir is readable.
docs/reliability.md lists what is guaranteed and how it is tested.
"""
from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp

from ddvla_jax import fileio

META_FORMAT = 1
META_DIR = "meta"
CKPT_DIR = "checkpoints"


class CheckpointError(RuntimeError):
  """A workdir or checkpoint that cannot be used, with the reason."""


# One crash-safe writer for the whole package (`fileio`); the old private names stay for callers.
_umask = fileio.umask
_normal_mode = fileio.normal_mode
_atomic_write = fileio.atomic_write


def meta_path(workdir: str, name: str) -> str:
  return os.path.join(workdir, META_DIR, name)


def write_meta(workdir: str, files: Dict[str, Any]) -> None:
  """Writes JSON-able `files` ({"config.json": dict, ...}) into workdir/meta, each file atomically."""
  for name, value in dict(files, **{"format.json": {"format": META_FORMAT}}).items():
    _atomic_write(meta_path(workdir, name), json.dumps(value, indent=2, sort_keys=True, default=_json_default))


META_TMP_PREFIX = ".meta.tmp-"


def write_meta_dir(workdir: str, files: Dict[str, Any], text_tokenizer=None) -> None:
  """Creates workdir/meta once, whole: JSON `files` plus `text_tokenizer/`, built in a hidden
  sibling directory and renamed into place, so a kill at any point leaves no meta/ (the next
  start writes it) or a complete one. Refuses to replace an existing meta/."""
  final = os.path.join(workdir, META_DIR)
  if os.path.exists(final):
    raise CheckpointError(f"{final} already exists; meta/ is written once and never replaced")
  for stale in glob.glob(os.path.join(workdir, META_TMP_PREFIX + "*")):  # left by a killed first start
    shutil.rmtree(stale, ignore_errors=True)
  tmp = tempfile.mkdtemp(dir=workdir, prefix=META_TMP_PREFIX)
  try:
    _normal_mode(tmp)
    for name, value in dict(files, **{"format.json": {"format": META_FORMAT}}).items():
      with open(os.path.join(tmp, name), "w") as f:  # open(): the umask's normal mode
        f.write(json.dumps(value, indent=2, sort_keys=True, default=_json_default))
    if text_tokenizer is not None:
      text_tokenizer.save(os.path.join(tmp, "text_tokenizer"))
    for root, dirs, names in os.walk(tmp):
      for n in names:
        with open(os.path.join(root, n), "rb+") as f:
          os.fsync(f.fileno())
    os.rename(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def _json_default(x):
  if isinstance(x, (np.generic,)):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  return str(x)


def read_meta(workdir: str, name: str) -> Any:
  path = meta_path(workdir, name)
  if not os.path.exists(path):
    raise CheckpointError(f"{path} is missing: {workdir!r} is not a ddvla_jax training workdir "
                          "(expected meta/ written by `python -m ddvla_jax.train`)")
  try:
    with open(path) as f:
      return json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise CheckpointError(f"{path} is corrupt ({e})") from e
  except OSError as e:
    raise CheckpointError(f"{path} cannot be read ({e.strerror or e})") from e


def load_text_tokenizer(workdir: str):
  """meta/text_tokenizer/ -> a `ddvla_jax.text` tokenizer; any failure names the file."""
  from ddvla_jax import text
  directory = meta_path(workdir, "text_tokenizer")
  if not os.path.isdir(directory):
    raise CheckpointError(f"{directory} is missing: the workdir has no text tokenizer")
  try:
    return text.load_text_tokenizer(directory)
  except Exception as e:  # json, tokenizers and transformers raise many types; none names the file
    files = sorted(os.listdir(directory))
    first = str(e).splitlines()[0] if str(e) else type(e).__name__
    raise CheckpointError(f"{directory}/{files[0] if len(files) == 1 else ''} is corrupt or unreadable "
                          f"({type(e).__name__}: {first[:200]})") from e


def data_fingerprint(source) -> Dict[str, Any]:
  """Content hash of a training set's low-dim data (per episode: instruction, state, actions) for
  `meta/dataset.json`; pixels are left out (reading them all would cost a pass over the images),
  and the path too, so a moved dataset still resumes."""
  h = hashlib.sha256()
  steps = 0
  for i in range(len(source)):
    d = source.lowdim(i)
    h.update(str(d.get("language_instruction", "")).encode() + b"\0")
    for key in ("state", "action"):
      if key in d:
        h.update(np.ascontiguousarray(np.asarray(d[key], np.float32)).tobytes())
    steps += int(np.shape(d["action"])[0])
  return {"fingerprint": h.hexdigest()[:16], "episodes": len(source), "steps": steps}


def params_digest(params) -> Optional[str]:
  """'sha256:<16 hex>' of a params tree: every leaf's path, dtype, shape and bytes.

  Evaluation results carry it so that a table comparing decoders on one checkpoint can
  refuse rows that came from other weights (a retrained workdir that did not reproduce, EMA
  vs trained params). None when a leaf is not fully on this process (multi-host shards).
  """
  h = hashlib.sha256()
  for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(params)[0],
                           key=lambda pl: jax.tree_util.keystr(pl[0])):
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
      return None
    x = np.ascontiguousarray(jax.device_get(leaf))
    h.update(f"{jax.tree_util.keystr(path)}|{x.dtype}|{x.shape}\0".encode())
    h.update(x.tobytes())
  return "sha256:" + h.hexdigest()[:16]


def _json_roundtrip(x):
  return json.loads(json.dumps(x, sort_keys=True, default=_json_default))


def _leaf_diff(old, new, prefix="") -> List[str]:
  """Dotted keys at which two JSON trees differ."""
  if isinstance(old, dict) and isinstance(new, dict):
    out = []
    for k in sorted(set(old) | set(new), key=str):
      out += _leaf_diff(old.get(k), new.get(k), f"{prefix}{k}.")
    return out
  return [] if old == new else [prefix.rstrip(".") or "(value)"]


def identity_diff(workdir: str, current: Dict[str, Any]) -> List[str]:
  """What differs between the run described by `current` and the workdir's meta/.

  `current` maps meta file names (dataset.json, norm_stats.json, action_tokenizer.json,
  model_config.json) to this run's values, plus "text_tokenizer": a callable(saved_tokenizer)
  -> a difference string or None. Files a workdir written before they existed lacks are
  skipped. Returns one phrase per difference (empty: same identity).
  """
  out = []
  for name, value in current.items():
    if name == "text_tokenizer":
      why = value(load_text_tokenizer(workdir))
      if why:
        out.append(f"meta/text_tokenizer ({why})")
      continue
    if not os.path.exists(meta_path(workdir, name)):
      continue
    old, new = read_meta(workdir, name), _json_roundtrip(value)
    if name == "dataset.json" and isinstance(old, dict):  # informational keys (the path) are not identity
      old = {k: old.get(k) for k in new}
    if old == new:
      continue
    keys = _leaf_diff(old, new)
    if name == "model_config.json":
      top = sorted({k.split(".")[0] for k in keys})
      # The workdir's value of each scalar field, so that the message says which --config.model.X=V
      # resumes it (a preset whose default changed, e.g. mini's prev_action on 2026-12-24).
      vals = [f"{k}={json.dumps(old.get(k))} there, {json.dumps(new.get(k))} here" for k in top
              if isinstance(old, dict) and not isinstance(old.get(k), (dict, list))
              and not isinstance(new.get(k), (dict, list))]
      out.append(f"incompatible model config (fields differ: {top}{'; ' + ', '.join(vals) if vals else ''})")
    elif name == "dataset.json":
      out.append(f"the dataset (meta/dataset.json fingerprint {old.get('fingerprint')} with {old.get('episodes')} "
                 f"episodes; this data {new.get('fingerprint')} with {new.get('episodes')})")
    else:
      out.append(f"meta/{name} (at {', '.join(keys[:4])}{' ...' if len(keys) > 4 else ''})")
  return out


class Checkpointer:
  """Thin wrapper over `ocp.CheckpointManager` with the item layout above."""

  def __init__(self, workdir: str, max_to_keep: int = 3, async_save: bool = True, read_only: bool = False):
    self.directory = os.path.abspath(os.path.join(workdir, CKPT_DIR))
    if read_only and not os.path.isdir(self.directory):
      raise CheckpointError(f"no checkpoints in {workdir!r}: {self.directory} does not exist")
    # Read-only: the values orbax would set itself, each with a WARNING line saying so.
    keep = dict(max_to_keep=None, save_interval_steps=0) if read_only else dict(max_to_keep=max_to_keep)
    if read_only:
      logging.getLogger("absl").addFilter(_drop_read_only_note)
    options = ocp.CheckpointManagerOptions(create=not read_only, enable_async_checkpointing=async_save,
                                           read_only=read_only, cleanup_tmp_directories=not read_only, **keep)
    self.manager = ocp.CheckpointManager(self.directory, options=options,
                                         item_names=("params", "opt_state", "extra", "ema_params"))

  def latest_step(self) -> Optional[int]:
    return self.manager.latest_step()

  def all_steps(self):
    return list(self.manager.all_steps())

  def save(self, step: int, params, opt_state, extra: dict, force: bool = False, ema_params=None) -> bool:
    items = dict(params=ocp.args.StandardSave(params), opt_state=ocp.args.StandardSave(opt_state),
                 extra=ocp.args.JsonSave(extra))
    if ema_params is not None:
      items["ema_params"] = ocp.args.StandardSave(ema_params)
    return self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)

  def has_ema(self, step: int) -> bool:
    """Whether step `step` holds EMA params (a run with optim.ema_decay > 0)."""
    return os.path.isdir(os.path.join(self.step_dir(step), "ema_params"))

  def restore(self, step: int, abstract_params, abstract_opt_state=None, item: str = "params"):
    """Restores (params, opt_state or None, extra) at `step` onto the given shardings.

    `item`: which params: "params" (the trained ones) or "ema_params" (their EMA, `has_ema`)."""
    if step not in self.manager.all_steps():
      raise CheckpointError(f"step {step} is not among the complete checkpoints {self.all_steps()} "
                            f"in {self.directory}")
    if item not in ("params", "ema_params"):
      raise ValueError(f"item={item!r} is not 'params' or 'ema_params'")
    if item == "ema_params" and not self.has_ema(step):
      raise CheckpointError(f"checkpoint step {step} in {self.directory} holds no EMA params (trained with "
                            "optim.ema_decay = 0)")
    items = {item: ocp.args.StandardRestore(abstract_params), "extra": ocp.args.JsonRestore()}
    if abstract_opt_state is not None:
      items["opt_state"] = ocp.args.StandardRestore(abstract_opt_state)
    _quiet_abandoned_reads()  # before: the sibling reads may be collected while orbax unwinds
    try:
      out = self.manager.restore(int(step), args=ocp.args.Composite(**items))
    except Exception as e:  # orbax raises many types; name the step, the file and the alternatives
      others = [s for s in self.all_steps() if s != step]
      raise CheckpointError(f"checkpoint step {step} does not restore: {_restore_failure(self.step_dir(step), e)}; "
                            f"other complete steps in {self.directory}: {others or 'none'}"
                            + (" (choose one with --step=N)" if others else "")) from e
    return out[item], out.get("opt_state") if abstract_opt_state is not None else None, out["extra"]

  def step_dir(self, step: int) -> str:
    return os.path.join(self.directory, str(int(step)))

  def move_aside(self, steps: Sequence[int]) -> Optional[str]:
    """Moves the given steps out of checkpoints/ into workdir/checkpoints_discarded/<time>/ (kept,
    not deleted: they may be repairable) so a resume from an earlier step can save over them."""
    steps = [int(s) for s in steps if int(s) in self.all_steps()]
    if not steps:
      return None
    dest = os.path.join(os.path.dirname(self.directory), "checkpoints_discarded", time.strftime("%Y%m%d-%H%M%S"))
    os.makedirs(dest, exist_ok=True)
    for s in steps:
      os.rename(self.step_dir(s), os.path.join(dest, str(s)))
    self.manager.reload()
    return dest

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def __enter__(self) -> "Checkpointer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    # orbax's close() does not wait for the start-up clean-up of temporary paths (a thread of its
    # own): a run refused right after opening its workdir would exit under it and print a traceback.
    await_cleanup = getattr(self.manager, "_maybe_await_cleanup_tmp_directory", None)
    if await_cleanup is not None:
      await_cleanup()
    self.manager.wait_until_finished()
    self.manager.close()


_ABANDONED_READ = "Encountered error while reading array index"


def _drop_read_only_note(record) -> bool:
  """orbax warns on every read-only open ("Given directory is read only=..."); eval, serve and
  diagnose always open read-only, so the line says nothing to their users."""
  return not str(record.msg).startswith("Given directory is read only")


def _quiet_abandoned_reads() -> None:
  """After a failed restore, the other arrays' read coroutines fail too and are garbage-collected
  unawaited; Python prints each as "Exception ignored in: <coroutine ...>" with a traceback and the
  60-line storage spec. Those repeat the failure already reported in one line, so only they are
  silenced (every other unraisable exception still reaches the previous hook)."""
  prev = sys.unraisablehook
  if getattr(prev, "_ddvla_quiet_reads", False):
    return

  def hook(unraisable):
    if unraisable.exc_value is not None and str(unraisable.exc_value).startswith(_ABANDONED_READ):
      return
    prev(unraisable)
  hook._ddvla_quiet_reads = True
  sys.unraisablehook = hook
  # The same reads, when they ran as asyncio Tasks, reach asyncio's logger instead ("Task exception
  # was never retrieved" and the traceback), depending on which read failed first.
  logging.getLogger("asyncio").addFilter(_drop_abandoned_read)


def _drop_abandoned_read(record) -> bool:
  exc = record.exc_info[1] if record.exc_info else None
  return not (exc is not None and str(exc).startswith(_ABANDONED_READ))


def _restore_failure(step_dir: str, e: BaseException) -> str:
  """One line naming what in `step_dir` failed: orbax wraps tensorstore errors in a 60-line
  storage spec, but the innermost cause names the array and file; JSON metadata errors name
  nothing, so the step's JSON files are parsed to find the bad one."""
  chain, c = [], e
  while c is not None and len(chain) < 10:
    chain.append(c)
    c = c.__cause__ or c.__context__
  lines = [str(x).strip().splitlines()[0] for x in chain if str(x).strip()]
  naming = [l for l in lines if step_dir in l or re.search(r'"[^"]+/[^"]*"', l)]
  reason = (naming or lines or [type(e).__name__])[-1]
  if step_dir not in reason:
    for path in sorted(glob.glob(os.path.join(step_dir, "**", "*"), recursive=True)):
      base = os.path.basename(path)
      if os.path.isfile(path) and (base in ("_METADATA", "_CHECKPOINT_METADATA", "metadata", "_sharding")):
        try:
          with open(path) as f:
            json.load(f)
        except (ValueError, UnicodeDecodeError) as je:
          reason = f"{path}: {je}"
          break
    else:
      reason = f"{step_dir}: {reason}"
  return reason[:400] + (" ..." if len(reason) > 400 else "")


def abstract_like(tree, shardings=None):
  """ShapeDtypeStructs (with shardings when given) for orbax restore targets."""
  if shardings is None:
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), tree)
  return jax.tree_util.tree_map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)
