"""Pure-JAX ray casting against MuJoCo primitive geoms: hit tests, nearest-hit z-buffer, normals.

No model, camera or colour here: `render.Renderer` parses the scene and shades;
this module answers "which geom does each ray hit first, how far, and with what
surface normal". Every function is pure and jit/vmap-safe.

Geometry semantics follow `mujoco.mj_ray`: planes are one-sided (front face
+z) and bounded by size[0:2] when those are > 0; only front faces are hit.
Geoms are grouped by hit test (`GROUPS`: sphere and ellipsoid share the
quadric test), and each geom's size is folded into its rotation
(`geom_params`), so the tests work on unit shapes.

The z-buffer is one float32 per ray: the depth with the geom id packed into
its lowest mantissa bits (`pack` / `unpack`), so "nearest hit" is a plain
min. `nearest` lays the rays x geoms tests out for XLA in one of `LAYOUTS`
(the same result; only speed and memory differ by backend):
  "unrolled"  one elementwise chain over rays, geom after geom (a running
              z-buffer): memory O(rays) whatever XLA fuses; compile time grows
              with the number of geoms. The default, fastest on CPU.
  "major"     per group one dense [geoms, rays] block, min-reduced over geoms.
  "minor"     the same as [rays, geoms].
`geom_chunk` bounds the dense layouts' memory by scanning chunks of geoms.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_T = mujoco.mjtGeom
# Hit-test groups: sphere and ellipsoid share one quadric test.
GROUPS = ("plane", "quadric", "capsule", "cylinder", "box")
TYPE_TO_GROUP = {
    int(_T.mjGEOM_PLANE): "plane",
    int(_T.mjGEOM_SPHERE): "quadric",
    int(_T.mjGEOM_ELLIPSOID): "quadric",
    int(_T.mjGEOM_CAPSULE): "capsule",
    int(_T.mjGEOM_CYLINDER): "cylinder",
    int(_T.mjGEOM_BOX): "box",
}
GROUP_CODE = {g: i for i, g in enumerate(GROUPS)}
LAYOUTS = ("unrolled", "major", "minor")
EPS = 1e-9
MISS = 1e30  # depth key of "no hit" (finite, so id bits can be packed into it)


def _sqrt_pos(x):
  return jnp.sqrt(jnp.maximum(x, 0.0))


def _safe(d):
  """Keeps a direction component away from 0 (sign preserving) for slab divides."""
  return jnp.where(jnp.abs(d) < EPS, jnp.where(d < 0, -EPS, EPS), d)


# --- ray-primitive tests in the geom's (scaled) local frame -----------------
# o = (ox, oy, oz): ray origin, d = (dx, dy, dz): ray direction (not normalised;
# t is measured in units of d, and scaling the local axes leaves t unchanged,
# so each geom's size is folded into its rotation: quadrics and boxes become
# the unit sphere / cube, capsules and cylinders get unit radius).
# s: remaining size parameters; each test returns the smallest front-face hit
# t > near, or +inf.


def _hit_plane(o, d, s, near):
  ox, oy, oz = o
  dx, dy, dz = d
  t = -oz / jnp.where(dz < -EPS, dz, -1.0)
  x, y = ox + t * dx, oy + t * dy
  ok = (dz < -EPS) & (t > near)
  ok &= (s[0] <= 0) | (jnp.abs(x) <= s[0])
  ok &= (s[1] <= 0) | (jnp.abs(y) <= s[1])
  return jnp.where(ok, t, jnp.inf)


def _hit_quadric(o, d, s, near):
  """Unit sphere (an ellipsoid after scaling its axes)."""
  ox, oy, oz = o
  dx, dy, dz = d
  a = dx * dx + dy * dy + dz * dz
  b = ox * dx + oy * dy + oz * dz
  c = ox * ox + oy * oy + oz * oz - 1.0
  disc = b * b - a * c
  t = (-b - _sqrt_pos(disc)) / a
  return jnp.where((disc >= 0) & (t > near), t, jnp.inf)


def _round_side(o, d):
  """Entry into the infinite unit-radius z-axis cylinder: (a, b, disc, t)."""
  a = d[0] * d[0] + d[1] * d[1]
  b = o[0] * d[0] + o[1] * d[1]
  c = o[0] * o[0] + o[1] * o[1] - 1.0
  disc = b * b - a * c
  return a, b, disc, (-b - _sqrt_pos(disc)) / jnp.maximum(a, EPS)


def _hit_capsule(o, d, s, near):
  """Unit-radius capsule along z, half-length s[1]; cylinder side + one cap."""
  ox, oy, oz = o
  dz = d[2]
  h = s[1]
  a, b, disc, t_side = _round_side(o, d)
  z = oz + t_side * dz
  # Ray (nearly) parallel to the axis: it enters through the cap it comes from.
  z = jnp.where(a < EPS, -dz, z)
  side_ok = (disc >= 0) & (jnp.abs(z) <= h) & (a >= EPS)
  # Otherwise the entry, if any, is on the cap on the side of the cylinder entry.
  cz = jnp.where(z > 0, h, -h)
  qz = oz - cz
  aa = a + dz * dz
  bb = b + qz * dz
  cc = ox * ox + oy * oy + qz * qz - 1.0
  disc2 = bb * bb - aa * cc
  t_cap = (-bb - _sqrt_pos(disc2)) / aa
  cap_ok = (disc >= 0) | (a < EPS)
  cap_ok &= disc2 >= 0
  t = jnp.where(side_ok, t_side, jnp.where(cap_ok, t_cap, jnp.inf))
  return jnp.where(t > near, t, jnp.inf)


def _hit_cylinder(o, d, s, near):
  """Unit-radius cylinder along z, half-height s[1]; side + two flat caps."""
  ox, oy, oz = o
  dx, dy, dz = d
  h = s[1]
  a, _, disc, t_side = _round_side(o, d)
  side_ok = (disc >= 0) & (a >= EPS) & (jnp.abs(oz + t_side * dz) <= h)
  t = jnp.where(side_ok & (t_side > near), t_side, jnp.inf)
  dzs = _safe(dz)
  cz = jnp.where(dz < 0, h, -h)  # the cap facing the ray
  t_cap = (cz - oz) / dzs
  x, y = ox + t_cap * dx, oy + t_cap * dy
  cap_ok = (x * x + y * y <= 1.0) & (t_cap > near)
  return jnp.minimum(t, jnp.where(cap_ok, t_cap, jnp.inf))


def _hit_box(o, d, s, near):
  """Unit cube [-1, 1]^3, slab method (entry/exit per axis written without
  shared reciprocals so XLA can fuse the whole test into the reduction)."""
  lo, hi = [], []
  for i in range(3):
    di = _safe(d[i])
    sd = jnp.where(di < 0, -1.0, 1.0)
    lo.append((-sd - o[i]) / di)
    hi.append((sd - o[i]) / di)
  t0 = jnp.maximum(jnp.maximum(lo[0], lo[1]), lo[2])
  t1 = jnp.minimum(jnp.minimum(hi[0], hi[1]), hi[2])
  return jnp.where((t0 <= t1) & (t0 > near), t0, jnp.inf)


HIT = {"plane": _hit_plane, "quadric": _hit_quadric, "capsule": _hit_capsule,
        "cylinder": _hit_cylinder, "box": _hit_box}


def to_local(v, rot):
  """v_local_j = sum_i v_i R_ij (R^T v) with explicit FMAs so XLA fuses it.

  v: 3 arrays; rot: [..., 3, 3] array whose [..., i, j] broadcast against v.
  """
  return tuple(v[0] * rot[..., 0, j] + v[1] * rot[..., 1, j] + v[2] * rot[..., 2, j]
               for j in range(3))


def pixel_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
  """[height * width, 3] float64 ray directions of a perspective camera's pixel centres, camera frame.

  MuJoCo's camera convention: looks along -z, x right, y up, `fovy_deg` the
  vertical field of view, row 0 the top. z = -1, so a ray's parameter t is its depth.
  """
  ys = 1.0 - 2.0 * (np.arange(height) + 0.5) / height  # row 0 = top
  xs = 2.0 * (np.arange(width) + 0.5) / width - 1.0
  tan_y = np.tan(np.deg2rad(fovy_deg) / 2.0)
  tan_x = tan_y * width / height
  gx, gy = np.meshgrid(xs * tan_x, ys * tan_y)
  return np.stack([gx, gy, -np.ones_like(gx)], -1).reshape(-1, 3)


def camera_to_world(dirs, rot):
  """Camera-frame ray directions dirs [P, 3] under rotation rot [3, 3] -> 3 world arrays [P]."""
  return tuple(dirs[:, 0] * rot[i, 0] + dirs[:, 1] * rot[i, 1] + dirs[:, 2] * rot[i, 2] for i in range(3))


def group_ids(types: np.ndarray, visible_ids: np.ndarray) -> dict:
  """{group: int32 geom ids [Gk]} of the visible geoms, in `GROUPS` order (empty groups left out)."""
  out = {}
  for g in GROUPS:
    ids = [i for i in visible_ids if TYPE_TO_GROUP[int(types[i])] == g]
    if ids:
      out[g] = np.asarray(ids, np.int32)
  return out


def geom_params(groups: dict, types: np.ndarray, geom_xpos, geom_xmat, geom_size) -> dict:
  """Per group (pos [Gk,3], scaled rot [Gk,3,3], size [Gk,3], ids [Gk]) for one env.

  groups: `group_ids(...)`; types: [G] mjtGeom of every geom; geom_xpos [G, 3],
  geom_xmat [G, 3, 3], geom_size [G, 3]. rot columns are divided by the geom's
  axis scales (see the hit tests), so R'^T (x - pos) maps the geom to its unit shape.
  """
  out = {}
  for g, ids in groups.items():
    pos = geom_xpos[ids]
    rot = geom_xmat[ids]
    size = jnp.maximum(geom_size[ids], 1e-9)
    if g == "quadric":
      is_sphere = jnp.asarray(types[ids] == int(_T.mjGEOM_SPHERE))[:, None]
      scale = jnp.where(is_sphere, size[:, :1], size)
    elif g == "box":
      scale = size
    elif g in ("capsule", "cylinder"):
      scale = jnp.broadcast_to(size[:, :1], size.shape)
      size = size / size[:, :1]  # half-length in radii
    else:
      scale = jnp.ones_like(size)
    out[g] = (pos, rot / scale[:, None, :], size, jnp.asarray(ids, jnp.int32))
  return out


def id_bits(ngeom: int) -> int:
  """Low mantissa bits of the packed depth key that hold a geom id in [0, ngeom].

  Depth keeps 23 - bits bits (relative 2^-17 at 64 geoms), ample for nearest-hit picking.
  """
  bits = max(1, int(np.ceil(np.log2(ngeom + 1))))
  if bits > 12:
    raise ValueError(f"Renderer supports up to 4095 geoms, model has {ngeom}")
  return bits


def pack(t, ids, id_mask: int):
  """Depth t (> 0, inf = miss) and geom ids -> one order-preserving float32 key."""
  t = jnp.minimum(t, MISS)
  bits = jax.lax.bitcast_convert_type(t, jnp.int32)
  bits = (bits & ~id_mask) | ids
  return jax.lax.bitcast_convert_type(bits, jnp.float32)


def unpack(key, id_mask: int):
  """Packed key -> (depth (inf: no hit), geom id (-1: no hit))."""
  bits = jax.lax.bitcast_convert_type(key, jnp.int32)
  hit = key < 0.5 * MISS
  t = jax.lax.bitcast_convert_type(bits & ~id_mask, jnp.float32)
  return jnp.where(hit, t, jnp.inf), jnp.where(hit, bits & id_mask, -1)


def nearest(origin, dirs, params, near, *, id_mask: int, layout: str = "unrolled", geom_chunk=None):
  """Nearest hit over all geoms in `params` for rays origin + t * dirs.

  origin: 3 arrays, each [] (shared) or [P] (per ray); dirs: 3 arrays, each
  [P] or [] (shared); params: `geom_params(...)`; near: hits at t <= near are
  dropped. Returns (t [P] (inf: no hit), geom_id [P] (-1)).

  Every layout is a single-output chain or reduction over the packed key
  (XLA:CPU runs two-output chains ~10x slower).
  """
  if layout == "unrolled":
    key = _nearest_unrolled(origin, dirs, params, near, id_mask)
  elif layout in ("major", "minor"):
    key = _nearest_dense(origin, dirs, params, near, id_mask, layout == "major", geom_chunk)
  else:
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
  # One materialised key array: without the barrier XLA may fuse (= re-run)
  # the whole geom loop into each consumer of the unpacked depth and id.
  return unpack(jax.lax.optimization_barrier(key), id_mask)


def _nearest_dense(origin, dirs, params, near, id_mask, major, geom_chunk):
  """Per geom group a dense [geoms, rays] (major) or [rays, geoms] block, min-reduced."""
  px = (lambda x: x[None]) if major else (lambda x: x[:, None])
  gx = (lambda x: x[:, None]) if major else (lambda x: x[None])
  origin = tuple(px(x) if jnp.ndim(x) else x for x in origin)
  dirs = tuple(px(x) if jnp.ndim(x) else x for x in dirs)
  red = 0 if major else 1

  def block(g, pos, rot, size, ids, valid):
    pos, rot, size, ids, valid = gx(pos), gx(rot), gx(size), gx(ids), gx(valid)
    o = to_local(tuple(origin[i] - pos[..., i] for i in range(3)), rot)
    d = to_local(dirs, rot)
    t = HIT[g](o, d, tuple(size[..., i] for i in range(3)), near)
    return jnp.min(pack(jnp.where(valid, t, jnp.inf), ids, id_mask), axis=red)

  best = None
  for g, (pos, rot, size, ids) in params.items():
    k, c = ids.shape[0], geom_chunk
    valid = jnp.ones_like(ids, bool)
    if c is None or k <= c:
      cur = block(g, pos, rot, size, ids, valid)
    else:  # bounded memory: scan over chunks of c geoms (padding repeats geom 0, masked)
      n = -(-k // c)
      pad = n * c - k
      padded = [jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])])
                for x in (pos, rot, size, ids)]
      padded.append(jnp.concatenate([valid, jnp.zeros((pad,), bool)]))
      chunks = [x.reshape((n, c) + x.shape[1:]) for x in padded]
      first = block(g, *[x[0] for x in chunks])
      cur, _ = jax.lax.scan(lambda acc, xs: (jnp.minimum(acc, block(g, *xs)), None), first,
                            [x[1:] for x in chunks])
    best = cur if best is None else jnp.minimum(best, cur)
  return best


def _nearest_unrolled(origin, dirs, params, near, id_mask):
  """One elementwise chain over rays, geom after geom (running z-buffer):
  memory is O(rays) by construction, whatever XLA fuses."""
  best = None
  for g, (pos, rot, size, ids) in params.items():
    for k in range(ids.shape[0]):
      o = to_local(tuple(origin[i] - pos[k, i] for i in range(3)), rot[k])
      d = to_local(dirs, rot[k])
      key = pack(HIT[g](o, d, tuple(size[k, i] for i in range(3)), near), ids[k], id_mask)
      best = key if best is None else jnp.minimum(best, key)
  shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (*dirs, *origin)))
  return jnp.broadcast_to(best, shape)


def surface_normals(hit, pos, rot, size, code):
  """Analytic unit normals at hit points, per ray, of the geom each ray hit.

  hit, pos, size: 3 arrays [P] each (world hit point; the hit geom's world
  position and its size in MuJoCo's convention, a sphere's radius repeated);
  rot [P, 3, 3] the geom's world rotation; code [P] its `GROUP_CODE` (float).
  Returns (world normals, hit points in the geom frame), 3 arrays [P] each.
  Written componentwise (no per-ray matmuls) so it stays one fused loop.
  """
  s = size
  p = to_local(tuple(hit[i] - pos[i] for i in range(3)), rot)
  zero, one = jnp.zeros_like(p[0]), jnp.ones_like(p[0])
  # quadric: gradient of sum (p_i / s_i)^2
  n_quad = [p[i] / (s[i] * s[i]) for i in range(3)]
  # capsule: away from the axis segment
  n_caps = [p[0], p[1], p[2] - jnp.clip(p[2], -s[1], s[1])]
  # cylinder: side or flat cap, whichever surface the point is closer to
  radial = jnp.sqrt(p[0] * p[0] + p[1] * p[1])
  on_cap = jnp.abs(jnp.abs(p[2]) - s[1]) < jnp.abs(radial - s[0])
  n_cyl = [jnp.where(on_cap, zero, p[0]), jnp.where(on_cap, zero, p[1]),
           jnp.where(on_cap, jnp.sign(p[2]), zero)]
  # box: the face whose normalised coordinate is largest
  q = [jnp.abs(p[i]) / s[i] for i in range(3)]
  kx = (q[0] >= q[1]) & (q[0] >= q[2])
  ky = ~kx & (q[1] >= q[2])
  kz = ~kx & ~ky
  n_box = [jnp.where(k, jnp.sign(p[i]), zero) for i, k in enumerate((kx, ky, kz))]
  n_plane = [zero, zero, one]
  n = []
  for i in range(3):
    v = n_plane[i]
    for name, cand in (("quadric", n_quad), ("capsule", n_caps), ("cylinder", n_cyl),
                       ("box", n_box)):
      v = jnp.where(code == GROUP_CODE[name], cand[i], v)
    n.append(v)
  nw = [n[0] * rot[:, i, 0] + n[1] * rot[:, i, 1] + n[2] * rot[:, i, 2] for i in range(3)]
  inv = jax.lax.rsqrt(jnp.maximum(nw[0] ** 2 + nw[1] ** 2 + nw[2] ** 2, 1e-24))
  return [x * inv for x in nw], p
