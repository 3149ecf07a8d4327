"""Held-out action-token accuracy: does the policy predict the expert's next chunk?

    python -m ddvla_jax.diagnose --workdir=DIR --suite=spatial [--episodes_per_task=5] [--demo_seed=2]

Fresh expert demos (init seed `demo_seed`: neither the training demos' seed nor
the seed-0 evaluation tables) are fed to the shipped `Policy.infer` at every
`stride`-th step; its decoded chunk is compared with the expert's next H
actions as tokens (exact bin, per dimension) and as actions (mean absolute
error in action units). High held-out accuracy with low closed-loop success
points at compounding error or open-loop chunking (try `eval --replan=k`); low
accuracy points at the model, the data or the recipe.
"""
from __future__ import annotations

import json
import os
import sys
from typing import Any, Dict, List, Sequence

import numpy as np


def chunk_target(actions: np.ndarray, t: int, horizon: int) -> np.ndarray:
  """`actions [T, D]` -> the chunk `[H, D]` starting at step t, padded past the end
  by repeating the last action (the training pipeline's padding)."""
  idx = np.minimum(np.arange(t, t + horizon), len(actions) - 1)
  return actions[idx]


def heldout_rows(episodes: Sequence[Dict[str, Any]], horizon: int, stride: int = 10):
  """Observation rows and target chunks from episodes (numpy dicts as
  `envs.generate.generate_episodes` returns them).

  Returns (images [N, V, S, S, 3] uint8, proprio [N, 8] float32, instructions
  list[str] of N, targets [N, H, D] float32, episode index [N] int, prev_action [N, D] float32:
  the action before each row's step, zeros at an episode's first).
  """
  from ddvla_jax.data.source import previous_actions
  if stride < 1:
    raise ValueError(f"stride must be >= 1; got {stride}")
  imgs, prop, instr, tgt, epi, prev = [], [], [], [], [], []
  for e, ep in enumerate(episodes):
    views = [ep["image"]] + ([ep["wrist_image"]] if "wrist_image" in ep else [])
    before = previous_actions(ep["action"])
    for t in range(0, len(ep["action"]), stride):
      imgs.append(np.stack([v[t] for v in views]))
      prop.append(ep["state"][t])
      prev.append(before[t])
      instr.append(ep["language_instruction"])
      tgt.append(chunk_target(np.asarray(ep["action"], np.float32), t, horizon))
      epi.append(e)
  if not imgs:
    raise ValueError("no held-out rows: the episodes are empty")
  return (np.stack(imgs), np.stack(prop).astype(np.float32), instr, np.stack(tgt), np.asarray(epi),
          np.stack(prev))


def heldout_accuracy(policy, episodes: Sequence[Dict[str, Any]], stride: int = 10, batch_size: int = 64,
                     seed: int = 0) -> Dict[str, Any]:
  """Token accuracy and action error of `policy` on held-out expert windows,
  overall and per instruction. Uses `policy.infer` (the serving path).

  Tokens are the K-bin tokens of the predicted and the target actions (`action_tokenizer.bins`):
  for the K-bin heads the decoded tokens themselves (bin centres re-encode to their bin), and
  the same measure for the FAST and flow heads, whose outputs are not K-bin tokens."""
  import jax
  images, proprio, instructions, targets, _, prev = heldout_rows(episodes, policy.horizon, stride)
  tok = policy.action_tokenizer.bins
  n, h, d = targets.shape
  pred_actions = []
  for s in range(0, n, batch_size):
    sl = slice(s, min(s + batch_size, n))
    obs = {"images": images[sl], "proprio": proprio[sl], "prev_action": prev[sl], "instruction": instructions[sl]}
    pred_actions.append(np.asarray(policy.infer(obs, jax.random.key(seed + s))))
  pred_actions = np.concatenate(pred_actions)
  pred_tokens = np.asarray(tok.encode(pred_actions))        # [N, H, D]
  target_tokens = np.asarray(tok.encode(targets))
  hit = pred_tokens == target_tokens                       # [N, H, D]
  err = np.abs(pred_actions - targets)                     # [N, H, D]

  def summary(sel) -> Dict[str, Any]:
    return {"rows": int(sel.sum()), "token_accuracy": float(hit[sel].mean()),
            "token_accuracy_per_dim": hit[sel].mean(axis=(0, 1)).round(4).tolist(),
            "first_action_token_accuracy": float(hit[sel][:, 0].mean()),
            "action_abs_error_per_dim": err[sel].mean(axis=(0, 1)).round(5).tolist()}

  names = np.asarray(instructions)
  per = {str(i): summary(names == i) for i in sorted(set(instructions))}
  for instr, row in per.items():
    row["clipped"] = label_clipping(tok, [ep for ep in episodes if ep["language_instruction"] == instr])
  return {"overall": {**summary(np.ones(n, bool)), "clipped": label_clipping(tok, episodes)}, "per_instruction": per,
          "stride": stride, "horizon": h, "episodes": len(episodes), "checkpoint_step": policy.step}


def label_clipping(tok, episodes: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
  """What the tokenizer's bounds (`tok.low` / `tok.high` [D]) clip of the episodes' expert actions, every step:
  per dim the fraction of steps outside and the fraction of the summed |action| lost (`data.stats.
  clipped_by_bounds`). A command the bounds cut (the stove knob's saturated turn beyond q99) is learned,
  and executed, smaller than the demos executed it."""
  from ddvla_jax.data.stats import clipped_by_bounds
  acts = np.concatenate([np.asarray(ep["action"], np.float64) for ep in episodes])
  return clipped_by_bounds(acts, np.asarray(tok.low), np.asarray(tok.high))


def clipping_warnings(result: Dict[str, Any], threshold: float = 0.05) -> List[str]:
  """One line per (instruction, dim) whose expert actions lose more than `threshold` of their magnitude to
  the tokenizer's bounds (`heldout_accuracy`'s "clipped")."""
  out = []
  for instr, row in result["per_instruction"].items():
    for d, lost in enumerate(row["clipped"]["magnitude"]):
      if lost > threshold:
        out.append(f"warning: the action bounds clip {100 * lost:.0f}% of dim {d}'s magnitude on {instr!r} "
                   f"({100 * row['clipped']['steps'][d]:.1f}% of its steps); --config.data.action_bounds=range keeps it "
                   "(on the goal suite's knob that did not raise success: docs/mjx_envs.md)")
  return out


def main(argv=None) -> int:
  import argparse
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", required=True)
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--suite", default="spatial", help="spatial | object | goal | long, a comma list, or all")
  p.add_argument("--episodes_per_task", type=int, default=5)
  p.add_argument("--demo_seed", type=int, default=2, help="held-out init seed (0: evaluation tables, 1: demos)")
  p.add_argument("--stride", type=int, default=10, help="query every k-th step of each demo")
  p.add_argument("--out", default=None, help="JSON output (default WORKDIR/eval/heldout_<suite>_step<N>.json)")
  args = p.parse_args(argv)
  if args.demo_seed in (0, 1):
    p.error(f"--demo_seed={args.demo_seed} is not held out (0: evaluation tables, 1: training demos)")
  from ddvla_jax import checkpoints, compile_cache
  from ddvla_jax.envs import generate
  compile_cache.enable()
  from ddvla_jax.policy import Policy
  try:
    generate.suite_names(args.suite)
    policy = Policy.from_checkpoint(args.workdir, step=args.step)
    size = policy.source_image_size or 128  # the camera side it was trained on (policy spec)
  except (ValueError, FileNotFoundError, checkpoints.CheckpointError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  episodes = generate.generate_episodes(args.suite, args.episodes_per_task, args.demo_seed, size, progress=True)
  result = heldout_accuracy(policy, episodes, stride=args.stride)
  result.update(suite=args.suite, demo_seed=args.demo_seed)
  out = args.out or os.path.join(args.workdir, "eval", f"heldout_{args.suite}_step{policy.step}.json")
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  with open(out, "w") as f:
    json.dump(result, f, indent=2)
  for line in clipping_warnings(result):
    print(line)
  o = result["overall"]
  print(f"held-out token accuracy {100 * o['token_accuracy']:.1f}% (first action {100 * o['first_action_token_accuracy']:.1f}%, "
        f"{o['rows']} windows of {len(episodes)} demos); per dim {o['token_accuracy_per_dim']} -> {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
