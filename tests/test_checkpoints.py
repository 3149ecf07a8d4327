"""checkpoints.params_digest: the identity of a params tree, so results can name the weights they came from."""
import jax.numpy as jnp
import numpy as np

from ddvla_jax import checkpoints


def _tree():
  return {"llm": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "head": {"b": np.ones(3, np.float32)}}


def test_params_digest_is_the_content_of_the_tree():
  a = checkpoints.params_digest(_tree())
  assert a.startswith("sha256:") and a == checkpoints.params_digest(_tree())
  reordered = {"head": _tree()["head"], "llm": _tree()["llm"]}
  assert checkpoints.params_digest(reordered) == a  # the paths, not the insertion order
  assert checkpoints.params_digest(jax_tree := {k: {kk: jnp.asarray(vv) for kk, vv in v.items()}
                                                for k, v in _tree().items()}) == a, jax_tree  # host or device
  one_ulp = _tree()
  one_ulp["llm"]["w"][1, 2] = np.nextafter(np.float32(5), np.float32(6))
  assert checkpoints.params_digest(one_ulp) != a
  as_bf16 = {k: {kk: vv.astype(jnp.bfloat16) for kk, vv in v.items()} for k, v in _tree().items()}
  assert checkpoints.params_digest(as_bf16) != a  # same values, other dtype
  renamed = {"llm": {"v": _tree()["llm"]["w"]}, "head": _tree()["head"]}
  assert checkpoints.params_digest(renamed) != a  # same bytes under another name
  reshaped = _tree()
  reshaped["llm"]["w"] = reshaped["llm"]["w"].reshape(3, 2)
  assert checkpoints.params_digest(reshaped) != a


def test_close_waits_for_the_start_up_clean_up_of_temporary_paths(tmp_path):
  """A writable manager starts a thread that removes temporary paths of cut saves; orbax's own
  close() does not wait for it, so a run that is refused at once (train --step=99) exited while it
  ran and printed a "cannot schedule new futures after shutdown" traceback under its error line."""
  (tmp_path / "checkpoints" / "5.orbax-checkpoint-tmp-0").mkdir(parents=True)  # a cut save's leftover
  ck = checkpoints.Checkpointer(str(tmp_path))
  ck.close()
  assert getattr(ck.manager, "_cleanup_tmp_directory_future", None) is None
  assert not (tmp_path / "checkpoints" / "5.orbax-checkpoint-tmp-0").exists()


def test_a_model_config_difference_names_the_workdirs_values(tmp_path):
  """A preset whose default changed (mini's prev_action, 2026-12-24) refuses an earlier workdir: the phrase
  names the field and both values, so the user knows which --config.model.X=V resumes it."""
  from ddvla_jax import checkpoints
  old = {"hidden": 128, "prev_action": False, "vision": {"patch": 16}}
  checkpoints.write_meta_dir(str(tmp_path), {"model_config.json": old})
  assert checkpoints.identity_diff(str(tmp_path), {"model_config.json": old}) == []
  (d,) = checkpoints.identity_diff(str(tmp_path), {"model_config.json": dict(old, prev_action=True,
                                                                             vision={"patch": 8})})
  assert d == "incompatible model config (fields differ: ['prev_action', 'vision']; prev_action=false there, true here)", d
