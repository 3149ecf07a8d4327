"""The absl flags both evaluation CLIs share, defined once (so both modules import into one process).

`python -m ddvla_jax.eval` (MJX) and `python -m ddvla_jax.eval_libero` (LIBERO) take the
same spellings (`_`, absl booleans `--video` / `--novideo`) for the same things:

  --workdir --step              the checkpoint (train.py defines the same two flags)
  --weights                     its EMA or its trained params (auto: the EMA where there is one)
  --suite --tasks --episodes_per_task --seed --max_steps --replan --out --video --videos_per_task
  --deterministic               deterministic GPU ops (set before jax starts a backend: `request_determinism`)
  --steps --ranking --tau0 --temperature --remask --eta_max --schedule --candidates --remask_scope --decoder
  --decode=FIELD=VALUE          decoder settings (None keeps the checkpoint's)
"""
from __future__ import annotations

import os
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

from absl import flags

from ddvla_jax.evaluation import DEFAULT_SEED
from ddvla_jax.evaluation.results import EvalError


def _shared_flag(define, name, *args, **kwargs):
  # train.py defines --workdir and --step (same types) too; one process (the test suite) may import both.
  return flags.FlagHolder(flags.FLAGS, flags.FLAGS[name]) if name in flags.FLAGS else define(name, *args, **kwargs)


WORKDIR = _shared_flag(flags.DEFINE_string, "workdir", None, "Training workdir (meta/ + checkpoints/).")
STEP = _shared_flag(flags.DEFINE_integer, "step", None, "Checkpoint step (default: latest complete).")
WEIGHTS = flags.DEFINE_enum("weights", "auto", ["auto", "ema", "params"], "Which params of the checkpoint: "
                            "auto (the EMA where it was trained with optim.ema_decay > 0), ema, params.")
SUITE = flags.DEFINE_string("suite", None, "MJX: spatial | object | goal | long | all (default spatial). "
                            "LIBERO: libero_spatial | libero_object | libero_goal | libero_10 | libero_90 or a "
                            "LIBERO-PRO suite (<suite>_lan | _object | _swap | _task); required.")
TASKS = flags.DEFINE_list("tasks", None, "Task ids to run (default: all of the suite).")
EPISODES = flags.DEFINE_integer("episodes_per_task", 50, "Init states 0..N-1 per task (<= 50).")
SEED = flags.DEFINE_integer("seed", DEFAULT_SEED, "Decoder/rollout seed (see ddvla_jax/evaluation/__init__.py).")
MAX_STEPS = flags.DEFINE_integer("max_steps", None, "Override the suite's episode step limit.")
REPLAN = flags.DEFINE_integer("replan", None, "Query the policy every N env steps, executing N actions of each "
                              "chunk open loop (default: the chunk length H).")
OUT = flags.DEFINE_string("out", None, "Output directory (results.json, videos/; default under the workdir), "
                          "or the results file itself when it ends in .json (DIR/NAME.json: videos and "
                          "figures go to DIR/NAME/).")
VIDEO = flags.DEFINE_bool("video", False, "Write videos of the first --videos_per_task episodes of each task.")
VIDEOS_PER_TASK = flags.DEFINE_integer("videos_per_task", 2, "Episodes per task to film with --video.")
DETERMINISTIC = flags.DEFINE_bool("deterministic", True, "Ask XLA for deterministic GPU ops "
                                  "(--xla_gpu_deterministic_ops=true unless XLA_FLAGS names it): the same "
                                  "checkpoint and seed then give the same episodes (~15% more rollout time "
                                  "on an H100). No effect on CPU, whose evals reproduce anyway.")

# Decoder settings: every ablation is a flag; None keeps the checkpoint's value.
_DECODER_FLAGS = (  # (DecodeConfig field or "decoder", flag)
    ("steps", flags.DEFINE_integer("steps", None, "Refinement steps T (1 = parallel decoding).")),
    ("ranking", flags.DEFINE_string("ranking", None, "max_confidence | confidence_gap | random.")),
    ("tau0", flags.DEFINE_float("tau0", None, "Initial temperature (0 = argmax).")),
    ("temperature", flags.DEFINE_string("temperature", None, "linear | fixed temperature schedule.")),
    ("remask", flags.DEFINE_bool("remask", None, "Secondary re-masking on/off (--remask / --noremask).")),
    ("eta_max", flags.DEFINE_float("eta_max", None, "Re-masking threshold at the end of decoding.")),
    ("schedule", flags.DEFINE_string("schedule", None, "Decoding mask schedule (cosine, linear, ...).")),
    ("candidates", flags.DEFINE_string("candidates", None, "DecodeConfig.candidates: tempered | noisy_ranking (see ddvla_jax/decoding.py).")),
    ("remask_scope", flags.DEFINE_string("remask_scope", None, "Positions re-checked by re-masking: earlier | kept "
                                         "(see ddvla_jax/decoding.py).")),
    ("decoder", flags.DEFINE_string("decoder", None, "diffusion | ar (default: the training objective's).")),
)
DECODE = flags.DEFINE_multi_string("decode", [], "Any decoder setting FIELD=VALUE, repeatable (e.g. steps=1); "
                                   "values are JSON, else strings.")


def parse_task_ids(values, flag: str = "--tasks") -> Optional[List[int]]:
  """['0', '3'] or '0,3' -> [0, 3]; anything else names the flag (a bare int() error names nothing)."""
  if values is None:
    return None
  items = [str(v).strip() for v in (values.split(",") if isinstance(values, str) else values) if str(v).strip()]
  bad = [v for v in items if not v.lstrip("-").isdigit()]
  if bad or not items:
    raise EvalError(f"{flag}={','.join(items)}: task ids must be comma-separated integers "
                    f"(e.g. {flag}=0,3); bad: {bad}")
  return [int(v) for v in items]


def decode_overrides() -> Dict[str, Any]:
  """{field: value} for `Policy.with_decoding` from the named decoder flags and `--decode`."""
  from ddvla_jax.serve import decode_changes  # the server's --decode parser: one syntax everywhere
  out = {key: flag.value for key, flag in _DECODER_FLAGS if flag.value is not None}
  try:
    out.update(decode_changes(DECODE.value))
  except ValueError as e:
    raise EvalError(str(e)) from e
  return out


def output_paths(out: str, name: str = "results.json") -> Tuple[str, str]:
  """--out -> (directory for videos and figures, results file): DIR -> (DIR, DIR/results.json);
  DIR/NAME.json -> (DIR/NAME, DIR/NAME.json). A results file gets a folder of its own beside it, so
  runs that write results files side by side (the seeds of an ablation) keep their own figures and
  videos instead of overwriting one another's."""
  if out.endswith(".json"):
    return os.path.abspath(out)[:-len(".json")], out
  return out, os.path.join(out, name)


def normalize_argv(argv: Sequence[str]) -> List[str]:
  """Accepts the `-` spellings of earlier eval_libero versions: `--episodes-per-task=3` -> `--episodes_per_task=3`,
  `--no-progress` -> `--noprogress` (argv[0], the program, and non-flag arguments pass unchanged)."""
  out = list(argv[:1])
  for arg in argv[1:]:
    if arg.startswith("--") and arg != "--":
      name, eq, value = arg[2:].partition("=")
      name = name.replace("-", "_")
      if name.startswith("no_") and name not in flags.FLAGS and name[3:] in flags.FLAGS:
        name = "no" + name[3:]
      arg = f"--{name}{eq}{value}"
    out.append(arg)
  return out


def parse(argv: Sequence[str]) -> List[str]:
  """Resets every flag to its default, then parses `argv` (argv[0] is the program); returns the rest.

  For in-process callers (tests): absl keeps values of an earlier parse otherwise.
  """
  flags.FLAGS.unparse_flags()
  return flags.FLAGS(normalize_argv(argv))


def flags_parser(argv: Sequence[str]) -> List[str]:
  """`app.run(main, flags_parser=...)`: a bad flag is one line on stderr and exit code 2, not a usage dump."""
  try:
    return flags.FLAGS(normalize_argv(argv))
  except flags.Error as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)


def request_determinism() -> bool:
  """Called by both CLIs before jax starts a backend: asks XLA for deterministic GPU ops under
  --deterministic (the default). Returns whether they are in effect; when jax started a backend
  first (an in-process caller), they are not, and a warning says so."""
  from ddvla_jax import _xla_flags
  if DETERMINISTIC.value:
    try:
      _xla_flags.set_default(_xla_flags.DETERMINISTIC_OPS, "true")
    except RuntimeError as e:  # an in-process caller started jax first: record the truth, and say so
      import jax
      if jax.default_backend() != "cpu":  # (CPU evals reproduce without the flag: nothing to warn about)
        print(f"warning: {e}; this eval's GPU ops are not deterministic (set XLA_FLAGS before jax starts)",
              file=sys.stderr)
      return False
  return deterministic_ops()


def deterministic_ops() -> bool:
  """Whether this process's XLA_FLAGS ask for deterministic GPU ops (the results' `xla_deterministic_ops`)."""
  from ddvla_jax import _xla_flags
  return _xla_flags.value(_xla_flags.DETERMINISTIC_OPS) == "true"
