"""meta/policy.json: the typed serving contract that Policy, eval and the server are built from."""
import json
import os

import numpy as np
import pytest

from ddvla_jax import checkpoints, decoding
from ddvla_jax.policy import Policy
from ddvla_jax.policy_spec import PolicySpec
from ddvla_jax.serving import demo


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  wd = str(tmp_path_factory.mktemp("wd"))
  demo.write_random_workdir(wd, decode_steps=3)
  return wd


def _meta(wd, name):
  return os.path.join(wd, "meta", name)


def test_spec_round_trips_through_json_and_names_a_bad_part(workdir):
  spec = PolicySpec.load(workdir)
  assert PolicySpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
  bad = spec.to_dict()
  bad["decoder"]["settings"]["steps"] = 0
  with pytest.raises(ValueError, match="'decoder' is not valid.*steps"):
    PolicySpec.from_dict(bad)
  with pytest.raises(ValueError, match="lacks 'normalizer'"):
    PolicySpec.from_dict({k: v for k, v in spec.to_dict().items() if k != "normalizer"})
  with pytest.raises(ValueError, match="format 7"):
    PolicySpec.from_dict(dict(spec.to_dict(), format=7))


def test_policy_is_built_from_the_spec_alone(workdir, tmp_path):
  """The training config is not read: a workdir whose config.json is garbage still serves, and
  the loaded policy's spec is the file's."""
  import shutil
  wd = str(tmp_path / "wd")
  shutil.copytree(workdir, wd)
  with open(_meta(wd, "config.json"), "w") as f:
    f.write("{not json")
  policy = Policy.from_checkpoint(wd)
  assert policy.spec == PolicySpec.load(workdir)
  assert policy.decode_config.steps == 3 and policy.step == 1
  # A policy rebuilt from its own spec acts the same.
  obs = {"images": np.zeros((1, 1, 32, 32, 3), np.uint8), "proprio": np.zeros((1, policy.config.proprio_dim),
                                                                                  np.float32),
         "instruction": [demo.INSTRUCTIONS[0]]}
  twin = Policy.from_spec(policy.spec, policy.params, policy.text_tokenizer, step=policy.step)
  np.testing.assert_array_equal(twin.infer(obs), policy.infer(obs))


def test_corrupt_spec_is_named(workdir, tmp_path):
  import shutil
  wd = str(tmp_path / "wd")
  shutil.copytree(workdir, wd)
  d = json.load(open(_meta(wd, "policy.json")))
  d["image"]["crop_scale"] = 3.0
  json.dump(d, open(_meta(wd, "policy.json"), "w"))
  with pytest.raises(checkpoints.CheckpointError, match=r"meta/policy.json is not a valid policy spec: 'image'.*crop_scale"):
    Policy.from_checkpoint(wd)


def test_a_workdir_without_a_spec_is_converted_from_its_old_meta(workdir, tmp_path, capsys):
  """Workdirs trained before policy.json existed load through the documented conversion."""
  import shutil
  wd = str(tmp_path / "old")
  shutil.copytree(workdir, wd)
  os.remove(_meta(wd, "policy.json"))
  dec = decoding.DecodeConfig(steps=5, tau0=0.5).to_dict()
  with open(_meta(wd, "config.json"), "w") as f:
    json.dump({"model": {"prompt_template": "Do: {instruction}"}, "decode": dec,
               "data": {"augment": True, "crop_scale": 0.9, "render_size": 96},
               "objective": {"objective": "ar"}}, f)
  policy = Policy.from_checkpoint(wd)
  assert "has no meta/policy.json" in capsys.readouterr().err
  new = PolicySpec.load(workdir)
  spec = policy.spec
  assert spec.model == new.model and spec.action_tokenizer.to_dict() == new.action_tokenizer.to_dict()
  assert spec.normalizer == new.normalizer
  assert (spec.decoder.kind, spec.decoder.settings.steps, spec.decoder.settings.tau0) == ("ar", 5, 0.5)
  assert (spec.image.crop_scale, spec.image.source_size, spec.prompt_template) == (0.9, 96, "Do: {instruction}")
  os.remove(_meta(wd, "config.json"))
  with pytest.raises(checkpoints.CheckpointError, match="config.json is missing"):
    Policy.from_checkpoint(wd)


def test_spec_checks_its_parts_agree(workdir):
  import dataclasses
  spec = PolicySpec.load(workdir)
  with pytest.raises(ValueError, match="image.size=48 differs"):
    dataclasses.replace(spec, image=dataclasses.replace(spec.image, size=48))
  with pytest.raises(ValueError, match="decoder='beam'"):
    dataclasses.replace(spec, decoder=dataclasses.replace(spec.decoder, kind="beam"))
