"""`python tests/_faulty_train.py FAULT AT <ddvla_jax.train flags>`: the training CLI with one
fault injected, for tests/test_faults.py. Nothing here ships: the faults are patched in.

FAULT:
  kill        SIGKILL this process when the train step that produces step AT+1 starts
              (steps <= AT are done, logged and, at save points, saved).
  nan_params  the update that produces step AT turns every param NaN (loss and grad norm,
              computed from the params before the update, stay finite).
  kill_in_tokenizer_save
              SIGKILL halfway through writing the text tokenizer file (AT unused).
"""
import os
import signal
import sys

# The checkout this file is in, not whatever `pip install -e` points at (a script's sys.path[0]
# is its own directory, so `import ddvla_jax` would otherwise find the installed copy).
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ddvla_jax  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import app  # noqa: E402

from ddvla_jax import text  # noqa: E402
from ddvla_jax import train as train_lib  # noqa: E402

fault, at = sys.argv[1], int(sys.argv[2])
real_make_train_step = train_lib.ts.make_train_step


# One jitted map (op-by-op it compiles a multiply per param shape, ~1 min on 2 cores).
poison = jax.jit(lambda params: jax.tree_util.tree_map(lambda x: x * jnp.nan, params))


def make_train_step(*args, **kwargs):
  step_fn = real_make_train_step(*args, **kwargs)

  def faulty(state, batch, rng):
    before = int(state.step)
    if fault == "kill" and before == at:
      os.kill(os.getpid(), signal.SIGKILL)
    state, metrics = step_fn(state, batch, rng)
    if fault == "nan_params" and before + 1 == at:
      state = state.replace(params=poison(state.params))
    return state, metrics
  return faulty


def save_then_die(self, directory):
  os.makedirs(directory, exist_ok=True)
  import json
  body = json.dumps({"kind": self.kind, "version": 1, "tokens": self._itos}, indent=0)
  with open(os.path.join(directory, text.BUILTIN_FILE), "w") as f:
    f.write(body[: len(body) // 2])
    f.flush()
    os.fsync(f.fileno())
    os.kill(os.getpid(), signal.SIGKILL)


train_lib.ts.make_train_step = make_train_step
if fault == "kill_in_tokenizer_save":
  text.BuiltinTextTokenizer.save = save_then_die
kwargs = {"flags_parser": train_lib._parse_flags} if hasattr(train_lib, "_parse_flags") else {}
app.run(train_lib.main, argv=[sys.argv[0]] + sys.argv[3:], **kwargs)
