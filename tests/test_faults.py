"""Fault injection (issue 15): the NaN guard, resume against other data, atomic metadata,
metrics that survive a kill, corrupt checkpoints, one-line errors, bad prompts, random kills.

Every test here failed on the code before issue 15 (docs/reliability.md maps each to its
guarantee). Faults are injected by tests/_faulty_train.py (SIGKILL at a chosen step or inside
the tokenizer write, NaN params from one update) or by editing files of a finished workdir.
"""
import os
import re
import random
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from _fixtures import REPO, checkpoint_params, run_module, train_metrics, write_tiny_dataset

TRAIN = "ddvla_jax.train"
FAULTY = os.path.join(REPO, "tests", "_faulty_train.py")
# The reference run: 16 steps, a checkpoint every 4 (keep=3 leaves 8, 12, 16), metrics every 2.
RUN = ("--config.train.steps=16", "--config.train.save_every=4", "--config.train.log_every=2")


@pytest.fixture
def cache_env(jax_cache_env):
  return jax_cache_env  # one compilation cache for the test run (tests/conftest.py)


@pytest.fixture
def dataset(tiny_dataset):
  return tiny_dataset


def _args(workdir, dataset, *extra):
  return [f"--config={REPO}/configs/libero.py:tiny", f"--workdir={workdir}", "--config.data.source=rlds",
          f"--config.data.rlds_dir={dataset}", *extra]


def _env(cache_env):
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **cache_env)
  env.pop("XLA_FLAGS", None)  # one CPU device, like a user's run
  return env


def _faulty(fault, at, args, cache_env):
  return subprocess.run([sys.executable, FAULTY, fault, str(at), *args], cwd=REPO, env=_env(cache_env),
                        capture_output=True, text=True, timeout=900)


@pytest.fixture
def base(tiny_run):
  """The test run's shared reference run (tests/conftest.py), written under umask 002 (so its
  meta/ modes can be checked). Read only: `_copy` it first."""
  assert tuple(tiny_run["flags"]) == RUN
  return tiny_run


def _copy(base, tmp_path, name="wd"):
  dst = tmp_path / name
  shutil.copytree(base["wd"], dst)
  return dst


def _steps(wd):
  return sorted(int(n) for n in os.listdir(wd / "checkpoints") if n.isdigit())


def _assert_same_params(a, b):
  import jax
  for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


def _all_finite(params):
  import jax
  return all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params))


def _one_line_error(p, *needles, code=2, orbax_async_noise_ok=False):
  """Exit `code`, no traceback, exactly one `error:` line, naming every needle.

  orbax_async_noise_ok: when a corrupt checkpoint fails to restore, orbax has already
  closed the event loop of that restore while its other shard reads are in flight;
  tensorstore's callback threads then print "Event loop is closed" tracebacks
  (asyncio call_soon_threadsafe) around the error line, from threads this process does
  not own. Tolerated only when every traceback is that one, so the one-line message is
  still checked.
  """
  assert p.returncode == code, f"exit {p.returncode}:\n{p.stderr[-3000:]}"
  tracebacks = p.stderr.count("Traceback (most recent call last)")
  noise = p.stderr.count("in call_soon_threadsafe")
  if not (orbax_async_noise_ok and tracebacks == noise):
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
  errors = [l for l in p.stderr.splitlines() if l.startswith("error:")]
  assert len(errors) == 1, p.stderr[-3000:]
  for n in needles:
    assert n in errors[0], (n, errors[0])
  return errors[0]


def _snapshot(directory):
  """{relative path: (inode, mtime_ns, mode, bytes)} of every entry under `directory`."""
  out = {}
  for root, dirs, files in os.walk(directory):
    for n in dirs + files:
      p = os.path.join(root, n)
      st = os.stat(p)
      body = open(p, "rb").read() if os.path.isfile(p) else None
      out[os.path.relpath(p, directory)] = (st.st_ino, st.st_mtime_ns, st.st_mode & 0o777, body)
  return out


def _spawn(module_args, cache_env):
  """Popen of several quick CLI failures at once (each mostly pays for imports)."""
  return subprocess.Popen([sys.executable, *module_args], cwd=REPO, env=_env(cache_env), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)


def _finish(proc):
  out, err = proc.communicate(timeout=600)
  return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


# ------------------------------------------------------------ 1. NaN guard

def test_non_finite_optimizer_settings_are_refused_before_anything_runs(tmp_path, dataset, cache_env):
  """1e39 is inf in float32: the old code trained a step of NaN params and saved it with exit 0."""
  procs = {v: _spawn(["-m", TRAIN, *_args(tmp_path / v, dataset, f"--config.optim.{k}={v}",
                                          "--config.train.steps=1", "--config.train.save_every=1")], cache_env)
           for k, v in (("learning_rate", "1e39"), ("b2", "nan"))}
  _one_line_error(_finish(procs["1e39"]), "optim.learning_rate=1e+39", "not finite in float32")
  _one_line_error(_finish(procs["nan"]), "optim.b2=nan")
  assert not (tmp_path / "1e39" / "checkpoints").exists()


def test_a_non_finite_update_is_never_saved_nor_lets_keep_drop_the_last_good_step(tmp_path, dataset, cache_env):
  """The update producing step 6 (a save point) turns the params NaN while its loss and grad
  norm stay finite: the old code saved step 6 and, with keep=1, deleted step 4."""
  wd = tmp_path / "wd"
  p = _faulty("nan_params", 6, _args(wd, dataset, "--config.train.steps=8", "--config.train.save_every=2",
                                     "--config.train.log_every=2", "--config.train.keep=1",
                                     "--config.train.async_checkpoints=False"), cache_env)
  _one_line_error(p, "step 6", "non-finite", "not saved", "step 4", code=3)
  assert _steps(wd) == [4]
  assert _all_finite(checkpoint_params(wd, 4))
  # 4. the stopped run kept its metrics history, appended as logged
  assert [m["step"] for m in train_metrics(wd)] == [2, 4, 6]


# ------------------------------------------------- 2. workdir identity on resume

def test_resume_on_other_data_changes_nothing_and_names_what_differs(base, tmp_path, cache_env):
  wd = _copy(base, tmp_path)
  other = write_tiny_dataset(tmp_path / "other", seed=1)  # same shapes and tasks, other numbers
  before = _snapshot(wd)
  p = run_module(TRAIN, *_args(wd, other, *RUN), env=cache_env, check=False)
  line = _one_line_error(p, "belongs to another run", "dataset", "meta/norm_stats.json", "--workdir")
  assert "nothing was changed" in line
  assert _snapshot(wd) == before  # meta/, checkpoints/ and metrics.jsonl untouched


# ---------------------------------------------------- 3. atomic, once, readable

def test_meta_is_written_once_with_the_umask_mode_and_never_again_on_resume(base, tmp_path, cache_env):
  for rel, (_, _, mode, body) in _snapshot(base["wd"] / "meta").items():
    want = 0o775 if body is None else 0o664  # umask 002 (the old code's mkstemp gave 0600)
    assert mode == want, (rel, oct(mode))
  wd = _copy(base, tmp_path)
  before = _snapshot(wd / "meta")
  metrics = (wd / "metrics.jsonl").read_text()
  run_module(TRAIN, *_args(wd, base_dataset(base), *RUN, "--config.train.log_every=4"), env=cache_env)
  assert _snapshot(wd / "meta") == before  # not rewritten (same inode and mtime), config change included
  assert (wd / "metrics.jsonl").read_text() == metrics


def base_dataset(base):
  return base["data"]


def test_a_kill_inside_the_tokenizer_write_leaves_a_workdir_the_next_start_can_use(tmp_path, dataset, cache_env):
  """The old code wrote meta/text_tokenizer/ in place on every start: a kill there left a
  truncated file that neither train nor eval could open."""
  wd = tmp_path / "wd"
  args = _args(wd, dataset, "--config.train.steps=1", "--config.train.save_every=1", "--config.train.log_every=1")
  p = _faulty("kill_in_tokenizer_save", 0, args, cache_env)
  assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
  assert not (wd / "meta").exists()  # the half-written meta lives in a hidden temp dir
  run_module(TRAIN, *args, env=cache_env)
  assert sorted(os.listdir(wd / "meta")) == ["action_tokenizer.json", "config.json", "dataset.json", "format.json",
                                             "model_config.json", "norm_stats.json", "policy.json",
                                             "text_tokenizer", "token_frequency.json"]
  assert not [n for n in os.listdir(wd) if n.startswith(".meta.tmp-")]
  assert _steps(wd) == [1]


def test_a_corrupt_meta_file_is_named_by_train_and_eval(base, tmp_path, cache_env):
  wd = _copy(base, tmp_path)
  tok = wd / "meta" / "text_tokenizer" / "text_tokenizer.json"
  good = tok.read_text()
  tok.write_text(good[:40])
  procs = [_spawn(["-m", TRAIN, *_args(wd, base_dataset(base), *RUN)], cache_env),
           _spawn(["-m", "ddvla_jax.eval", f"--workdir={wd}", "--suite=spatial"], cache_env)]
  for p in map(_finish, procs):
    _one_line_error(p, "text_tokenizer.json", "corrupt")
  tok.write_text(good)
  (wd / "meta" / "policy.json").write_bytes(b"\xff\xfe not json")  # the serving contract eval reads
  p = run_module("ddvla_jax.eval", f"--workdir={wd}", "--suite=spatial", env=cache_env, check=False)
  _one_line_error(p, "meta/policy.json", "corrupt")


# ---------------------------------- 4. metrics appended as logged, no duplicates

def test_metrics_survive_a_kill_and_a_resume_logs_each_step_once(base, tmp_path, dataset, cache_env):
  """Killed while computing step 8: step 6 was logged after the last checkpoint (4); the resumed
  run logs 6 again, which the old append-only file kept twice."""
  wd = tmp_path / "wd"
  args = _args(wd, dataset, "--config.train.steps=8", "--config.train.save_every=4", "--config.train.log_every=2",
               "--config.train.async_checkpoints=False")
  p = _faulty("kill", 7, args, cache_env)
  assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
  assert _steps(wd) == [4]
  assert [m["step"] for m in train_metrics(wd)] == [2, 4, 6]  # kept through the kill
  p = run_module(TRAIN, *args, env=cache_env)
  # The resumed start says where its start-up time went (restore included) before it trains on.
  assert re.search(r"start-up \d+ s: data [\d.]+ s, stats, tokenizers, meta [\d.]+ s, train state \+ restore "
                   r"[\d.]+ s, first step \(compile\) [\d.]+ s", p.stderr), p.stderr[-2000:]
  m = train_metrics(wd)
  assert [x["step"] for x in m] == [2, 4, 6, 8]
  ref = {x["step"]: x for x in train_metrics(base["wd"])}
  assert [x["loss"] for x in m] == [ref[s]["loss"] for s in (2, 4, 6, 8)]
  _assert_same_params(checkpoint_params(base["wd"], 8), checkpoint_params(wd, 8))


# ---------------------------------------------- 5. a corrupt latest checkpoint

def _corrupt(wd, step):
  """Truncates the largest array file of the step's params (what a full disk or a bad copy leaves)."""
  root = wd / "checkpoints" / str(step) / "params"
  files = [os.path.join(r, n) for r, _, ns in os.walk(root) for n in ns if os.sep + "d" + os.sep in
           os.path.join(r, n)]
  biggest = max(files, key=os.path.getsize)
  with open(biggest, "r+b") as f:
    f.truncate(10)


def test_a_corrupt_latest_checkpoint_is_named_with_the_other_steps(base, tmp_path, cache_env):
  wd = _copy(base, tmp_path)
  _corrupt(wd, 16)
  procs = [_spawn(["-m", TRAIN, *_args(wd, base_dataset(base), *RUN)], cache_env),
           _spawn(["-m", "ddvla_jax.eval", f"--workdir={wd}", "--suite=spatial"], cache_env)]
  train_p, eval_p = map(_finish, procs)
  line = _one_line_error(train_p, "checkpoint step 16 does not restore", f"{wd}/checkpoints/16/params",
                         "other complete steps", "[8, 12]", "--step=N", "--fallback", orbax_async_noise_ok=True)
  assert len(line) < 800  # not the storage spec dump
  _one_line_error(eval_p, "checkpoint step 16 does not restore", "[8, 12]", "--step=N", orbax_async_noise_ok=True)
  # --step for eval is Policy.from_checkpoint(step=...): an earlier step still loads
  from ddvla_jax.policy import Policy
  assert Policy.from_checkpoint(str(wd), step=12).step == 12


def test_abandoned_sibling_reads_of_a_failed_restore_print_nothing(monkeypatch):
  """A failed restore leaves the other arrays' read coroutines to be collected unawaited; each
  printed "Exception ignored in: <coroutine ...>" with the storage spec (seen once in the test
  above, depending on which read failed first). Only that message is silenced."""
  from types import SimpleNamespace
  from ddvla_jax import checkpoints
  seen = []
  monkeypatch.setattr(sys, "unraisablehook", seen.append)
  checkpoints._quiet_abandoned_reads()
  ours = SimpleNamespace(exc_value=Exception(checkpoints._ABANDONED_READ + ": (slice(0, 16, 1),)"))
  other = SimpleNamespace(exc_value=RuntimeError("something else"))
  sys.unraisablehook(ours)
  sys.unraisablehook(other)
  assert seen == [other]
  # As asyncio Tasks, the same reads are logged by asyncio ("Task exception was never retrieved").
  import logging
  records = []
  handler = logging.Handler()
  handler.emit = records.append
  log = logging.getLogger("asyncio")
  log.addHandler(handler)
  try:
    for exc in (ours.exc_value, other.exc_value):
      log.error("Task exception was never retrieved", exc_info=(type(exc), exc, None))
  finally:
    log.removeHandler(handler)
  assert [r.exc_info[1] for r in records] == [other.exc_value]


def test_a_non_finite_checkpoint_from_older_code_is_refused_on_resume(base, tmp_path, cache_env):
  """Older code could commit an all-NaN step; resuming from it would train on NaN."""
  import jax
  import orbax.checkpoint as ocp
  from ddvla_jax import checkpoints
  wd = _copy(base, tmp_path)
  ckpt = checkpoints.Checkpointer(str(wd), async_save=False)
  item = ckpt.manager.restore(16, args=ocp.args.Composite(params=ocp.args.StandardRestore(),
                                                          opt_state=ocp.args.StandardRestore(),
                                                          extra=ocp.args.JsonRestore()))
  ckpt.manager.delete(16)
  nan = jax.tree_util.tree_map(lambda x: np.full(np.shape(x), np.nan, np.asarray(x).dtype), item["params"])
  ckpt.save(16, nan, item["opt_state"], item["extra"], force=True)
  ckpt.close()
  p = run_module(TRAIN, *_args(wd, base_dataset(base), *RUN), env=cache_env, check=False)
  _one_line_error(p, "checkpoint step 16 holds non-finite params", "[8, 12]", "--step=N", "--fallback")


@pytest.mark.parametrize("how", [pytest.param("step", marks=pytest.mark.slow), "fallback"])
def test_step_and_fallback_resume_from_an_earlier_step_and_match_the_reference(base, tmp_path, cache_env, how):
  wd = _copy(base, tmp_path)
  _corrupt(wd, 16)
  flag = "--step=12" if how == "step" else "--fallback"
  p = run_module(TRAIN, *_args(wd, base_dataset(base), *RUN), flag, env=cache_env)
  assert "moved to" in p.stderr and "[16]" in p.stderr
  if how == "fallback":
    assert "checkpoint step 16 does not restore" in p.stderr
  (moved,) = os.listdir(wd / "checkpoints_discarded")
  assert os.listdir(wd / "checkpoints_discarded" / moved) == ["16"]  # kept, not deleted
  assert _steps(wd) == [8, 12, 16]
  _assert_same_params(checkpoint_params(base["wd"], 16), checkpoint_params(wd, 16))
  assert [m["step"] for m in train_metrics(wd)] == [m["step"] for m in train_metrics(base["wd"])]


# -------------------------------------------------------- 6. one-line errors

def test_user_errors_are_one_line_without_a_traceback(base, tmp_path, dataset, cache_env):
  afile = tmp_path / "afile"
  afile.write_text("x")
  cases = {
      "bogus": (["-m", TRAIN, *_args(tmp_path / "b", dataset, "--config.train.bogus=1")],
                ("--config.train.bogus=1", "no key 'train.bogus'")),
      "file": (["-m", TRAIN, *_args(afile, dataset)], (str(afile), "is a file")),
      "no_workdir": (["-m", TRAIN, f"--config={REPO}/configs/libero.py:tiny"], ("--workdir=DIR is required",)),
      "train_step": (["-m", TRAIN, *_args(base["wd"], base_dataset(base), *RUN), "--step=99"],
                     ("--step=99 is not among the complete checkpoints [8, 12, 16]",)),
      "eval_tasks": (["-m", "ddvla_jax.eval", f"--workdir={base['wd']}", "--tasks=abc"], ("--tasks=abc",)),
      "libero_tasks": (["-m", "ddvla_jax.eval_libero", "--random-policy", "--suite=libero_spatial", "--tasks=0,x"],
                       ("--tasks=0,x",)),
  }
  procs = {k: _spawn(a, cache_env) for k, (a, _) in cases.items()}
  for k, proc in procs.items():
    _one_line_error(_finish(proc), *cases[k][1])


def test_a_refused_resume_closes_its_checkpointer(base, tmp_path, monkeypatch):
  """`--step=99` is refused after the checkpoint manager has started its background clean-up of
  temporary paths; that manager must be closed on the way out, or the clean-up thread races the
  interpreter's shutdown and prints a "cannot schedule new futures after shutdown" traceback
  under the one-line error (seen in a loaded CI run of test_user_errors_are_one_line...)."""
  from _fixtures import load_module
  from ddvla_jax import checkpoints, train
  closed = []
  real = checkpoints.Checkpointer.close
  monkeypatch.setattr(checkpoints.Checkpointer, "close", lambda self: (closed.append(self.directory), real(self)))
  cfg = load_module("configs/libero.py").get_config("tiny")
  cfg.data.rlds_dir = base_dataset(base)
  cfg.train.steps, cfg.train.save_every, cfg.train.log_every = 16, 4, 2  # RUN
  wd = _copy(base, tmp_path)
  with pytest.raises(train.TrainingError, match=r"--step=99 is not among the complete checkpoints \[8, 12, 16\]"):
    train.train(cfg, str(wd), step=99)
  assert closed == [str(wd / checkpoints.CKPT_DIR)], closed


def test_a_resume_whose_ema_restore_fails_closes_its_checkpointer(base, tmp_path, monkeypatch):
  """The EMA params are restored after the trained ones; an error there (a cut or unreadable
  ema_params item) must close the checkpoint manager as the other start-up errors do."""
  from _fixtures import load_module
  from ddvla_jax import checkpoints, train
  closed = []
  real_close, real_restore = checkpoints.Checkpointer.close, checkpoints.Checkpointer.restore

  def restore(self, step, *args, item="params", **kwargs):
    if item == "ema_params":
      raise checkpoints.CheckpointError(f"ema_params of step {step} unreadable (test)")
    return real_restore(self, step, *args, item=item, **kwargs)

  monkeypatch.setattr(checkpoints.Checkpointer, "close", lambda self: (closed.append(self.directory), real_close(self)))
  monkeypatch.setattr(checkpoints.Checkpointer, "restore", restore)
  monkeypatch.setattr(checkpoints.Checkpointer, "has_ema", lambda self, step: True)
  cfg = load_module("configs/libero.py").get_config("tiny")
  cfg.data.rlds_dir = base_dataset(base)
  cfg.train.steps, cfg.train.save_every, cfg.train.log_every = 16, 4, 2  # RUN
  cfg.optim.ema_decay = 0.99
  wd = _copy(base, tmp_path)
  with pytest.raises(checkpoints.CheckpointError, match="ema_params of step 16 unreadable"):
    train.train(cfg, str(wd))
  assert closed == [str(wd / checkpoints.CKPT_DIR)], closed


def test_a_policy_whose_restore_fails_closes_its_checkpointer(base, monkeypatch):
  """`Policy.from_checkpoint` with a step the workdir lacks fails in the restore; the checkpoint
  manager opened before it is closed on the way out all the same (the refused resume above)."""
  from ddvla_jax import checkpoints
  from ddvla_jax.policy import Policy
  closed = []
  real = checkpoints.Checkpointer.close
  monkeypatch.setattr(checkpoints.Checkpointer, "close", lambda self: (closed.append(self.directory), real(self)))
  with pytest.raises(Exception, match="99"):
    Policy.from_checkpoint(str(base["wd"]), step=99, weights="params")
  assert closed == [str(base["wd"] / checkpoints.CKPT_DIR)], closed


def test_eval_libero_step_must_be_a_complete_checkpoint(base):
  """Checked in the main process: a missing step used to surface inside each spawned worker."""
  from ddvla_jax import checkpoints
  from ddvla_jax import eval_libero
  with pytest.raises(checkpoints.CheckpointError, match=r"--step=99 is not among the complete checkpoints \[8, 12, 16\]"):
    eval_libero.main(["--suite", "libero_spatial", "--workdir", str(base["wd"]), "--step", "99"])


def test_a_read_only_workdir_is_one_line(tmp_path, dataset, cache_env):
  ro = tmp_path / "ro"
  ro.mkdir()
  if os.geteuid() == 0:  # root writes through chmod; an immutable dir stops root too (ext4/xfs)
    if subprocess.run(["chattr", "+i", str(ro)], capture_output=True).returncode != 0:
      pytest.skip("running as root on a filesystem without chattr +i: cannot make a read-only dir")
  else:
    ro.chmod(0o555)
  try:
    p = run_module(TRAIN, *_args(ro, dataset), env=cache_env, check=False)
  finally:
    if os.geteuid() == 0:
      subprocess.run(["chattr", "-i", str(ro)])
    ro.chmod(0o755)
  _one_line_error(p, f"--workdir={ro} is not writable")


# ---------------------------------------------------- 7. Policy.infer prompts

@pytest.fixture(scope="module")
def policy():
  """A tiny Policy whose network is a stub: these checks run before the model, and compiling it
  (~20 s on 2 cores) would test nothing more here (test_policy.py runs the real one)."""
  import jax
  from ddvla_jax import text
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.policy import Policy
  from ddvla_jax.tokenizer import ActionTokenizer
  cfg = vla_lib.preset("tiny", horizon=2)
  params = jax.eval_shape(lambda r: vla_lib.init_params(cfg, r), jax.random.key(0))
  low = np.array([-0.5, -0.5, -0.5, -0.2, -0.2, -0.2, -1.0])
  stats = {"proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8, "mask": [True] * 8}}
  tok = text.BuiltinTextTokenizer.build_for_prompts(["pick up the red block", "open the drawer"])
  p = Policy(params=params, config=cfg, action_tokenizer=ActionTokenizer.from_stats(low, -low),
             text_tokenizer=tok, norm_stats=stats)
  p._infer = _stub_infer
  return p


def _stub_infer(params, images, proprio, prompt_ids, prompt_valid, rng):
  b = images.shape[0]
  assert prompt_ids.shape[0] == prompt_valid.shape[0] == b
  # Policy._infer's (actions, decoded, decoder output, trace)
  return np.zeros((b, 2, 7), np.float32), np.ones((b,), bool), np.zeros((b, 14), np.int32), None


def _obs(instructions, size=32):
  rng = np.random.default_rng(0)
  b = len(instructions)
  return {"images": rng.integers(0, 255, (b, 1, size, size, 3), dtype=np.uint8),
          "proprio": rng.normal(size=(b, 8)).astype(np.float32), "instruction": list(instructions)}


def test_zero_size_images_are_a_value_error_naming_the_field(policy):
  obs = _obs(["open the drawer"])
  with pytest.raises(ValueError, match=r"obs\['images'\] has a zero-size dimension"):
    policy.infer(dict(obs, images=np.zeros((1, 1, 0, 0, 3), np.uint8)))


def test_empty_all_unknown_and_truncated_prompts_are_reported(policy):
  import dataclasses
  p = dataclasses.replace(policy)  # fresh warn-once state
  p._infer = _stub_infer
  long = " ".join(["pick up the red block"] * 12)
  obs = _obs(["open the drawer", "  ", "zorble quux", long])
  with pytest.warns(UserWarning) as rec:
    actions, info = p.infer(obs, return_info=True)
  assert actions.shape == (4, 2, 7)
  assert info["empty"] == [False, True, False, False]
  assert info["all_oov"] == [False, False, True, False]
  assert info["truncated"] == [False, False, False, True]
  assert info["prompt_tokens"][3] > info["max_prompt_len"]
  said = " ".join(str(w.message) for w in rec)
  assert "[1] is empty" in said and "outside the text tokenizer's vocabulary" in said
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # once per kind: the second call is quiet
    p.infer(obs)
  strict = dataclasses.replace(policy, on_bad_prompt="error")
  strict._infer = _stub_infer
  with pytest.raises(ValueError, match=r"obs\['instruction'\]\[0\] is empty"):
    strict.infer(_obs([""]))
  with pytest.raises(ValueError, match="outside the text tokenizer's vocabulary"):
    strict.infer(_obs(["zorble quux"]))


# ----------------------------------------------------------- random kills

@pytest.mark.parametrize("kills", [pytest.param(2, id="2kills"), pytest.param(8, marks=pytest.mark.slow, id="8kills")])
def test_random_kills_resume_to_the_reference_params_and_metrics(base, tmp_path, dataset, cache_env, kills):
  """SIGKILL at `kills` random wall-clock points (startup, meta write, steps, async saves) of
  the reference run, then one run to the end: bitwise the reference params, and every
  logged step once with the reference loss."""
  seed = int(os.environ.get("FAULTS_SEED", time.time_ns() % 100000))
  rng = random.Random(seed)
  wd = tmp_path / "wd"
  args = _args(wd, dataset, *RUN)
  points, outcomes = [], []
  window = base["wall"]  # a whole run; shrunk to a launch that finished first (the base may have compiled cold)
  # A launch that ends before its kill point is relaunched (at most 3x the kills in all).
  while outcomes.count("killed") < kills and len(outcomes) < 3 * kills:
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", TRAIN, *args], cwd=REPO, env=_env(cache_env),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    points.append(round(rng.uniform(0.2, window), 2))
    try:
      proc.wait(timeout=points[-1])
      outcomes.append(f"exit {proc.returncode}")
      window = max(1.0, min(window, time.perf_counter() - t0))
    except subprocess.TimeoutExpired:
      proc.send_signal(signal.SIGKILL)
      proc.wait()
      outcomes.append("killed")
  why = f"FAULTS_SEED={seed}, kills at {points} s: {outcomes}"
  assert "killed" in outcomes, why  # else it tested nothing
  assert all(o in ("killed", "exit 0") for o in outcomes), why
  run_module(TRAIN, *args, env=cache_env)
  _assert_same_params(checkpoint_params(base["wd"], 16), checkpoint_params(wd, 16))
  ref, got = train_metrics(base["wd"]), train_metrics(wd)
  assert [m["step"] for m in got] == [m["step"] for m in ref], why
  assert [m["loss"] for m in got] == [m["loss"] for m in ref], why
