"""Batched analytic ray-casting renderer for MJX scenes made of primitive geoms.

Pure JAX (no warp, no OpenGL), so it jit-compiles for CPU, GPU and TPU and
runs inside the jitted env step. Every camera pixel casts one primary ray and
intersects it in closed form with every visible geom (plane, sphere,
ellipsoid, capsule, cylinder, box) in that geom's local frame; the nearest hit
gives the geom id (segmentation), depth and normal; the colour is the geom
rgba under ambient + Lambertian (directional light and headlight) shading,
with optional hard shadows from one shadow ray per pixel.

Ray casting (hit tests, the packed-depth z-buffer and its XLA layouts, surface
normals) is the pure module `raycast`; this module reads the scene from the
MjModel once (`Renderer.__init__`), casts each camera's pixel rays through
`raycast.nearest` and shades the hits.

Conventions follow MuJoCo (and `mujoco.Renderer`): a camera looks along -z
of its frame (cam_xmat columns are the camera axes in world), x right, y up,
`cam_fovy` is the vertical field of view in degrees, image row 0 is the top.
Geometry semantics follow `mujoco.mj_ray`: planes are one-sided (front face
+z) and bounded by size[0:2] when those are > 0; geoms with alpha 0 (geom or
material) or in a group switched off by `geom_group_mask` are not drawn.
Hits closer than the model's near clip (vis.map.znear * stat.extent) are
dropped as in MuJoCo's OpenGL renderer; only front faces are drawn.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ddvla_jax.envs import raycast

_T = mujoco.mjtGeom
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


def _as_mat(x, name, lead):
  """[*lead, 3, 3] from [*lead, 3, 3] or [*lead, 9]."""
  x = jnp.asarray(x)
  if x.shape[-1] == 9 and x.ndim == len(lead) + 1:
    x = x.reshape(x.shape[:-1] + (3, 3))
  if x.shape != tuple(lead) + (3, 3):
    raise ValueError(f"{name} must have shape {tuple(lead) + (3, 3)} or {tuple(lead) + (9,)}, "
                     f"got {tuple(np.shape(x))}")
  return x.astype(jnp.float32)


class Renderer:
  """Renders RGB and geom-id images of an MJX scene for a batch of states.

  Static data (geom types, default sizes/colours, visibility, camera fovy and
  pixel rays, near clip) is read from `mj_model` once here; `render`,
  `segment` and `trace` take the per-state poses (mjx.Data fields) and are
  pure functions of them, safe to call under jit/vmap.

  Args:
    mj_model: the scene; visible geoms must be plane/sphere/ellipsoid/
      capsule/cylinder/box (hide meshes/hfields with geom_group_mask).
    camera_names: the model cameras to render, in output view order.
    height, width: image size in pixels.
    light_dir: direction the directional light travels, world frame.
    ambient, diffuse, headlight: shading weights (headlight = light from the
      camera, as MuJoCo's default headlight).
    shadows: cast one shadow ray per pixel towards the light (costs about one
      more primary pass).
    geom_group_mask: 6 flags, geom group g is drawn iff mask[g] (MuJoCo's
      default visual option shows groups 0-2).
    background: RGB in [0, 1] for pixels that hit nothing.
    specular, checker: default per-geom appearance (scalar or [G]): highlight
      weight and checker cell size in metres (0 = plain); render() can
      override both per env.
    shininess, checker_dark: highlight exponent; brightness of dark cells.
    row_gather: how shading fetches the hit geom's data per pixel: "gather"
      or "onehot" (a small matmul; [P, G] one-hot memory per view).
    layout: how the pixel x geom tests are laid out for XLA, one of
      `raycast.LAYOUTS` (same images; speed and memory differ by backend, see
      raycast.py): "unrolled" (the default, fastest on CPU), "major", "minor".
      Only tests and benchmarks pick another.
    batch_chunk: if set, render batches in sequential chunks of this many
      states (lax.map) to bound memory on huge batches.
    geom_chunk: if set, test at most this many geoms of a type at once
      (lax.scan over chunks with a running z-buffer): memory stays bounded
      even where XLA does not fuse the tests into the reduction.
  """

  def __init__(self, mj_model: mujoco.MjModel, camera_names: Sequence[str],
               height: int = 128, width: int = 128, *,
               light_dir: Sequence[float] = (0.3, 0.5, -1.0),
               ambient: float = 0.3, diffuse: float = 0.55, headlight: float = 0.25,
               shadows: bool = False,
               geom_group_mask: Sequence[int] = (1, 1, 1, 0, 0, 0),
               background: Sequence[float] = (0.12, 0.13, 0.16),
               layout: str = "unrolled", batch_chunk: int | None = None,
               geom_chunk: int | None = None,
               specular: float | Sequence[float] = 0.0, checker: float | Sequence[float] = 0.0,
               shininess: float = 32.0, checker_dark: float = 0.6, row_gather: str = "gather"):
    m = mj_model
    if isinstance(camera_names, str):
      camera_names = [camera_names]
    if not camera_names:
      raise ValueError("camera_names must name at least one camera, got []")
    if height <= 0 or width <= 0:
      raise ValueError(f"height and width must be positive, got {height}x{width}")
    if layout not in raycast.LAYOUTS:
      raise ValueError(f"layout must be 'major', 'minor' or 'unrolled', got {layout!r}")
    mask = np.asarray(geom_group_mask, dtype=bool)
    if mask.shape != (mujoco.mjNGROUP,):
      raise ValueError(f"geom_group_mask must have {mujoco.mjNGROUP} entries, got {mask.shape}")
    self.height, self.width = int(height), int(width)
    self.shadows = bool(shadows)
    self.layout = layout
    self.batch_chunk = batch_chunk
    if geom_chunk is not None and geom_chunk < 1:
      raise ValueError(f"geom_chunk must be None or >= 1, got {geom_chunk}")
    self.geom_chunk = geom_chunk
    if row_gather not in ("gather", "onehot"):
      raise ValueError(f"row_gather must be 'gather' or 'onehot', got {row_gather!r}")
    self.row_gather = row_gather
    self.ngeom = int(m.ngeom)
    self.ncam = int(m.ncam)

    # Cameras.
    all_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
    cam_ids = []
    for name in camera_names:
      cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
      if cid < 0:
        raise ValueError(f"camera {name!r} not in model; model cameras: {all_names}")
      if hasattr(m, "cam_projection") and int(m.cam_projection[cid]) != 0:
        raise ValueError(f"camera {name!r} is orthographic; only perspective cameras are supported")
      cam_ids.append(cid)
    self.camera_names = tuple(camera_names)
    self.camera_ids = np.asarray(cam_ids, np.int32)
    self.num_views = len(cam_ids)
    self._cam_dirs = np.asarray([raycast.pixel_rays(float(m.cam_fovy[cid]), self.height, self.width)
                                 for cid in cam_ids], np.float32)  # [V, P, 3]
    self.znear = float(m.vis.map.znear * m.stat.extent)

    # Visible geoms.
    rgba = np.array(m.geom_rgba, np.float32)
    matid = np.asarray(m.geom_matid)
    has_mat = matid >= 0
    use_mat = has_mat & np.all(np.isclose(rgba, _DEFAULT_GEOM_RGBA), axis=1)
    if m.nmat:
      rgba[use_mat] = np.asarray(m.mat_rgba, np.float32)[matid[use_mat]]
    group = np.clip(np.asarray(m.geom_group), 0, mujoco.mjNGROUP - 1)
    visible = mask[group] & (rgba[:, 3] > 0)
    if m.nmat:
      mat_alpha = np.where(has_mat, np.asarray(m.mat_rgba)[np.maximum(matid, 0), 3], 1.0)
      visible &= mat_alpha > 0
    types = np.asarray(m.geom_type)
    bad = [i for i in np.flatnonzero(visible) if int(types[i]) not in raycast.TYPE_TO_GROUP]
    if bad:
      desc = ", ".join(f"{i} ({mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)}: "
                       f"{_T(int(types[i])).name})" for i in bad[:5])
      raise ValueError(f"Renderer supports plane/sphere/ellipsoid/capsule/cylinder/box geoms; "
                       f"visible geoms of other types: {desc}. Put them in a group that "
                       f"geom_group_mask hides, or set their rgba alpha to 0.")
    self.visible_geom_ids = np.flatnonzero(visible).astype(np.int32)
    self._id_bits = raycast.id_bits(self.ngeom)  # packed z-buffer: see raycast.pack
    self._id_mask = (1 << self._id_bits) - 1
    self._default_rgba = rgba
    self._use_mat = use_mat
    self._mat_rgba = rgba[use_mat]
    self._default_size = np.array(m.geom_size, np.float32)
    self._types = types
    self._group_ids = raycast.group_ids(types, self.visible_geom_ids)
    code = np.full((self.ngeom + 1,), -1, np.int32)  # last slot: background
    for g, ids in self._group_ids.items():
      code[ids] = raycast.GROUP_CODE[g]
    self._group_code = code

    ld = np.asarray(light_dir, np.float32)
    if ld.shape != (3,) or not np.linalg.norm(ld) > 0:
      raise ValueError(f"light_dir must be a nonzero 3-vector, got {light_dir}")
    self._to_light = (-ld / np.linalg.norm(ld)).astype(np.float32)
    self._ambient, self._diffuse, self._headlight = float(ambient), float(diffuse), float(headlight)
    look = [np.broadcast_to(np.asarray(v, np.float32), (self.ngeom,)) for v in (specular, checker)]
    self._default_look = np.stack(look, -1)  # [G, 2]: specular, checker cell size
    self._shininess, self._checker_dark = float(shininess), float(checker_dark)
    bg = np.asarray(background, np.float32)
    if bg.shape != (3,):
      raise ValueError(f"background must be an RGB triple, got {background}")
    self._background = bg

    self._trace_jit = jax.jit(self._trace_batch)
    self._render_jit = jax.jit(self._render_batch)

  # --- input handling --------------------------------------------------------

  def _prep(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba):
    """Validates shapes; returns batched float32 arrays and whether input was batched."""
    geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
    batched = geom_xpos.ndim == 3
    if not batched:
      if geom_xpos.ndim != 2:
        raise ValueError(f"geom_xpos must be [B, {self.ngeom}, 3] or [{self.ngeom}, 3], "
                         f"got {geom_xpos.shape}")
      add = lambda x: None if x is None else jnp.asarray(x)[None]
      geom_xpos, geom_xmat, cam_xpos, cam_xmat = map(add, (geom_xpos, geom_xmat, cam_xpos, cam_xmat))
      if geom_size is not None and jnp.ndim(geom_size) == 3:
        raise ValueError("geom_size is batched but the poses are not")
    b = geom_xpos.shape[0]
    if geom_xpos.shape != (b, self.ngeom, 3):
      raise ValueError(f"geom_xpos must be [B, {self.ngeom}, 3], got {geom_xpos.shape}")
    geom_xmat = _as_mat(geom_xmat, "geom_xmat", (b, self.ngeom))
    cam_xpos = jnp.asarray(cam_xpos, jnp.float32)
    ncam = self.ncam
    if cam_xpos.ndim == 3 and cam_xpos.shape[1] == self.num_views != self.ncam:
      ncam = self.num_views  # already the selected cameras, in camera_names order
    if cam_xpos.shape != (b, ncam, 3):
      raise ValueError(f"cam_xpos must be [B, {self.ncam}, 3] (all model cameras, as in "
                       f"mjx.Data), got {cam_xpos.shape}")
    cam_xmat = _as_mat(cam_xmat, "cam_xmat", (b, ncam))
    if ncam != self.ncam:
      inv = np.zeros(self.ncam, np.int32)
      inv[self.camera_ids] = np.arange(self.num_views)
      cam_xpos, cam_xmat = cam_xpos[:, inv], cam_xmat[:, inv]
    geom_size = self._per_env(geom_size, self._default_size, "geom_size", 3, b)
    if geom_rgba is not None:
      geom_rgba = self._resolve_material(jnp.asarray(geom_rgba, jnp.float32))
    geom_rgba = self._per_env(geom_rgba, self._default_rgba, "geom_rgba", 4, b)
    return (geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba), batched

  def _resolve_material(self, rgba):
    """As MuJoCo: a geom with a material and the default geom rgba shows the material's."""
    if not self._use_mat.any() or rgba.shape[-2:] != (self.ngeom, 4):
      return rgba
    idx = np.flatnonzero(self._use_mat)
    sub = rgba[..., idx, :]
    is_default = jnp.all(jnp.abs(sub - _DEFAULT_GEOM_RGBA) < 1e-6, axis=-1, keepdims=True)
    return rgba.at[..., idx, :].set(jnp.where(is_default, self._mat_rgba, sub))

  @property
  def camera_rays(self) -> np.ndarray:
    """[V, H * W, 3] float32 pixel ray directions in each view's camera frame (z = -1, row-major
    from the top-left pixel): the rays `trace` casts, rotated by cam_xmat into the world."""
    return self._cam_dirs.copy()

  @property
  def default_rgba(self) -> np.ndarray:
    """[G, 4] colours drawn without an override (materials resolved)."""
    return self._default_rgba.copy()

  def _per_env_scalar(self, x, default, name, b):
    if x is None:
      return jnp.broadcast_to(jnp.asarray(default, jnp.float32), (b, self.ngeom))
    x = jnp.asarray(x, jnp.float32)
    if x.shape == (self.ngeom,):
      return jnp.broadcast_to(x, (b, self.ngeom))
    if x.shape == (b, self.ngeom):
      return x
    raise ValueError(f"{name} must be [{self.ngeom}] or [B={b}, {self.ngeom}], got {x.shape}")

  def _per_env(self, x, default, name, k, b):
    if x is None:
      return jnp.broadcast_to(jnp.asarray(default), (b, self.ngeom, k))
    x = jnp.asarray(x, jnp.float32)
    if x.shape == (self.ngeom, k):
      return jnp.broadcast_to(x, (b, self.ngeom, k))
    if x.shape == (b, self.ngeom, k):
      return x
    raise ValueError(f"{name} must be [{self.ngeom}, {k}] or [B={b}, {self.ngeom}, {k}], got {x.shape}")

  def _chunked(self, fn, args):
    """Applies fn to batched args, optionally in sequential chunks of batch_chunk."""
    b = args[0].shape[0]
    c = self.batch_chunk
    if not c or b <= c:
      return fn(*args)
    n = -(-b // c)
    pad = n * c - b  # repeat the last state to fill the final chunk
    split = [jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]) if pad else a for a in args]
    split = [a.reshape((n, c) + a.shape[1:]) for a in split]
    out = jax.lax.map(lambda xs: fn(*xs), split)
    return jax.tree.map(lambda o: o.reshape((n * c,) + o.shape[2:])[:b], out)

  # --- core ------------------------------------------------------------------

  def _geom_params(self, geom_xpos, geom_xmat, geom_size):
    """One env's visible geoms as `raycast.geom_params` (per hit-test group)."""
    return raycast.geom_params(self._group_ids, self._types, geom_xpos, geom_xmat, geom_size)

  def _nearest(self, origin, dirs, params, near):
    """`raycast.nearest` with this renderer's id packing, layout and geom_chunk."""
    return raycast.nearest(origin, dirs, params, near, id_mask=self._id_mask, layout=self.layout,
                           geom_chunk=self.geom_chunk)

  def _trace_view(self, cam_pos, cam_rot, cam_dirs, params):
    """cam_pos [3], cam_rot [3,3], cam_dirs [P,3] -> t [P], geom_id [P], world dirs."""
    dw = raycast.camera_to_world(cam_dirs, cam_rot)
    if not params:
      p = cam_dirs.shape[0]
      return jnp.full((p,), jnp.inf), jnp.full((p,), -1, jnp.int32), dw
    t, gid = self._nearest(tuple(cam_pos[i] for i in range(3)), dw, params, self.znear)
    return t, jnp.where(jnp.isfinite(t), gid, -1), dw

  def _trace_env(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size):
    params = self._geom_params(geom_xpos, geom_xmat, geom_size)
    cid = self.camera_ids
    return jax.vmap(self._trace_view, in_axes=(0, 0, 0, None))(
        cam_xpos[cid], cam_xmat[cid], jnp.asarray(self._cam_dirs), params)

  def _trace_batch(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size):
    def fn(*a):
      t, gid, _ = jax.vmap(self._trace_env)(*a)
      return t, gid
    return self._chunked(fn, (geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size))

  def _surface_table(self, geom_xpos, geom_xmat, geom_size, geom_rgba, geom_look):
    """Per-geom rows [G + 1, 21] (pos 3, rot 9, size 3, rgb 3, group code,
    specular, checker cell); the last row is the background. One row gather
    per pixel then feeds shading."""
    is_sphere = jnp.asarray(self._types == int(_T.mjGEOM_SPHERE))[:, None]
    size = jnp.maximum(jnp.where(is_sphere, geom_size[:, :1], geom_size), 1e-9)
    code = jnp.asarray(self._group_code[:-1], jnp.float32)[:, None]
    rows = jnp.concatenate([geom_xpos, geom_xmat.reshape(-1, 9), size, geom_rgba[:, :3], code,
                            geom_look], 1)
    bg = jnp.concatenate([jnp.zeros((15,)), jnp.asarray(self._background),
                          jnp.array([-1.0, 0.0, 0.0])])
    return jnp.concatenate([rows, bg[None]], 0)

  def _gather_rows(self, table, idx):
    """table[idx] ([P, 21]) by gather, or by a one-hot matmul ("onehot")."""
    if self.row_gather == "onehot":
      onehot = (idx[:, None] == jnp.arange(table.shape[0])[None]).astype(table.dtype)
      return jnp.dot(onehot, table, precision=jax.lax.Precision.HIGHEST)
    return table[idx]

  def _normals(self, hit, row):
    """World normals and local hit points (3 arrays [P] each) from table rows [P, 21]."""
    return raycast.surface_normals(hit, [row[:, i] for i in range(3)], row[:, 3:12].reshape(-1, 3, 3),
                                   [row[:, 12 + i] for i in range(3)], row[:, 18])

  def _shade_env(self, t, gid, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba,
                 geom_look):
    """Colours of one env's views from its z-buffer t, gid [V, P]."""
    params = self._geom_params(geom_xpos, geom_xmat, geom_size) if self.shadows else None
    table = self._surface_table(geom_xpos, geom_xmat, geom_size, geom_rgba, geom_look)
    cid = self.camera_ids
    to_light = jnp.asarray(self._to_light)

    def view(t, gid, cam_pos, cam_rot, cam_dirs):
      d = raycast.camera_to_world(cam_dirs, cam_rot)
      hit_any = gid >= 0
      tt = jnp.where(hit_any, t, 0.0)
      hit = [cam_pos[i] + tt * d[i] for i in range(3)]
      row = jax.lax.optimization_barrier(
          self._gather_rows(table, jnp.where(hit_any, gid, self.ngeom)))  # [P, 21]
      # Barriers keep XLA from re-computing these per-pixel values in every consumer.
      n, local = jax.lax.optimization_barrier(self._normals(hit, row))
      inv = jax.lax.rsqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
      cos_view = -(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) * inv
      flip = jnp.where(cos_view < 0, -1.0, 1.0)  # face the camera
      n = [x * flip for x in n]
      head = jnp.abs(cos_view)
      lam = jnp.maximum(sum(n[i] * to_light[i] for i in range(3)), 0.0)
      # Blinn-Phong highlight of the directional light, weighted by the geom's specular.
      half = [to_light[i] - d[i] * inv for i in range(3)]
      hn = jax.lax.rsqrt(jnp.maximum(sum(x * x for x in half), 1e-12))
      spec = jnp.maximum(sum(n[i] * half[i] for i in range(3)) * hn, 0.0) ** self._shininess
      spec = jnp.where(lam > 0, spec * row[:, 19], 0.0)
      if self.shadows and params:
        org = [hit[i] + 1e-3 * n[i] for i in range(3)]
        ts, _ = self._nearest(org, tuple(to_light[i] for i in range(3)), params, 1e-4)
        lit = ~jnp.isfinite(ts)
        lam, spec = jnp.where(lit, lam, 0.0), jnp.where(lit, spec, 0.0)
      shade = self._ambient + self._diffuse * lam + self._headlight * head
      # Procedural 3D checker in the geom frame (cell size row[:, 20], 0 = off);
      # the quarter-cell offset keeps faces at local 0 (planes) off cell borders.
      cell = row[:, 20]
      on = cell > 0
      k = sum(jnp.floor(local[i] / jnp.where(on, cell, 1.0) + 0.25) for i in range(3))
      dark = on & (jnp.mod(k, 2.0) > 0.5)
      shade = shade * jnp.where(dark, self._checker_dark, 1.0)
      color = row[:, 15:18] * shade[:, None] + spec[:, None]
      color = jnp.where(hit_any[:, None], color, row[:, 15:18])
      return jnp.clip(jnp.round(color * 255.0), 0, 255).astype(jnp.uint8)

    return jax.vmap(view)(t, gid, cam_xpos[cid], cam_xmat[cid], jnp.asarray(self._cam_dirs))

  def _render_batch(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba,
                    geom_look):
    def fn(gx, gm, cx, cm, gs, rgba, look):
      t, gid, _ = jax.vmap(self._trace_env)(gx, gm, cx, cm, gs)
      # Materialise the z-buffer first (the same graph as segment()): otherwise
      # XLA may split or re-run the geom loop inside the shading fusions.
      t, gid = jax.lax.optimization_barrier((t, gid))
      return jax.vmap(self._shade_env)(t, gid, gx, gm, cx, cm, gs, rgba, look)
    return self._chunked(fn, (geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba,
                              geom_look))

  # --- public ----------------------------------------------------------------

  def trace(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size=None):
    """Depth and geom id per pixel.

    Args: geom_xpos [B, G, 3], geom_xmat [B, G, 3, 3] or [B, G, 9], cam_xpos
      [B, C_all, 3], cam_xmat [B, C_all, 3, 3] or [B, C_all, 9] (mjx.Data
      fields, all model cameras; the renderer picks camera_names. Arrays of
      just the selected cameras, in camera_names order, are accepted when
      their count differs from the model's), the batch axis may be dropped;
      geom_size [G, 3] | [B, G, 3] | None.
    Returns: depth [B, V, H, W] float32 (distance along the camera's -z axis,
      inf for background), geom_id [B, V, H, W] int32 (-1 background).
    """
    (gx, gm, cx, cm, gs, _), batched = self._prep(geom_xpos, geom_xmat, cam_xpos, cam_xmat,
                                                  geom_size, None)
    t, gid = self._trace_jit(gx, gm, cx, cm, gs)
    shape = (gx.shape[0], self.num_views, self.height, self.width)
    t, gid = t.reshape(shape), gid.reshape(shape)
    return (t, gid) if batched else (t[0], gid[0])

  def segment(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size=None):
    """Geom id per pixel: int32 [B, V, H, W], -1 where no geom is hit."""
    return self.trace(geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size)[1]

  def render(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_rgba=None, geom_size=None,
             geom_specular=None, geom_checker=None):
    """RGB images: uint8 [B, V, H, W, 3] (views in camera_names order).

    geom_rgba [G, 4] | [B, G, 4] | None overrides colours (alpha is ignored:
    visibility is fixed at construction); geom_size [G, 3] | [B, G, 3] | None
    overrides sizes (MuJoCo size convention per geom type). Appearance
    (e.g. for material variants): geom_specular [G] | [B, G] in [0, 1] adds a
    white highlight; geom_checker [G] | [B, G] is a checker cell size in
    metres (0 = plain). Both default to the constructor's values.
    """
    args, batched = self._prep(geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_size, geom_rgba)
    b = args[0].shape[0]
    look = jnp.stack([self._per_env_scalar(geom_specular, self._default_look[:, 0], "geom_specular", b),
                      self._per_env_scalar(geom_checker, self._default_look[:, 1], "geom_checker", b)], -1)
    img = self._render_jit(*args, look)
    img = img.reshape((args[0].shape[0], self.num_views, self.height, self.width, 3))
    return img if batched else img[0]

  def render_data(self, data, **overrides):
    """render() on an mjx.Data (batched or not); overrides as in render()."""
    return self.render(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat, **overrides)
