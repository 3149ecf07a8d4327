"""`python -m ddvla_jax.eval_libero`: a policy on the real LIBERO / LIBERO-PRO suites (CPU, robosuite).

    python -m ddvla_jax.eval_libero --workdir=DIR [--step=N] --suite=libero_spatial \
        [--tasks=0,1] [--episodes_per_task=50] [--workers=N] [--video] [--out=DIR]
    python -m ddvla_jax.eval_libero --policy_server=HOST:PORT --suite=libero_spatial [--workers=N]

A thin entry point: the driver, resume and flags live in `ddvla_jax/evaluation/libero.py`,
the episode loop and protocol in `ddvla_jax/envs/libero_episodes.py`, the env adapter in
`ddvla_jax/envs/libero.py` (docs/libero.md).
"""
import sys
from typing import Any, Dict, Optional, Sequence

from absl import app

from ddvla_jax.evaluation import flags as _flags
from ddvla_jax.evaluation.libero import cli_main, evaluate, run  # noqa: F401  (the API)


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
  """The command in process: parses `argv` (flags only; default sys.argv[1:]), evaluates, returns the
  results. Errors are raised (the command line prints them as one line and exits 2)."""
  _flags.parse(["eval_libero", *(sys.argv[1:] if argv is None else argv)])
  return run(["eval_libero"])


if __name__ == "__main__":
  app.run(cli_main, flags_parser=_flags.flags_parser)
