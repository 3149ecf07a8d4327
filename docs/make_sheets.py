"""Writes the docs/ contact sheets: first frames of all 40 tasks and one OOD sheet.

  python docs/make_sheets.py --out-dir docs/images --image-size 128

Per suite, all 10 tasks are reset at init 0 in one batch (one compile per
suite); each tile is the agentview and wrist cameras side by side, captioned
with the task id and instruction. Outputs:
  contact_sheet_<suite>.png  10 tasks of one suite (2x upscaled)
  contact_sheet_all.png      all 40 tasks, one row per suite (native size)
  ood_sheet.png              goal tasks 0..3: base | vision | layout, with the
                             'lang' paraphrase under the base tile
"""
from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from ddvla_jax.envs.suite import make_env
from ddvla_jax.envs.video import contact_sheet, save_png

SUITES = ("spatial", "object", "goal", "long")
OOD_SUITE = "goal"
OOD_TASKS = (0, 1, 2, 3)


_FRAMES = {}


def first_frames(suite: str, variant: str | None, image_size: int) -> np.ndarray:
  """Images [num_tasks, V, H, W, 3] uint8 of every task at init 0, one batched reset.

  Cached per (suite, variant) so the goal base frames serve both sheets.
  """
  key = (suite, variant, image_size)
  if key not in _FRAMES:
    t0 = time.time()
    env = make_env(suite, perturbation=variant, image_size=image_size)
    tids = np.arange(env.num_tasks, dtype=np.int32)
    state = env.reset(jax.random.PRNGKey(0), tids, np.zeros_like(tids))
    images = np.asarray(jax.device_get(state.obs["images"]))
    print(f"  {suite}/{variant or 'base'}: images {images.shape}, mean {images.mean():.1f}, "
          f"{time.time() - t0:.0f} s", flush=True)
    _FRAMES[key] = images
  return _FRAMES[key]


def suite_sheets(out_dir: str, image_size: int) -> list:
  """Writes contact_sheet_<suite>.png for each suite and contact_sheet_all.png."""
  written, all_imgs, all_labels = [], [], []
  for suite in SUITES:
    env = make_env(suite, image_size=image_size)
    tids = np.arange(env.num_tasks, dtype=np.int32)
    imgs = first_frames(suite, None, image_size)
    instr = env.instructions(tids)
    labels = [f"{suite} t{t}: {s}" for t, s in zip(tids, instr)]
    sheet = contact_sheet(list(imgs), labels, cols=5, scale=2, font_size=14)
    written.append(save_png(os.path.join(out_dir, f"contact_sheet_{suite}.png"), sheet))
    all_imgs += list(imgs)
    all_labels += labels
  sheet = contact_sheet(all_imgs, all_labels, cols=10, scale=1, font_size=11)
  written.append(save_png(os.path.join(out_dir, "contact_sheet_all.png"), sheet))
  return written


def ood_sheet(out_dir: str, image_size: int) -> str:
  """Writes ood_sheet.png: rows = OOD_TASKS, columns = base | vision | layout."""
  tids = np.asarray(OOD_TASKS, np.int32)
  base_env = make_env(OOD_SUITE, image_size=image_size)
  lang_env = make_env(OOD_SUITE, perturbation="lang", image_size=image_size, render=False)
  frames = {v: first_frames(OOD_SUITE, v, image_size)[tids] for v in (None, "vision", "layout")}
  base_instr, lang_instr = base_env.instructions(tids), lang_env.instructions(tids)
  imgs, labels = [], []
  for i, t in enumerate(tids):
    print(f"  {OOD_SUITE} t{t}: {base_instr[i]!r} -> lang: {lang_instr[i]!r}")
    for v in (None, "vision", "layout"):
      imgs.append(frames[v][i])
      if v is None:
        labels.append(f"{OOD_SUITE} t{t} base: {base_instr[i]}\nlang: {lang_instr[i]}")
      else:
        labels.append(f"{OOD_SUITE} t{t} {v}")
  sheet = contact_sheet(imgs, labels, cols=3, scale=2, font_size=14)
  return save_png(os.path.join(out_dir, "ood_sheet.png"), sheet)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--out-dir", default="docs/images")
  p.add_argument("--image-size", type=int, default=128)
  p.add_argument("--only", choices=("suites", "ood"), default=None,
                 help="write only the suite sheets or only the OOD sheet")
  a = p.parse_args(argv)
  if a.image_size <= 0:
    p.error(f"--image-size must be positive, got {a.image_size}")
  written = []
  if a.only in (None, "suites"):
    written += suite_sheets(a.out_dir, a.image_size)
  if a.only in (None, "ood"):
    written.append(ood_sheet(a.out_dir, a.image_size))
  for path in written:
    print(f"wrote {path} ({os.path.getsize(path) / 1e6:.2f} MB)")


if __name__ == "__main__":
  main()
