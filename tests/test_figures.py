"""figures.save: the one writer of the project's plots."""
import numpy as np
from PIL import Image

from ddvla_jax import figures


def _plot():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(4, 3))
  x = np.linspace(0, 6, 200)
  ax.plot(x, np.sin(x), label="sin")
  ax.imshow(np.outer(np.linspace(0, 1, 32), np.ones(8)), extent=(0, 1, -1, 0), aspect="auto", cmap="viridis")
  ax.legend()
  return fig


def test_pngs_are_stored_with_a_palette_close_to_the_full_render(tmp_path):
  full = figures.save(_plot(), str(tmp_path / "full" / "f.png"), palette=False)
  small = figures.save(_plot(), str(tmp_path / "f.png"))
  with Image.open(full) as a, Image.open(small) as b:
    assert b.mode == "P" and a.mode == "RGBA" and a.size == b.size
    diff = np.abs(np.asarray(a.convert("RGB"), int) - np.asarray(b.convert("RGB"), int))
  # Flat colours come through nearly exact; a gradient bands by a few levels at most.
  assert diff.mean() < 1.0 and np.percentile(diff, 99.9) <= 24, (diff.mean(), diff.max())
  assert (tmp_path / "f.png").stat().st_size < 0.8 * (tmp_path / "full" / "f.png").stat().st_size
  pdf = figures.save(_plot(), str(tmp_path / "f.pdf"))  # other formats: matplotlib's own writer
  assert open(pdf, "rb").read(4) == b"%PDF"
