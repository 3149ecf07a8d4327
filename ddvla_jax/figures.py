"""Plots a person would rather look at: the decoding-order figure and loss curves.

Decoding order (paper, "Visualizations confirm that the learned decoding
order adaptively prioritizes high-confidence tokens"): for a few
observations, one H x D grid per refinement step; a committed cell is
colored by how frequent its token is in the training set (frequent tokens
are the "easy" ones a confident model commits first), a masked cell is grey.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

DIM_NAMES = ("x", "y", "z", "rx", "ry", "rz", "grip")


def save(fig, path: str, dpi: int = 110, tight: bool = True, palette: bool = True) -> str:
  """Writes a matplotlib figure to `path` (its folder made if missing) and closes it: the one way
  the project's figures reach disk. Returns path.

  palette: a .png is stored with a 256-colour palette (median cut; a plot's flat colours and lines
  come through within a few levels of the full render) at about a third of the bytes: the figures are
  committed by the hundred and travel with every GPU call's copy of the tree (docs/gpu_recipe.md).
  False keeps the full RGBA render (camera frames, where a palette would band)."""
  import io
  import os

  import matplotlib.pyplot as plt
  if tight:
    fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  if palette and path.lower().endswith(".png"):
    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
      im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
  else:
    fig.savefig(path, dpi=dpi)
  plt.close(fig)
  return path


def token_frequency(tokens: np.ndarray, num_bins: int) -> np.ndarray:
  """`tokens: [N, D]` int training-set action tokens -> `[D, K]` relative frequencies."""
  tokens = np.asarray(tokens)
  if tokens.ndim != 2:
    raise ValueError(f"tokens must be [N, D]; got shape {tokens.shape}")
  d = tokens.shape[1]
  freq = np.zeros((d, num_bins), np.float64)
  for j in range(d):
    freq[j] = np.bincount(np.clip(tokens[:, j], 0, num_bins - 1), minlength=num_bins)
  return freq / np.maximum(freq.sum(1, keepdims=True), 1)


def decoding_order_figure(trace_tokens: np.ndarray, trace_committed: np.ndarray, freq: np.ndarray,
                          horizon: int, path: str, titles: Optional[Sequence[str]] = None,
                          max_rows: int = 3) -> str:
  """Saves the decoding-order grid as PNG.

  Args:
    trace_tokens: `[T, B, L]` int tokens after each step (decoder trace).
    trace_committed: `[T, B, L]` bool committed after each step.
    freq: `[D, K]` training-set token frequencies (`token_frequency`).
    horizon: H (L = H * D, time-major).
    path: output PNG path.
    titles: optional per-observation labels (instructions).
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib import colors

  tt, tc = np.asarray(trace_tokens), np.asarray(trace_committed, bool)
  if tt.shape != tc.shape or tt.ndim != 3:
    raise ValueError(f"trace tokens/committed must both be [T, B, L]; got {tt.shape} and {tc.shape}")
  steps, b, l = tt.shape
  d = freq.shape[0]
  if l != horizon * d:
    raise ValueError(f"L={l} is not horizon*D = {horizon}*{d}")
  rows = min(b, max_rows)
  fig, axes = plt.subplots(rows, steps, figsize=(1.1 * steps + 1.5, 1.2 + (0.32 * horizon + 0.6) * rows),
                           squeeze=False, gridspec_kw={"hspace": 0.9})
  cmap = plt.get_cmap("viridis").copy()
  cmap.set_bad("#bdbdbd")
  norm = colors.LogNorm(vmin=max(freq[freq > 0].min(), 1e-4) if (freq > 0).any() else 1e-4, vmax=1.0)
  im = None
  for r in range(rows):
    for k in range(steps):
      tok = tt[k, r].reshape(horizon, d)
      f = freq[np.arange(d)[None, :], np.clip(tok, 0, freq.shape[1] - 1)]
      f = np.where(tc[k, r].reshape(horizon, d), np.maximum(f, 1e-4), np.nan)
      ax = axes[r, k]
      im = ax.imshow(np.ma.masked_invalid(f), cmap=cmap, norm=norm, aspect="auto")
      ax.set_xticks(range(d))
      ax.set_xticklabels(DIM_NAMES[:d] if d <= len(DIM_NAMES) else range(d), fontsize=5, rotation=90)
      ax.set_yticks(range(horizon))
      ax.set_yticklabels(range(horizon) if k == 0 else [], fontsize=5)
      if r == 0:
        ax.set_title(f"step {k + 1}", fontsize=7)
    if titles is not None:  # instruction above the row's first grid, not over the tick labels
      t = str(titles[r])
      axes[r, 0].text(0.0, 1.02 if r else 1.25, t if len(t) <= 60 else t[:57] + "...", fontsize=5,
                      transform=axes[r, 0].transAxes, ha="left", va="bottom")
  fig.suptitle("decoding order: committed tokens colored by training-set frequency (grey = [MASK])", fontsize=8)
  if im is not None:
    fig.colorbar(im, ax=axes, shrink=0.6, label="token frequency")
  return save(fig, path, dpi=130, tight=False)  # the colorbar spans the axes grid: no tight layout


def loss_curve(metrics: Sequence[dict], path: str, keys=("loss", "masked_token_accuracy"),
               title: str | None = None) -> str:
  """Line plots of logged training metrics (metrics.jsonl rows) vs step; `title` (the run and
  the card it trained on) goes above the panels."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3), squeeze=False)
  steps = [m["step"] for m in metrics]
  for ax, key in zip(axes[0], keys):
    ax.plot(steps, [m.get(key, np.nan) for m in metrics])
    ax.set_xlabel("step")
    ax.set_title(key)
    ax.grid(alpha=0.3)
  if title:
    fig.suptitle(title, fontsize=9)
  return save(fig, path, dpi=120)
