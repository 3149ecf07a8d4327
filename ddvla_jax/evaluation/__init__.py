"""Evaluation: one results schema, one set of flags, one table, two benchmarks.

  results.py   the results schema (`RESULT_KEYS`, `TASK_KEYS`), `task_row`, and
               `write_results`, the one way a results file is written (validated first)
  flags.py     the absl flags both CLIs share (workdir, suite, tasks, seed, decoder
               settings, ...) and their parsing; `EvalError`
  table.py     `format_table`, the one printer of a results dict
  policies.py  what the LIBERO harness runs: an in-process `Policy`, a client of the
               policy server (`python -m ddvla_jax.serve`), a random policy; picklable
               factories for spawned workers
  workers.py   spawned LIBERO worker processes, with dead-worker detection
  mjx.py       batched MJX evaluation (`python -m ddvla_jax.eval`)
  libero.py    real LIBERO / LIBERO-PRO evaluation with resume (`python -m ddvla_jax.eval_libero`)
  layout.py    success per init state against where the objects were (`python -m ddvla_jax.evaluation.layout`)
  visibility.py  what a blind replay of the mean trajectory wins (`python -m ddvla_jax.evaluation.visibility`)
  grasp_trace.py how a moved object was lost between grasp and target, from a per-step trace
               (`python -m ddvla_jax.evaluation.grasp_trace`)

The LIBERO episode loop and protocol live beside the env adapter, in
`ddvla_jax/envs/libero_episodes.py`.
"""

# The one default decoder/rollout seed of both CLIs (`--seed`). 0 because the committed MJX
# results were produced with it; pass --seed=7 to match OpenVLA-OFT's LIBERO default.
DEFAULT_SEED = 0
