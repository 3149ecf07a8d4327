"""A self-contained workdir with random params, for serving tests, benchmarks and trying the server.

    write_random_workdir("/tmp/wd", preset="tiny", horizon=2, step=7)
    # python -m ddvla_jax.serve --workdir=/tmp/wd

The layout is the one `python -m ddvla_jax.train` writes (meta/ + one orbax
step), so `Policy.from_checkpoint` loads it like a trained run; the actions
are meaningless.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import numpy as np

from ddvla_jax import checkpoints, decoding, text
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.normalize import Normalizer
from ddvla_jax.policy_spec import DecoderSpec, ImageSpec, PolicySpec
from ddvla_jax.tokenizer import ActionTokenizer

INSTRUCTIONS = ("pick up the red block", "open the drawer", "push the blue bowl left")


def write_random_workdir(workdir: str, preset: str = "tiny", step: int = 1,
                         instructions: Sequence[str] = INSTRUCTIONS, decode_steps: int = 12, seed: int = 0,
                         **config_overrides) -> vla_lib.VLAConfig:
  """Writes meta/ and checkpoint `step` with random params; returns the VLAConfig.

  Actions span [-0.5, 0.5] (xyz), [-0.2, 0.2] (rotation) and {-1, 1} (gripper);
  proprio is normalized from [-1, 1] per dim; the text tokenizer knows `instructions`.
  """
  cfg = vla_lib.preset(preset, **config_overrides)
  params = nn.unbox(jax.jit(lambda r: vla_lib.init_params(cfg, r))(jax.random.key(seed)))
  low = np.array([-0.5, -0.5, -0.5, -0.2, -0.2, -0.2, -1.0])[:cfg.action_dim]
  tok = ActionTokenizer.from_stats(low, -low)
  p = max(cfg.proprio_dim, 1)
  stats = {"proprio": {"q01": [-1.0] * p, "q99": [1.0] * p, "mask": [True] * p}}
  text.BuiltinTextTokenizer.build_for_prompts(list(instructions)).save(checkpoints.meta_path(workdir, "text_tokenizer"))
  spec = PolicySpec(model=cfg, action_tokenizer=tok,
                    normalizer=Normalizer.from_stats(stats["proprio"]) if cfg.proprio_dim else None,
                    decoder=DecoderSpec(attention=cfg.attention, settings=decoding.DecodeConfig(steps=decode_steps)),
                    image=ImageSpec(size=cfg.image_size))
  checkpoints.write_meta(workdir, {"policy.json": spec.to_dict(), "model_config.json": cfg.to_dict(),
                                   "action_tokenizer.json": tok.to_dict(), "norm_stats.json": stats})
  with checkpoints.Checkpointer(workdir, async_save=False) as ckpt:
    ckpt.save(step, params, {"unused": np.zeros(1, np.float32)}, {"step": step})
  return cfg
