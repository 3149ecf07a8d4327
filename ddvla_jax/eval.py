"""`python -m ddvla_jax.eval`: batched MJX evaluation of a training workdir.

    python -m ddvla_jax.eval --workdir=DIR [--step=N] --suite=spatial|object|goal|long|all \
        [--perturbation=lang|vision|layout] [--episodes_per_task=50] [--steps=12 --ranking=... --noremask ...]

A thin entry point: the evaluation lives in `ddvla_jax/evaluation/mjx.py`, its flags
(shared with `python -m ddvla_jax.eval_libero`) in `ddvla_jax/evaluation/flags.py`, the
results schema in `ddvla_jax/evaluation/results.py`.
"""
from absl import app

from ddvla_jax.evaluation import flags as _flags
from ddvla_jax.evaluation.mjx import cli_main as main, evaluate_suite  # noqa: F401  (the CLI and the API)

if __name__ == "__main__":
  app.run(main, flags_parser=_flags.flags_parser)
