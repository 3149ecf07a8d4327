"""The train state and the first step's compile, made while a run's MJX demos are generated.

A cold `small` run on a GPU spends ~110-150 s making its demos and then ~130 s building the
train state (33 s) and compiling the first step (~97 s) before it trains (docs/gpu_recipe.md).
Neither needs the demos: the network's shapes follow from the config and the suite's
instructions (they set the prompt length and the text vocabulary), the random init from the
seed, and the step's program from those shapes alone, since the action codec's bounds are an
argument of it (`train_step.BoundStep`). So `EarlyBuild` does both in a thread while the main
thread makes the demos, and `train` uses them only if the model config it then derives from the
data equals the guessed one; otherwise it builds them as it would have (nothing is lost but the
thread's work).
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any, Callable, Dict, Optional

import jax
import numpy as np

from ddvla_jax.data.spec import ACTION_DIM, STATE_DIM, TARGET_DIM


class EarlyBuild:
  """`build()` run in a daemon thread from construction; `take(model_config)` waits for it.

  `model_config` is the config `build` was made for (from the suite's instructions)."""

  def __init__(self, model_config, build: Callable[[], Any]):
    self.model_config = model_config
    self._out: Dict[str, Any] = {}
    self._t0 = time.perf_counter()
    self._thread = threading.Thread(target=self._run, args=(build,), daemon=True, name="ddvla-early-build")
    self._thread.start()

  def _run(self, build):
    try:
      self._out["result"] = build()
    except Exception as e:  # reported by take(); the main thread then builds as usual
      self._out["error"] = e
    self._out["seconds"] = time.perf_counter() - self._t0

  def take(self, model_config) -> Optional[Any]:
    """`build()`'s result if it succeeded and `model_config` (what the data gave) is the one it
    was built for, else None with a one-line note on stderr saying why."""
    waited = time.perf_counter()
    self._thread.join()
    waited = time.perf_counter() - waited
    if "error" in self._out:
      e = self._out["error"]
      print(f"note: building the train state during the demos failed ({type(e).__name__}: {e}); "
            "building it now", file=sys.stderr, flush=True)
      return None
    if model_config != self.model_config:
      diff = [k for k in type(model_config).__dataclass_fields__
              if getattr(model_config, k) != getattr(self.model_config, k)]
      print(f"note: the demos gave another model config than the suite's instructions ({', '.join(diff)}); "
            "building the train state again", file=sys.stderr, flush=True)
      return None
    print(f"train state and first step built during the demos ({self._out['seconds']:.1f} s; "
          f"{waited:.1f} s waited for after them)", file=sys.stderr, flush=True)
    return self._out["result"]


def batch_spec(batch_size: int, model_config, codec) -> Dict[str, jax.ShapeDtypeStruct]:
  """Shapes and dtypes of the host batch `train._device_batch` makes (global `batch_size`):

    images [B, V, S, S, 3] uint8, view_valid [B, V] bool, proprio [B, 8 (15 with prev_action)] float32,
    prompt_ids [B, P] int32, prompt_valid [B, P] bool, actions [B, H, 7] float32,
    action_pad_mask [B, H] bool, action_label_mask [B, H] bool, the codec's host targets (none for
    the K-bin codec), and with the model's target head target [B, 3] float32, target_valid [B] bool.
  """
  b, v, h, p = batch_size, model_config.num_views, model_config.horizon, model_config.max_prompt_len
  s = model_config.image_size
  spec = {"images": ((b, v, s, s, 3), np.uint8), "view_valid": ((b, v), np.bool_),
          # the pipeline's proprio: the state, plus the previous action for a prev_action model
          "proprio": ((b, model_config.proprio_dim or STATE_DIM), np.float32), "prompt_ids": ((b, p), np.int32),
          "prompt_valid": ((b, p), np.bool_), "actions": ((b, h, ACTION_DIM), np.float32),
          "action_pad_mask": ((b, h), np.bool_), "action_label_mask": ((b, h), np.bool_)}
  if getattr(model_config, "target_head", False):
    spec.update(target=((b, TARGET_DIM), np.float32), target_valid=((b,), np.bool_))
  out = {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in spec.items()}
  for k, x in codec.host_targets(np.zeros((b, h, ACTION_DIM), np.float32)).items():
    out[k] = jax.ShapeDtypeStruct(x.shape, x.dtype)
  return out


def abstract_batch(spec: Dict[str, jax.ShapeDtypeStruct], mesh) -> Dict[str, jax.ShapeDtypeStruct]:
  """`spec` with the shardings `sharding.shard_batch` gives the real batch (split on dim 0)."""
  from ddvla_jax import sharding
  return {k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding.batch_sharding(mesh, len(x.shape)))
          for k, x in spec.items()}
