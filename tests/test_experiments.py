"""experiments/: decode_ablations.py and action_heads.py (plans, resuming from valid files, tables built from files)."""
import json
import os

import pytest

from _fixtures import load_module
from ddvla_jax.evaluation.table import format_mean_spread, seed_summary

abl = load_module("experiments/decode_ablations.py")


def _result(rate, episodes=10, suite="goal"):
  k = int(round(rate * episodes))
  return {"benchmark": "mjx", "suite": suite, "perturbation": None,
          "tasks": [{"task_id": 0, "name": "t", "instruction": "i", "episodes": episodes, "successes": k,
                     "success_rate": k / episodes}],
          "success_rate": k / episodes, "episodes": episodes, "seeds": {}, "decoder": {},
          "checkpoint_step": 1, "device": "cpu:cpu", "date": "2026-12-15", "wall_time_s": 1.0}


def test_seed_summary_mean_std_and_refuses_mixed_runs():
  s = seed_summary([_result(0.5), _result(0.7), _result(0.9)])
  assert s["mean"] == pytest.approx(0.7) and s["min"] == 0.5 and s["max"] == 0.9 and s["n"] == 3
  assert s["std"] == pytest.approx((0.08 / 3) ** 0.5)
  assert format_mean_spread(s) == "70.0 ± 16.3"
  assert format_mean_spread(seed_summary([_result(0.5)])) == "50.0 ± n/a"  # one seed: no spread, not 0.0
  with pytest.raises(ValueError, match="differ"):
    seed_summary([_result(0.5, episodes=10), _result(0.5, episodes=20)])
  with pytest.raises(ValueError):
    seed_summary([])
  # A file from before the EMA counts as the trained params; mixing those with EMA params is refused.
  assert seed_summary([_result(0.5), {**_result(0.7), "weights": "params"}])["n"] == 2
  with pytest.raises(ValueError, match="differ in the params evaluated"):
    seed_summary([_result(0.5), {**_result(0.7), "weights": "ema"}])
  # Seeds run on two cards: the summary names both, not the first run's alone.
  mixed = seed_summary([{**_result(0.5), "device": "gpu:NVIDIA H200"}, {**_result(0.7), "device": "gpu:NVIDIA H100"},
                        {**_result(0.6), "device": "gpu:NVIDIA H100"}])
  assert mixed["device"] == "gpu:NVIDIA H100, gpu:NVIDIA H200"
  assert seed_summary([_result(0.5), _result(0.6)])["device"] == "cpu:cpu"


def test_plan_names_ood_groups_and_rejects_unknown():
  rows = abl.plan(["order", "steps"], ["lang"])
  groups = [r[0] for r in rows]
  assert groups.count("order") == 4 and groups.count("steps") == 7 and groups.count("order@lang") == 4
  assert all("--perturbation=lang" in r[2] for r in rows if r[0] == "order@lang")
  with pytest.raises(SystemExit, match="unknown group"):
    abl.plan(["nope"], [])


def test_run_all_resumes_and_retries_broken_files(tmp_path, monkeypatch):
  out = str(tmp_path / "out")
  done = abl.result_path(out, "candidates", "tempered", 0)
  os.makedirs(os.path.dirname(done))
  json.dump(_result(0.4), open(done, "w"))
  broken = abl.result_path(out, "candidates", "noisy_ranking", 0)
  os.makedirs(os.path.dirname(broken))
  open(broken, "w").write("{not json")
  other = abl.result_path(out, "order@lang", "random", 0)  # another group's (and perturbation's) earlier run
  os.makedirs(os.path.dirname(other))
  json.dump(_result(0.3), open(other, "w"))
  calls = []

  def fake_call(cmd):  # stands in for running `python -m ddvla_jax.eval`: writes the --out file
    calls.append(cmd)
    path = next(a.split("=", 1)[1] for a in cmd if a.startswith("--out="))
    json.dump(_result(0.6), open(path, "w"))
    return 0

  monkeypatch.setattr(abl, "call", fake_call)
  assert abl.main(["--workdir=wd", f"--out={out}", "--groups=candidates", "--seeds=0,1"]) == 0
  ran = sorted(next(a for a in c if a.startswith("--out=")) for c in calls)
  assert len(calls) == 3 and not any(done in r for r in ran)  # the valid file is kept, the broken one rerun
  assert any("--candidates=noisy_ranking" in c for c in calls)
  table = open(os.path.join(out, "ablations.md")).read()
  assert "| tempered | 50.0 ± 10.0 | 40.0-60.0 | 2 | 10 |  | goal |" in table
  assert "| noisy_ranking | 60.0 ± 0.0 |" in table
  # The table is the folder's: a run of one group keeps the other groups' rows in it.
  assert "## order@lang" in table and "| random | 30.0 ± n/a | 30.0-30.0 | 1 | 10 |" in table
  assert "## remask" in table


def test_table_reports_remasked_tokens_per_chunk(tmp_path):
  out = str(tmp_path)
  for seed, n in ((0, 1.0), (1, 2.0)):
    path = abl.result_path(out, "remask", "eta0.5_kept", seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    json.dump({**_result(0.5), "decode_stats": {"remasked_per_chunk": n}}, open(path, "w"))
  abl.main(["--table", f"--out={out}", "--groups=remask"])
  assert "| eta0.5_kept | 50.0 ± 0.0 | 50.0-50.0 | 2 | 10 | 1.50 |" in open(os.path.join(out, "ablations.md")).read()
  assert all("--decode_stats" in fl for _, _, fl, _ in abl.plan(["remask"], []))


def test_table_marks_settings_not_run(tmp_path):
  out = str(tmp_path)
  abl.main(["--table", f"--out={out}", "--groups=temperature"])
  table = open(os.path.join(out, "ablations.md")).read()
  assert "| argmax | not run | | 0 | | | | | 96.2 |" in table


heads = load_module("experiments/action_heads.py")


def test_action_heads_resume_and_table(tmp_path, monkeypatch):
  out = str(tmp_path / "h")
  done = heads.result_path(out, "flow", 0, "spatial")
  os.makedirs(os.path.dirname(done))
  json.dump(_result(0.8, suite="spatial"), open(done, "w"))
  calls = []

  def fake_call(cmd):  # train: nothing to write; eval: the --out results file
    calls.append(cmd)
    if "ddvla_jax.eval" in cmd:
      path = next(a.split("=", 1)[1] for a in cmd if a.startswith("--out="))
      suite = next(a.split("=", 1)[1] for a in cmd if a.startswith("--suite="))
      os.makedirs(os.path.dirname(path), exist_ok=True)
      json.dump(_result(0.4 if suite == "spatial" else 0.6, suite=suite), open(path, "w"))
    return 0

  monkeypatch.setattr(heads, "call", fake_call)
  assert heads.main([f"--out={out}", "--heads=flow,ar", "--seeds=0", "--suite=spatial,goal", "--preset=tiny",
                     "--", "--config.train.steps=5"]) == 0
  evals = [c for c in calls if "ddvla_jax.eval" in c]
  trains = [c for c in calls if "ddvla_jax.train" in c]
  assert len(trains) == 2 and len(evals) == 3  # flow/spatial was done: not evaluated again
  assert any("--config=configs/mjx.py:tiny,ar" in c for c in trains)
  assert all("--config.train.steps=5" in c and "--config.seed=0" in c for c in trains)
  table = open(os.path.join(out, "heads.md")).read()
  assert "| flow | 80.0 ± n/a (n=1, 10 ep) | 60.0 ± n/a (n=1, 10 ep) | 70.0 ± n/a (n=1) |" in table
  assert "| ar | 40.0 ± n/a (n=1, 10 ep) | 60.0 ± n/a (n=1, 10 ep) | 50.0 ± n/a (n=1) | 50.0-50.0 | 81.2 |" in table
  with pytest.raises(SystemExit):
    heads.main([f"--out={out}", "--heads=nope"])


def test_table_refuses_rows_of_different_checkpoints(tmp_path):
  # Decoding ablations compare decoders on one checkpoint: a row evaluated on another one (say, a
  # retrained workdir that did not reproduce) must not enter the table silently.
  out = str(tmp_path)
  for setting, digest in (("eta0.5_kept", "sha256:aaaa"), ("eta0.25_kept", "sha256:aaaa"), ("off", None)):
    path = abl.result_path(out, "remask", setting, 0)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    r = _result(0.5) if digest is None else {**_result(0.5), "params_digest": digest}  # None: a file from before
    json.dump(r, open(path, "w"))
  abl.main(["--table", f"--out={out}", "--groups=remask"])  # one digest (and an older file without one): fine
  path = abl.result_path(out, "remask", "eta0.75_kept", 1)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  json.dump({**_result(0.5), "params_digest": "sha256:bbbb"}, open(path, "w"))
  with pytest.raises(SystemExit, match="error: .*different checkpoints.*sha256:bbbb.*eta0.75_kept"):
    abl.main(["--table", f"--out={out}", "--groups=remask"])


def test_steps_figure_from_the_steps_files_only(tmp_path):
  out = str(tmp_path / "out")
  assert abl.steps_figure(out) is None  # no steps files: no figure
  for t, rate in ((1, 0.3), (4, 0.5), (12, 0.6)):
    for seed in (0, 1):
      path = abl.result_path(out, "steps", f"T{t}", seed)
      os.makedirs(os.path.dirname(path), exist_ok=True)
      json.dump(_result(rate), open(path, "w"))
  abl.write_table(out, list(abl.GROUPS), [])
  with open(os.path.join(out, "steps.png"), "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  assert "| T4 | 50.0 ± 0.0 |" in open(os.path.join(out, "ablations.md")).read()
