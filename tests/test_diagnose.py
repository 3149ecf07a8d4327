"""Held-out action-token accuracy (ddvla_jax.diagnose): windows, padding and the metric."""
import numpy as np
import pytest

from _fixtures import tiny_episodes
from ddvla_jax import diagnose
from ddvla_jax.tokenizer import ActionTokenizer


def test_chunk_target_pads_by_repeating_the_last_action():
  a = np.arange(10, dtype=np.float32).reshape(5, 2)
  np.testing.assert_array_equal(diagnose.chunk_target(a, 3, 4), a[[3, 4, 4, 4]])


class _Oracle:
  """Predicts the expert's chunk exactly on even rows and one bin off on odd rows."""
  horizon, step = 4, 7

  def __init__(self, episodes):
    self.action_tokenizer = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
    _, _, _, self.targets, _, _ = diagnose.heldout_rows(episodes, self.horizon, stride=3)
    self.seen = 0

  def infer(self, obs, rng, return_trace=False):
    import jax.numpy as jnp
    b = len(obs["instruction"])
    t = self.targets[self.seen:self.seen + b]
    tokens = np.asarray(self.action_tokenizer.tokenize_chunk(jnp.asarray(t)))
    odd = (np.arange(self.seen, self.seen + b) % 2 == 1)[:, None]
    # Every token of an odd row wrong, the gripper's too (its ids 0 and K-1 swapped: any other id
    # decodes to one of the two, and the metric reads the decoded actions).
    binary = np.tile(np.asarray(self.action_tokenizer.binary), self.horizon)
    wrong = np.where(binary, 255 - tokens, (tokens + 1) % 255)
    tokens = np.where(odd, wrong, tokens)
    self.seen += b
    actions = np.asarray(self.action_tokenizer.detokenize_chunk(jnp.asarray(tokens)))
    return (actions, tokens, None) if return_trace else actions


def test_heldout_accuracy_scores_exact_bins_per_dim():
  eps = tiny_episodes(per_task=1, steps=12, size=8)
  oracle = _Oracle(eps)
  r = diagnose.heldout_accuracy(oracle, eps, stride=3, batch_size=5)
  n = oracle.targets.shape[0]
  assert r["overall"]["rows"] == n == 3 * 4   # 3 demos x steps 0, 3, 6, 9
  assert r["overall"]["token_accuracy"] == pytest.approx(np.ceil(n / 2) / n)
  assert len(r["overall"]["token_accuracy_per_dim"]) == 7 and r["checkpoint_step"] == 7
  assert set(r["per_instruction"]) == {e["language_instruction"] for e in eps}
  with pytest.raises(ValueError, match="stride"):
    diagnose.heldout_rows(eps, 4, stride=0)


def _mjx_results(success_fn, suite="spatial", tasks=(0, 4)):
  """A valid MJX results dict whose (task, init) outcomes are success_fn(task_id, init_id) -> bool."""
  from ddvla_jax.evaluation import results as results_lib
  init_ids = list(range(50))
  rows = []
  for t in tasks:
    by_init = [int(bool(success_fn(t, i))) for i in init_ids]
    rows.append({"task_id": t, "name": f"t{t}", "instruction": "i", "episodes": 50, "successes": sum(by_init),
                 "success_rate": sum(by_init) / 50, "success_by_init": by_init, "decode_failures": 0})
  k = sum(r["successes"] for r in rows)
  r = {"benchmark": "mjx", "suite": suite, "perturbation": None, "tasks": rows, "success_rate": k / (50 * len(tasks)),
       "episodes": 50 * len(tasks), "seeds": {"rng": 0, "init_ids": init_ids}, "decoder": {},
       "checkpoint_step": 1, "device": "cpu:cpu", "date": "2026-12-22", "wall_time_s": 1.0, "decode_failures": 0}
  results_lib.validate(r)
  return r


def test_success_by_position_finds_the_body_that_decides_success(tmp_path):
  """Task 4 succeeds exactly when bowl_a sits at y > its mean, task 0 everywhere: the analysis names
  bowl_a.y (r > 0.8) for task 4, no body for task 0 (nothing to explain), and counts runs per init."""
  from ddvla_jax.envs.suite import init_layout
  from ddvla_jax.evaluation import layout
  ys = np.array([init_layout("spatial", 4, i)["bowl_a"][1] for i in range(50)])
  decide = lambda t, i: t == 0 or ys[i] > ys.mean()
  a = layout.analyse([_mjx_results(decide), _mjx_results(decide)])
  t0, t4 = a["tasks"]
  assert t4["best"] == "bowl_a.y" and t4["r"] > 0.8, t4["best"]
  assert t4["count_by_init"] == [2 * int(y > ys.mean()) for y in ys]
  assert t0["best"] is None and t0["r"] is None and t0["success_rate"] == 1.0
  assert a["devices"] == ["cpu:cpu"] and layout._card(a) == " (cpu:cpu)"  # the figures' titles name the card
  assert max(abs(v) for v in t4["best_displacement_cm"]) <= 1.0 + 1e-6  # spatial noise: +-1 cm
  # Runs of different eval set-ups are refused; the CLI writes the JSON and the figure.
  with pytest.raises(Exception, match="differ in suite"):
    layout.analyse([_mjx_results(decide), _mjx_results(decide, tasks=(0, 5))])
  import json
  files = []
  for k in range(2):
    files.append(str(tmp_path / f"r{k}.json"))
    json.dump(_mjx_results(decide), open(files[-1], "w"))
  assert layout.main(files + [f"--out={tmp_path / 'out'}"]) == 0
  assert json.load(open(tmp_path / "out" / "by_position.json"))["tasks"][1]["best"] == "bowl_a.y"
  assert (tmp_path / "out" / "by_position.png").stat().st_size > 10_000
  assert layout.main([str(tmp_path / "missing.json"), f"--out={tmp_path / 'o2'}"]) == 2


def test_success_by_spot_shows_a_policy_that_always_goes_to_one_spot(tmp_path):
  """Object: the target (item0) and three distractors are shuffled over four box spots per init. A policy
  that succeeds only where item0 sits at the spot nearest the basket has all its successes in that spot's
  row; in spatial every body keeps one spot per task, so no table is made there."""
  from ddvla_jax.envs.suite import init_layout
  from ddvla_jax.evaluation import layout
  xy = lambda t, i: np.asarray(init_layout("object", t, i)["item0"][:2])
  near = lambda t, i: abs(xy(t, i)[0] - 0.41) < 0.05 and abs(xy(t, i)[1] - 0.02) < 0.05
  a = layout.analyse([_mjx_results(near, suite="object", tasks=(0, 3)), _mjx_results(near, suite="object", tasks=(0, 3))])
  spots = a["by_spot"]["item0"]
  assert len(spots) == 4, spots                          # four box spots, each holding the target ~a quarter of the time
  assert sum(s["episodes"] for s in spots) == 2 * 2 * 50  # runs x tasks x inits
  hit = [s for s in spots if s["successes"]]
  assert len(hit) == 1 and hit[0]["rate"] == 1.0 and abs(hit[0]["xy"][0] - 0.41) < 0.02, spots
  assert all(s["rate"] == 0.0 for s in spots if s is not hit[0])
  assert "basket" not in a["by_spot"]                     # it only moves by the init noise
  sp = layout.analyse([_mjx_results(lambda t, i: i % 2 == 0)])
  assert sp["by_spot"] == {}
  import json
  f = str(tmp_path / "r.json")
  json.dump(_mjx_results(near, suite="object", tasks=(0, 3)), open(f, "w"))
  assert layout.main([f, f"--out={tmp_path / 'out'}"]) == 0
  assert len(json.load(open(tmp_path / "out" / "by_position.json"))["by_spot"]["item0"]) == 4
  assert (tmp_path / "out" / "by_spot.png").stat().st_size > 10_000


def test_visibility_projects_like_a_pinhole_and_finds_the_grasp_step():
  from ddvla_jax.evaluation import visibility
  # A camera at the origin looking down -z with identity axes; fovy 90 degrees: f = size / 2.
  cam_pos, cam_mat = np.zeros(3), np.eye(3)
  uv = visibility.project(np.array([[0.0, 0.0, -2.0], [0.5, 0.25, -1.0], [0.0, 0.0, 1.0]]), cam_pos, cam_mat, 90.0, 64)
  np.testing.assert_allclose(uv[0], [0.0, 0.0], atol=1e-9)
  np.testing.assert_allclose(uv[1], [16.0, -8.0], rtol=1e-9)  # image v grows downwards
  assert np.isnan(uv[2]).all()  # behind the camera
  # 1 cm along x at 1 m depth is f * 0.01 px; along y (the world axis) it is the camera's -v.
  px = visibility.shift_pixels(np.array([0.0, 0.0, -1.0]), cam_pos, cam_mat, 90.0, 128, 0.01)
  assert abs(px["x"] - 0.64) < 1e-3 and abs(px["y"] - 0.64) < 1e-3
  # Rotating the camera 90 degrees about z swaps which world axis moves u.
  rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
  uv = visibility.project(np.array([0.5, 0.0, -1.0]), cam_pos, rot, 90.0, 64)
  np.testing.assert_allclose(uv, [0.0, 16.0], atol=1e-9)
  # The grasp step: the first step whose gripper sign differs from the first, padding ignored.
  g = np.array([[-1, -1, -1], [-1, 1, -1], [1, 1, -1], [1, 1, 1]], float)  # [T=4, B=3]
  actions = np.zeros((4, 3, 7))
  actions[..., 6] = g
  done = np.zeros((4, 3), bool)
  done[3, 2] = True  # episode 2 ends before it closes
  np.testing.assert_array_equal(visibility._grasp_steps(actions, done), [2, 1, -1])


def test_visibility_cli_refuses_bad_sizes_and_inits(tmp_path):
  from ddvla_jax.evaluation import visibility
  for argv, msg in ((["--sizes=64,x"], "comma-separated integers"), (["--sizes=0"], "positive"),
                    (["--inits=51"], "1..50")):
    with pytest.raises(SystemExit) as e:
      visibility.main(argv + [f"--out={tmp_path}"])
    assert msg in str(e.value)


def test_policy_success_is_split_by_where_the_blind_replay_wins(tmp_path):
  """A policy that succeeds exactly where the blind replay does scores 100% on those cells and 0% on
  the others; a second run that fails everywhere halves both; the CLI reads a measured
  visibility.json and refuses results of another eval set-up."""
  import json
  from ddvla_jax.evaluation import visibility
  blind_ok = lambda t, i: t == 0 or i % 5 != 0  # task 0 won everywhere, task 4 loses 10 of 50
  blind = {"suite": "spatial", "inits_per_task": 50, "success": 0.8,
           "tasks": [{"task_id": t, "name": f"t{t}", "success": 0.8, "success_by_init": [blind_ok(t, i) for i in range(50)]}
                     for t in (0, 4)]}
  follows = _mjx_results(blind_ok)
  c = visibility.against_blind(blind, [follows])
  assert (c["cells_blind_ok"], c["cells_blind_fail"]) == (90, 10)
  assert c["policy_where_blind_ok"] == 1.0 and c["policy_where_blind_fails"] == 0.0 and c["policy"] == 0.9
  c = visibility.against_blind(blind, [follows, _mjx_results(lambda t, i: False)])
  assert c["policy_where_blind_ok"] == 0.5 and c["per_task"] == [0.5, 0.4]
  assert c["per_task_where_blind_ok"] == [0.5, 0.5] and c["per_task_where_blind_fails"] == [None, 0.0]
  measured = tmp_path / "visibility.json"
  measured.write_text(json.dumps({"rows": [], "blind": blind}))
  res_file = tmp_path / "r.json"
  res_file.write_text(json.dumps(follows))
  assert visibility.main([f"--measured={measured}", f"--out={tmp_path / 'o'}", "--results", str(res_file)]) == 0
  written = json.loads((tmp_path / "o" / "visibility.json").read_text())
  assert written["against_blind"]["policy_where_blind_ok"] == 1.0
  assert "100.0% on the 90 (task, init) cells" in (tmp_path / "o" / "visibility.md").read_text()
  assert (tmp_path / "o" / "blind_replay.png").stat().st_size > 0
  other = tmp_path / "goal.json"
  other.write_text(json.dumps(_mjx_results(blind_ok, suite="goal")))
  with pytest.raises(SystemExit, match="blind replay is of suite 'spatial'"):
    visibility.main([f"--measured={measured}", f"--out={tmp_path / 'o2'}", "--results", str(other)])
  with pytest.raises(SystemExit, match="not a visibility.json"):
    visibility.main([f"--measured={res_file}", f"--out={tmp_path / 'o3'}"])


@pytest.mark.slow
def test_blind_replay_runs_the_mean_trajectory_and_applies_the_transform():
  """On init 0 of every spatial task the blind replay wins most tasks (84.6% over all 500 inits,
  `benchmarks/results/mjx_spatial_blind_replay/`); a transform that zeroes the motion keeps the arm
  at home, so nothing succeeds."""
  import jax.numpy as jnp
  from ddvla_jax.evaluation import visibility
  r = visibility.blind_replay("spatial", inits=1)
  assert len(r["tasks"]) == 10 and all(len(t["success_by_init"]) == 1 for t in r["tasks"])
  assert r["success"] >= 0.6
  still = visibility.blind_replay("spatial", inits=1, transform=lambda a: a.at[:, :6].set(0.0))
  assert still["success"] == 0.0


def test_label_clipping_names_a_saturated_command_the_quantile_bounds_cut():
  """The stove knob's case: 5 steps of 1000 at yaw 1.0, the rest within +-0.2. q01 / q99 bounds cut the
  turn to ~0.2 (its labels say a fifth of what the demo did); min / max bounds keep it to a bin."""
  from ddvla_jax.data import stats as stats_lib
  from ddvla_jax.tokenizer import ActionTokenizer
  rng = np.random.default_rng(0)
  acts = rng.uniform(-0.2, 0.2, (1000, 7)).astype(np.float32)
  acts[:, 6] = np.sign(acts[:, 6])
  acts[500:505, 5] = 1.0
  eps = [{"action": acts[:500], "language_instruction": "push"},
         {"action": acts[500:], "language_instruction": "turn on the stove"}]
  stats = {"action": {"q01": np.quantile(acts, 0.01, 0).tolist(), "q99": np.quantile(acts, 0.99, 0).tolist(),
                      "min": acts.min(0).tolist(), "max": acts.max(0).tolist()}}
  res = {}
  for mode in ("quantile", "range"):
    tok = ActionTokenizer.from_stats(*stats_lib.action_bounds(stats, mode))
    back = np.asarray(tok.decode(tok.encode(acts[500:505])))[:, 5]
    res[mode] = {"back": back, "result": {"per_instruction": {
        e["language_instruction"]: {"clipped": diagnose.label_clipping(tok, [e])} for e in eps}}}
  assert np.all(res["quantile"]["back"] < 0.25) and np.allclose(res["range"]["back"], 1.0, atol=1.3 / 255)
  stove = res["quantile"]["result"]["per_instruction"]["turn on the stove"]["clipped"]
  assert stove["steps"][5] >= 5 / 500 and stove["magnitude"][5] > 0.05  # (and ~2% of the uniform steps, by a hair)
  warn = diagnose.clipping_warnings(res["quantile"]["result"])
  assert any("dim 5" in w and "'turn on the stove'" in w and "action_bounds=range" in w for w in warn), warn
  assert not any("'push'" in w and "dim 5" in w for w in warn)
  assert diagnose.clipping_warnings(res["range"]["result"]) == []
  with pytest.raises(ValueError, match="unknown action bounds 'median'"):
    stats_lib.action_bounds(stats, "median")


@pytest.mark.slow
def test_the_stove_knobs_labels_replayed_fail_with_quantile_bounds_and_succeed_with_range():
  """Init 0 of goal's "turn on the stove": the demo's own actions replayed open loop turn the knob on; the same
  actions through a q01 / q99 tokenizer (the turn's yaw 1.0 cut to ~0.22) leave it short; through a
  min / max tokenizer they turn it on again. The closed-loop expert hides the cut (it turns for longer)."""
  from ddvla_jax.evaluation import visibility
  q = visibility.quantized("goal", inits=1, bounds="quantile")
  r = visibility.quantized("goal", inits=1, bounds="range")
  stove = 9  # ddvla_jax.envs.tasks: goal task 9, turn_on_stove
  assert q["per_task"][stove][3] == 1.0 and r["per_task"][stove][3] == 1.0    # unquantized replay: on
  assert q["per_task"][stove][2] == 0.0 and r["per_task"][stove][2] == 1.0    # labels: short / on
  assert q["bounds"][1][5] < 0.3 and r["bounds"][1][5] == pytest.approx(1.0)
  with pytest.raises(ValueError, match="unknown action bounds"):
    visibility.quantized("goal", inits=1, bounds="q95")
