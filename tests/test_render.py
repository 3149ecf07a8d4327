"""Renderer geometry vs MuJoCo's exact CPU ray caster (mj_multiRay), shading and API."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from PIL import Image

from ddvla_jax.envs.render import Renderer

# Every primitive type, a hidden collision-only geom (group 3), an invisible
# geom (alpha 0), a material colour, an articulated arm carrying a wrist camera
# and a free-floating body.
XML = """
<mujoco>
  <visual><map znear="0.01"/></visual>
  <asset><material name="red" rgba="0.9 0.1 0.1 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="table" type="box" pos="0 0 0.2" size="0.4 0.3 0.02" rgba="0.6 0.4 0.2 1"/>
    <geom name="ball" type="sphere" pos="0.2 0.1 0.27" size="0.05" material="red"/>
    <geom name="egg" type="ellipsoid" pos="-0.2 0.1 0.28" size="0.04 0.06 0.03" euler="0 0 30"
          rgba="0.1 0.8 0.1 1"/>
    <geom name="can" type="cylinder" pos="0 -0.15 0.27" size="0.03 0.05" rgba="0.1 0.1 0.9 1"/>
    <geom name="hidden" type="box" pos="0 0 0.5" size="0.5 0.5 0.01" group="3"/>
    <geom name="ghost" type="box" pos="0 0 0.55" size="0.5 0.5 0.01" rgba="1 1 1 0"/>
    <camera name="agentview" pos="0.9 0 0.9" xyaxes="0 1 0 -0.6 0 0.8" fovy="45"/>
    <body name="arm" pos="0 0 0.6">
      <joint name="j1" type="hinge" axis="0 0 1" range="-1 1"/>
      <joint name="j2" type="hinge" axis="0 1 0" range="-0.3 0.3"/>
      <geom name="link" type="capsule" fromto="0 0 0 0.25 0 0" size="0.03" rgba="0.9 0.9 0.2 1"/>
      <body name="hand" pos="0.25 0 0">
        <geom name="palm" type="box" size="0.03 0.05 0.02" euler="0 20 10" rgba="0.3 0.3 0.3 1"/>
        <geom name="f1" type="capsule" pos="0.05 0.03 -0.06" size="0.01 0.03" rgba="0.8 0.3 0.8 1"/>
        <geom name="f2" type="capsule" pos="0.05 -0.03 -0.06" size="0.01 0.03" rgba="0.8 0.3 0.8 1"/>
        <camera name="wrist" pos="0 0 -0.035" xyaxes="0 -1 0 0.95 0 0.3" fovy="75"/>
      </body>
    </body>
    <body name="obj" pos="0.1 -0.05 0.3">
      <freejoint/>
      <geom name="cube" type="box" size="0.03 0.03 0.03" rgba="0.2 0.9 0.9 1"/>
      <geom name="knob" type="sphere" pos="0 0 0.04" size="0.015" rgba="1 0.5 0 1"/>
    </body>
  </worldbody>
</mujoco>
"""
CAMS = ("agentview", "wrist")


@pytest.fixture(scope="module")
def model():
  return mujoco.MjModel.from_xml_string(XML)


def gid(m, name):
  return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def random_data(m, seed):
  rng = np.random.default_rng(seed)
  d = mujoco.MjData(m)
  d.qpos[0] = rng.uniform(-0.8, 0.8)
  d.qpos[1] = rng.uniform(-0.3, 0.3)
  d.qpos[2:5] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.25, 0.4)]
  q = rng.normal(size=4)
  d.qpos[5:9] = q / np.linalg.norm(q)
  mujoco.mj_forward(m, d)
  return d


def poses(ds):
  """Stacks MjData poses into the renderer's batched mjx.Data-like inputs."""
  return (np.stack([d.geom_xpos for d in ds]), np.stack([d.geom_xmat.reshape(-1, 3, 3) for d in ds]),
          np.stack([d.cam_xpos for d in ds]), np.stack([d.cam_xmat.reshape(-1, 3, 3) for d in ds]))


def reference_segmentation(m, d, cam_name, height, width, with_depth=False):
  """Geom id per pixel from mj_multiRay, with rays from MuJoCo's camera convention
  (camera-frame z = -1, so the ray distance is the depth along the view axis)."""
  cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam_name)
  tan_y = np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
  tan_x = tan_y * width / height
  v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
  x = (2 * (u + 0.5) / width - 1) * tan_x
  y = (1 - 2 * (v + 0.5) / height) * tan_y  # row 0 is the top of the image
  local = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
  vec = local @ d.cam_xmat[cid].reshape(3, 3).T
  n = vec.shape[0]
  geomid = np.zeros(n, np.int32)
  dist = np.zeros(n)
  mujoco.mj_multiRay(m, d, d.cam_xpos[cid].copy(), vec.reshape(-1).copy(),
                     np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, geomid, dist, None, n,
                     mujoco.mjMAXVAL)
  seg = np.where(dist >= 0, geomid, -1).reshape(height, width)
  return (seg, np.where(dist >= 0, dist, np.inf).reshape(height, width)) if with_depth else seg


@pytest.mark.parametrize("layout,geom_chunk,hw", [("unrolled", None, (40, 40)), ("major", None, (40, 40)),
                                                  ("minor", 2, (32, 48))])
def test_segmentation_matches_mj_ray(model, layout, geom_chunk, hw):
  h, w = hw
  r = Renderer(model, CAMS, h, w, layout=layout, geom_chunk=geom_chunk)
  ds = [random_data(model, s) for s in range(3)]
  depth, seg = map(np.asarray, r.trace(*poses(ds)))
  assert seg.shape == (3, 2, h, w) and seg.dtype == np.int32 and depth.dtype == np.float32
  for b, d in enumerate(ds):
    for v, cam in enumerate(CAMS):
      ref, ref_depth = reference_segmentation(model, d, cam, h, w, with_depth=True)
      assert len(np.unique(ref)) >= 4, "view should see several geoms to be a real test"
      agree = seg[b, v] == ref
      assert agree.mean() >= 0.99, (b, cam, agree.mean())
      hit = agree & (ref >= 0)
      np.testing.assert_allclose(depth[b, v][hit], ref_depth[hit], rtol=1e-4)
      assert np.isinf(depth[b, v][ref < 0]).all()


@pytest.fixture(scope="module")
def rend(model):
  """One renderer shared by the RGB tests (each new config or batch size recompiles).

  layout="major" compiles fastest; shading is layout-independent and every
  layout's ray casting is checked against mj_ray above."""
  return Renderer(model, CAMS, 24, 32, light_dir=(0.0, 0.2, -1.0), layout="major")


def test_render_shapes_dtypes_and_hidden_geoms(model, rend):
  ds = [random_data(model, s) for s in range(2)]
  img = rend.render(*poses(ds))
  assert img.shape == (2, 2, 24, 32, 3) and img.dtype == jnp.uint8
  seg = np.asarray(rend.segment(*poses(ds)))
  assert gid(model, "hidden") not in seg and gid(model, "ghost") not in seg
  assert rend.visible_geom_ids.tolist() == [i for i in range(model.ngeom)
                                            if i not in (gid(model, "hidden"), gid(model, "ghost"))]
  # Unbatched poses give unbatched outputs.
  one = rend.segment(*[x[0] for x in poses(ds)])
  np.testing.assert_array_equal(np.asarray(one), seg[0])
  # Turning group 3 on reveals the collision-only plate (it hangs above the table).
  r3 = Renderer(model, ("agentview",), 24, 32, geom_group_mask=(1, 1, 1, 1, 0, 0), layout="major")
  assert gid(model, "hidden") in np.asarray(r3.segment(*poses(ds)))


def test_material_colour_and_background(model, rend):
  d = random_data(model, 0)
  img = np.asarray(rend.render(*poses([d, d])))[0, 0].astype(int)
  seg = np.asarray(rend.segment(*poses([d, d])))[0, 0]
  ball = seg == gid(model, "ball")
  assert ball.sum() > 3
  assert (img[ball][:, 0] > 2 * img[ball][:, 1]).all()  # the material is red
  bg = seg == -1
  assert bg.any() and (img[bg] == np.round(np.array([0.12, 0.13, 0.16]) * 255)).all()


def test_per_env_rgba_override_changes_only_that_geom(model, rend):
  d = random_data(model, 1)
  p = poses([d, d])
  rgba = np.broadcast_to(model.geom_rgba, (2, model.ngeom, 4)).copy()  # raw model colours
  k = gid(model, "table")
  rgba[1, k] = [0.0, 1.0, 0.0, 1.0]
  img = np.asarray(rend.render(*p, geom_rgba=rgba))
  base = np.asarray(rend.render(*p))
  seg = np.asarray(rend.segment(*p))[1]
  np.testing.assert_array_equal(img[0], base[0])  # env 0 keeps the defaults (materials too)
  changed = np.any(img[1] != base[1], axis=-1)
  assert changed.any()
  np.testing.assert_array_equal(changed, seg == k)
  assert (img[1][changed][:, 1] > img[1][changed][:, 0]).all()  # greenish where changed


def test_appearance_checker_and_specular(model, rend):
  d = random_data(model, 1)
  p = poses([d, d])
  seg = np.asarray(rend.segment(*p))[0]
  plain = np.asarray(rend.render(*p)).astype(int)
  floor, ball = gid(model, "floor"), gid(model, "ball")
  chk = np.zeros((2, model.ngeom))
  chk[1, floor] = 0.1
  spec = np.zeros((2, model.ngeom))
  spec[1, ball] = 1.0
  img = np.asarray(rend.render(*p, geom_checker=chk, geom_specular=spec)).astype(int)
  np.testing.assert_array_equal(img[0], plain[0])  # env 0: no appearance change
  changed = np.any(img[1] != plain[1], axis=-1)
  assert not changed[(seg != floor) & (seg != ball)].any()
  on_floor = seg == floor
  ratio = img[1][on_floor].sum(-1) / np.maximum(plain[1][on_floor].sum(-1), 1)
  dark = np.abs(ratio - 0.6) < 0.05
  assert 0.2 < dark.mean() < 0.8 and (np.abs(ratio[~dark] - 1) < 0.02).all()  # two shades
  assert img[1][seg == ball].max() > plain[1][seg == ball].max()  # a highlight
  assert (img[1][seg == ball] >= plain[1][seg == ball]).all()
  with pytest.raises(ValueError, match="geom_checker"):
    rend.render(*p, geom_checker=np.zeros(3))


def test_size_override_grows_geom(model, rend):
  d = random_data(model, 2)
  k = gid(model, "ball")
  size = np.array(model.geom_size)
  size[k, 0] *= 1.6
  small = np.asarray(rend.segment(*poses([d, d])))
  big = np.asarray(rend.segment(*poses([d, d]), geom_size=size))
  assert (big == k).sum() > 1.8 * (small == k).sum() > 0


def test_image_changes_when_body_moves(model, rend):
  d0 = random_data(model, 3)
  d1 = mujoco.MjData(model)
  d1.qpos[:] = d0.qpos
  d1.qpos[2] += 0.08  # slide the free cube along +x (towards the camera)
  mujoco.mj_forward(model, d1)
  seg = np.asarray(rend.segment(*poses([d0, d1])))
  img = np.asarray(rend.render(*poses([d0, d1])))
  k = gid(model, "cube")
  assert (seg[:, 0] == k).any(axis=(1, 2)).all()
  assert not np.array_equal(seg[0, 0] == k, seg[1, 0] == k)
  assert np.any(img[0, 0] != img[1, 0])
  # Static parts of the scene far from the cube are unchanged.
  np.testing.assert_array_equal(seg[0, 0, :4], seg[1, 0, :4])


def test_camera_orientation_and_fovy(model):
  """A small sphere placed in the camera's upper-left (camera frame: -z forward,
  x right, y up) shows up at the pixel a pinhole model predicts."""
  xml = """<mujoco><worldbody>
    <camera name="c" pos="0.3 -0.2 1.0" xyaxes="0.8 0.6 0 -0.48 0.64 0.6" fovy="50"/>
    <body name="b" mocap="true"><geom name="s" type="sphere" size="0.01"/></body>
  </worldbody></mujoco>"""
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  h, w = 60, 80
  tan_y = np.tan(np.deg2rad(25))
  cam_pt = np.array([-0.5 * tan_y * (w / h), 0.6 * tan_y, -1.0]) * 0.8  # upper left
  world = d.cam_xpos[0] + d.cam_xmat[0].reshape(3, 3) @ cam_pt
  d.mocap_pos[0] = world
  mujoco.mj_forward(m, d)
  r = Renderer(m, ("c",), h, w)
  seg = np.asarray(r.segment(*poses([d])))[0, 0]
  rows, cols = np.nonzero(seg == 0)
  assert rows.size > 0
  exp_col = (-0.5 + 1) / 2 * w  # x = -0.5 of the half-width
  exp_row = (1 - 0.6) / 2 * h  # y = +0.6 of the half-height, row 0 on top
  assert abs(rows.mean() + 0.5 - exp_row) < 1.0 and abs(cols.mean() + 0.5 - exp_col) < 1.0


def test_shadows_darken_floor_under_table(model, rend):
  d = random_data(model, 0)
  shad = Renderer(model, CAMS, 24, 32, light_dir=(0.0, 0.2, -1.0), shadows=True, layout="major")
  p = poses([d, d])
  seg = np.asarray(rend.segment(*p))[0, 0]
  a = np.asarray(rend.render(*p))[0, 0].astype(int)
  b = np.asarray(shad.render(*p))[0, 0].astype(int)
  floor = seg == gid(model, "floor")
  # Floor pixels under the table get darker; nothing gets brighter.
  assert (b <= a).all()
  assert (b[floor].sum(-1) < a[floor].sum(-1)).mean() > 0.1
  # The table top is lit from above; only the objects on it shade parts of it.
  table = seg == gid(model, "table")
  assert (b[table].sum(-1) == a[table].sum(-1)).mean() > 0.7


def test_jit_and_vmap_compose(model, rend):
  ds = [random_data(model, s) for s in range(4)]
  p = [jnp.asarray(x) for x in poses(ds)]
  ref = np.asarray(rend.segment(*p))
  inside = jax.jit(lambda *a: rend.segment(*a))(*p)
  np.testing.assert_array_equal(np.asarray(inside), ref)
  # [4, ...] as [2, 2, ...] through an outer vmap gives the same images.
  nested = jax.vmap(lambda *a: rend.segment(*a))(*[x.reshape((2, 2) + x.shape[1:]) for x in p])
  np.testing.assert_array_equal(np.asarray(nested).reshape(ref.shape), ref)
  # Sequential chunks of 3 states (last chunk padded) give the same result.
  chunked = Renderer(model, CAMS, 24, 32, batch_chunk=3, layout="major")
  np.testing.assert_array_equal(np.asarray(chunked.segment(*p)), ref)
  # Both ways of fetching per-pixel geom data for shading give the same image.
  rgb = {g: np.asarray(Renderer(model, ("agentview",), 12, 12, layout="major", row_gather=g)
                       .render(*p[:2], p[2], p[3])) for g in ("gather", "onehot")}
  np.testing.assert_array_equal(rgb["gather"], rgb["onehot"])
  # geom_xmat / cam_xmat as [B, N, 9] are accepted too.
  p9 = [p[0], p[1].reshape(4, -1, 9), p[2], p[3].reshape(4, -1, 9)]
  np.testing.assert_array_equal(np.asarray(rend.segment(*p9)), ref)


def test_bad_inputs_give_clear_errors(model):
  with pytest.raises(ValueError, match="camera 'nope' not in model.*agentview"):
    Renderer(model, ("agentview", "nope"))
  with pytest.raises(ValueError, match="geom_group_mask"):
    Renderer(model, CAMS, geom_group_mask=(1, 1))
  r = Renderer(model, CAMS, 8, 8)
  gx, gm, cx, cm = poses([random_data(model, 0)])
  with pytest.raises(ValueError, match="geom_xmat"):
    r.render(gx, gm[:, :, :2], cx, cm)
  with pytest.raises(ValueError, match="geom_xpos"):
    r.render(gx[:, :3], gm, cx, cm)
  with pytest.raises(ValueError, match="cam_xpos"):
    r.render(gx, gm, cx[:, :1], cm)
  # A one-camera renderer also takes just its camera's poses.
  rw = Renderer(model, ("wrist",), 8, 8, layout="major")
  wid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
  np.testing.assert_array_equal(np.asarray(rw.segment(gx, gm, cx[:, wid:wid + 1], cm[:, wid:wid + 1])),
                                np.asarray(rw.segment(gx, gm, cx, cm)))
  with pytest.raises(ValueError, match="geom_rgba"):
    r.render(gx, gm, cx, cm, geom_rgba=np.ones((3, 4)))
  mesh_xml = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
    <worldbody><geom type="mesh" mesh="t"/><camera name="c"/></worldbody></mujoco>"""
  mm = mujoco.MjModel.from_xml_string(mesh_xml)
  with pytest.raises(ValueError, match="MESH"):
    Renderer(mm, ("c",))
  Renderer(mm, ("c",), geom_group_mask=(0, 1, 1, 0, 0, 0))  # hidden mesh is fine


# --- video.py ----------------------------------------------------------------

from ddvla_jax.envs import video  # noqa: E402


def test_write_video_gif_roundtrip_and_mp4_fallback(tmp_path, monkeypatch):
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 256, (5, 2, 16, 12, 3), dtype=np.uint8)  # [T, V, H, W, 3]
  out = video.write_video(str(tmp_path / "ep.gif"), frames, fps=10)
  assert out.endswith("ep.gif")
  with Image.open(out) as im:
    assert im.n_frames == 5 and im.size == (24, 16)  # views side by side
    im.seek(0)
    first = np.asarray(im.convert("RGB"))
  # GIF palettes quantise; the first frame is close to the input.
  assert np.abs(first.astype(int) - video.hstack_views(frames[0]).astype(int)).mean() < 40
  monkeypatch.setattr(video, "mp4_available", lambda: False)
  out = video.write_video(str(tmp_path / "sub" / "ep2.mp4"), frames[:, 0])
  assert out.endswith("ep2.gif") and (tmp_path / "sub" / "ep2.gif").exists()
  with pytest.raises(ValueError, match="frames"):
    video.write_video(str(tmp_path / "x.gif"), frames[0, 0])
  with pytest.raises(ValueError, match=".mp4 or .gif"):
    video.write_video(str(tmp_path / "x.avi"), frames[:, 0])


@pytest.mark.skipif(not video.mp4_available(), reason="no ffmpeg backend (pip install -e .[video])")
def test_write_video_mp4_keeps_the_frames_and_their_size(tmp_path):
  # yuv420p needs even sizes: an odd side is padded by one pixel, never rescaled to a
  # multiple of 16 (imageio's default), which would stretch a 24 x 18 view to 32 x 32.
  import imageio.v2 as iio
  frames = np.zeros((7, 17, 24, 3), np.uint8)
  frames[:, :, :12] = 255  # left half white
  out = video.write_video(str(tmp_path / "ep.mp4"), frames, fps=10)
  assert out.endswith("ep.mp4")
  read = np.stack(iio.mimread(out, memtest=False))
  assert read.shape == (7, 18, 24, 3)
  assert read[:, :17, :11].min() > 200 and read[:, :17, 13:].max() < 60  # not stretched sideways


def test_contact_sheet_layout_labels_and_png(tmp_path):
  imgs = [np.full((10, 20, 3), 40 * i, np.uint8) for i in range(5)]
  plain = video.contact_sheet(imgs, None, cols=3, pad=2)
  assert plain.shape == (2 * 12 + 2, 3 * 22 + 2, 3) and plain.dtype == np.uint8
  # Cell (row 1, col 1) holds image 4.
  assert (plain[2 + 12:2 + 12 + 10, 2 + 22:2 + 22 + 20] == 160).all()
  labelled = video.contact_sheet(imgs, [f"task {i}" for i in range(5)], cols=3, pad=2, scale=2)
  assert labelled.shape[1] == 3 * 42 + 2 and labelled.shape[0] > 2 * 22
  cap = labelled[2 + 20:2 + 20 + 12, 2:42]  # caption strip under image 0
  assert (cap < 128).any() and (cap == 255).any()  # dark text on white
  two_views = video.contact_sheet([np.zeros((2, 8, 8, 3), np.uint8)], ["a"], cols=4, pad=0)
  assert two_views.shape[1] == 16
  with pytest.raises(ValueError, match="one entry per image"):
    video.contact_sheet(imgs, ["a"], cols=2)
  ann = video.annotate(imgs[4], "put the red cube in the basket")
  assert ann.shape == imgs[4].shape and not np.array_equal(ann, imgs[4])
  p = video.save_png(str(tmp_path / "s" / "sheet.png"), labelled)
  with Image.open(p) as im:
    np.testing.assert_array_equal(np.asarray(im.convert("RGB")), labelled)


def test_suite_scene_segmentation_matches_mj_ray():
  """The real tabletop suite model (robot + objects), home pose with jittered objects."""
  envs = pytest.importorskip("ddvla_jax.envs")
  if not hasattr(envs, "make_env"):
    pytest.skip("ddvla_jax.envs.make_env not available")
  from ddvla_jax.envs import scene
  m = envs.make_env("spatial", render=False).mj_model
  rng = np.random.default_rng(0)
  ds = []
  for _ in range(2):
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos(m)
    for j in np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE):
      d.qpos[m.jnt_qposadr[j]:m.jnt_qposadr[j] + 2] += rng.uniform(-0.03, 0.03, 2)
    mujoco.mj_forward(m, d)
    ds.append(d)
  r = Renderer(m, CAMS, 40, 40, layout="major")
  seg = np.asarray(r.segment(*poses(ds)))
  for b, d in enumerate(ds):
    for v, cam in enumerate(CAMS):
      ref = reference_segmentation(m, d, cam, 40, 40)
      assert len(np.unique(ref)) >= 4
      assert (seg[b, v] == ref).mean() >= 0.99, (b, cam)


def test_camera_rays_are_the_raycast_pixel_rays_and_layouts_are_checked(model):
  from ddvla_jax.envs import raycast
  r = Renderer(model, CAMS, 6, 10)
  rays = r.camera_rays
  assert rays.shape == (2, 60, 3) and rays.dtype == np.float32 and (rays[..., 2] == -1).all()
  for v, cam in enumerate(CAMS):
    fovy = float(model.cam_fovy[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)])
    np.testing.assert_array_equal(rays[v], raycast.pixel_rays(fovy, 6, 10).astype(np.float32))
  assert rays[0, 0, 0] < 0 < rays[0, 0, 1]  # pixel 0 is the top-left
  rays[:] = 0  # a copy: the renderer's own rays are untouched
  assert (r.camera_rays[..., 2] == -1).all()
  with pytest.raises(ValueError, match="layout"):
    Renderer(model, CAMS, 6, 10, layout="diagonal")
  with pytest.raises(ValueError, match="layout"):
    raycast.nearest((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), {}, 0.0, id_mask=1, layout="diagonal")
