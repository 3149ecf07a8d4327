"""Looking at rollouts: episode videos (mp4, else gif), PNGs and labelled contact sheets.

Only imageio + Pillow are needed. mp4 needs an ffmpeg backend for imageio
(`pip install imageio-ffmpeg`, or `av`); without one, `write_video` writes a GIF
next to the requested path, says so once per process on stderr (one line) and
returns the path it wrote.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import textwrap
from typing import Sequence

import imageio.v3 as iio
import numpy as np
from PIL import Image, ImageDraw, ImageFont


def _as_uint8_image(img, name="image") -> np.ndarray:
  """[H, W, 3] uint8 from uint8 or [0, 1] float input (or [H, W] grey)."""
  a = np.asarray(img)
  if a.ndim == 2:
    a = np.repeat(a[..., None], 3, -1)
  if a.ndim != 3 or a.shape[-1] not in (3, 4):
    raise ValueError(f"{name} must be [H, W, 3] (or [H, W, 4] / [H, W]), got shape {a.shape}")
  a = a[..., :3]
  if a.dtype != np.uint8:
    a = np.clip(np.round(np.asarray(a, np.float32) * 255.0), 0, 255).astype(np.uint8)
  return a


def hstack_views(frames) -> np.ndarray:
  """[..., V, H, W, 3] -> [..., H, V * W, 3]: cameras side by side."""
  f = np.asarray(frames)
  if f.ndim < 4:
    raise ValueError(f"frames must be [..., V, H, W, 3], got shape {f.shape}")
  f = np.moveaxis(f, -4, -3)  # [..., H, V, W, 3]
  return f.reshape(f.shape[:-3] + (f.shape[-3] * f.shape[-2], f.shape[-1]))


def mp4_available() -> bool:
  """Whether imageio can write mp4 here (needs imageio-ffmpeg or PyAV)."""
  return any(importlib.util.find_spec(m) is not None for m in ("imageio_ffmpeg", "av"))


_NOTED_NO_MP4 = []  # the fallback note is printed once per process, not once per video


def _note_gif_fallback(path: str, gif: str, why: str) -> None:
  if not _NOTED_NO_MP4:
    _NOTED_NO_MP4.append(path)
    print(f"note: {why}; writing GIF {gif} instead of {os.path.basename(path)} "
          "(pip install imageio-ffmpeg for mp4)", file=sys.stderr, flush=True)


def write_video(path: str, frames, fps: float = 20) -> str:
  """Writes frames [T, H, W, 3] (or [T, V, H, W, 3], views side by side) uint8.

  `path` ending in .mp4 writes mp4 when an ffmpeg backend exists, else the
  same name with .gif; .gif writes a GIF. Returns the path actually written.
  """
  f = np.asarray(frames)
  if f.ndim == 5:
    f = hstack_views(f)
  if f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] == 0:
    raise ValueError(f"frames must be [T>0, H, W, 3] or [T, V, H, W, 3], got shape {f.shape}")
  if fps <= 0:
    raise ValueError(f"fps must be positive, got {fps}")
  f = np.stack([_as_uint8_image(x, "frame") for x in f])
  root, ext = os.path.splitext(path)
  ext = ext.lower()
  if ext not in (".mp4", ".gif"):
    raise ValueError(f"video path must end in .mp4 or .gif, got {path!r}")
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  gif = root + ".gif"
  if ext == ".mp4":
    if not mp4_available():
      _note_gif_fallback(path, gif, "no ffmpeg backend for imageio")
    else:
      # yuv420p needs even sizes; pad by one pixel where needed. macro_block_size=1: imageio
      # would otherwise rescale every frame to a multiple of 16 (a 64 x 128 view pair is, a
      # 24 x 18 one is stretched to 32 x 32).
      ph, pw = f.shape[1] % 2, f.shape[2] % 2
      if ph or pw:
        f = np.pad(f, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
      try:
        iio.imwrite(path, f, fps=fps, codec="libx264", macro_block_size=1)
        return path
      except (OSError, RuntimeError, ValueError) as e:  # a backend without libx264 / an ffmpeg binary
        _note_gif_fallback(path, gif, f"mp4 writing failed ({type(e).__name__}: {str(e)[:80]})")
  images = [Image.fromarray(x) for x in f]
  images[0].save(gif, save_all=True, append_images=images[1:], loop=0,
                 duration=max(int(round(1000.0 / fps)), 20), optimize=False)
  return gif


def save_png(path: str, image) -> str:
  """Writes an [H, W, 3] uint8 (or [0, 1] float) image as PNG; returns path."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  Image.fromarray(_as_uint8_image(image)).save(path, format="PNG")
  return path


def _font(size: int):
  try:
    return ImageFont.load_default(size=size)
  except TypeError:  # Pillow without FreeType: fixed bitmap font
    return ImageFont.load_default()


def _wrap(draw, text, font, width_px):
  """Greedy word wrap of text to lines at most width_px wide."""
  lines = []
  for para in str(text).split("\n"):
    words, cur = para.split(" "), ""
    for w in words:
      cand = w if not cur else cur + " " + w
      if draw.textlength(cand, font=font) <= width_px or not cur:
        cur = cand
      else:
        lines.append(cur)
        cur = w
    lines.append(cur)
  # Hard-break single words that are still too wide.
  out = []
  for line in lines:
    while draw.textlength(line, font=font) > width_px and len(line) > 1:
      n = max(1, int(len(line) * width_px / draw.textlength(line, font=font)))
      out.append(line[:n])
      line = line[n:]
    out.append(line)
  return out


def annotate(image, text: str, *, font_size: int = 11, max_lines: int = 4) -> np.ndarray:
  """Image with `text` on a dark strip along its top (wrapped to the width)."""
  img = Image.fromarray(_as_uint8_image(image))
  draw = ImageDraw.Draw(img)
  font = _font(font_size)
  lines = _wrap(draw, text, font, img.width - 4)
  if len(lines) > max_lines:
    lines = lines[:max_lines - 1] + [textwrap.shorten(" ".join(lines[max_lines - 1:]),
                                                      width=max(8, len(lines[max_lines - 1])),
                                                      placeholder="...")]
  line_h = font_size + 2
  strip = Image.new("RGBA", (img.width, line_h * len(lines) + 3), (0, 0, 0, 150))
  img.paste(strip, (0, 0), strip)
  for i, line in enumerate(lines):
    draw.text((2, 1 + i * line_h), line, fill=(255, 255, 255), font=font)
  return np.asarray(img)


def contact_sheet(images: Sequence, labels: Sequence[str] | None = None, cols: int = 8, *,
                  scale: int = 1, pad: int = 2, label_height: int | None = None,
                  font_size: int = 11, background=(255, 255, 255)) -> np.ndarray:
  """Grid of images (each [H, W, 3] or [V, H, W, 3] views side by side) with a
  caption under each; returns one uint8 image [rows * cell_h, cols * cell_w, 3].

  Args:
    images: N images (sizes may differ; cells use the largest).
    labels: N captions (wrapped to the cell width) or None.
    cols: images per row.
    scale: integer nearest-neighbour upscaling of every image (128px -> readable).
    label_height: caption strip height in px; default fits the longest caption.
  """
  if len(images) == 0:
    raise ValueError("contact_sheet needs at least one image")
  if labels is not None and len(labels) != len(images):
    raise ValueError(f"labels must have one entry per image: {len(labels)} labels, "
                     f"{len(images)} images")
  if cols < 1 or scale < 1:
    raise ValueError(f"cols and scale must be >= 1, got cols={cols}, scale={scale}")
  ims = []
  for i, im in enumerate(images):
    a = np.asarray(im)
    if a.ndim == 4:
      a = hstack_views(a)
    a = _as_uint8_image(a, f"images[{i}]")
    if scale > 1:
      a = np.repeat(np.repeat(a, scale, 0), scale, 1)
    ims.append(a)
  cw = max(a.shape[1] for a in ims)
  ch = max(a.shape[0] for a in ims)
  font = _font(font_size)
  probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
  wrapped = [_wrap(probe, lab, font, cw - 4) for lab in labels] if labels is not None else None
  if label_height is None:
    label_height = 0 if wrapped is None else (font_size + 2) * max(len(w) for w in wrapped) + 4
  n = len(ims)
  cols = min(cols, n)
  rows = -(-n // cols)
  cell_w, cell_h = cw + pad, ch + label_height + pad
  sheet = Image.new("RGB", (cols * cell_w + pad, rows * cell_h + pad), tuple(background))
  draw = ImageDraw.Draw(sheet)
  for i, a in enumerate(ims):
    r, c = divmod(i, cols)
    x0, y0 = pad + c * cell_w, pad + r * cell_h
    sheet.paste(Image.fromarray(a), (x0, y0))
    if wrapped is not None:
      for j, line in enumerate(wrapped[i]):
        y = y0 + ch + 2 + j * (font_size + 2)
        if y + font_size > y0 + ch + label_height:
          break
        draw.text((x0 + 2, y), line, fill=(0, 0, 0), font=font)
  return np.asarray(sheet)
