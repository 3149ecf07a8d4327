"""Spawned LIBERO worker processes: each builds its policy and one env at a time, asks for work units.

Each worker talks to the parent over its own pipe: its reports are never lost in a
buffer when it is killed, and its death reads as end-of-file at once. A worker that
dies without saying it is done (killed, segfault, out of memory) is reported on stderr
as one line naming its number, pid, exit code and the episodes it was running, and
the others go on; `run_workers` returns the deaths, the caller writes the episodes
that finished and tells the user to rerun (the rerun resumes).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import traceback
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from ddvla_jax.envs import libero_episodes


def _worker_main(wid: int, policy_factory, protocol, video_dir, videos_per_task, env_factory, conn):
  """Spawned worker: builds its policy, then asks for units ("next") until it gets None.

  Every report goes straight into its own pipe (`Connection.send` writes synchronously), so
  what it sent before being killed reaches the parent, and no lock is shared with others.
  """
  from ddvla_jax.evaluation.policies import as_harness_policy
  envs: dict = {}
  policy = None
  try:
    policy = as_harness_policy(policy_factory)
    conn.send(("policy", policy.info()))
    while True:
      conn.send(("next", None))
      unit = conn.recv()
      if unit is None:
        break
      libero_episodes.run_units([unit], policy, protocol, lambda k, p: conn.send((k, p)), video_dir=video_dir,
                                videos_per_task=videos_per_task, envs=envs, env_factory=env_factory)
  except BaseException:  # noqa: BLE001  (reported to the parent, which raises)
    conn.send(("error", traceback.format_exc()))
  finally:
    for env in envs.values():
      env.close()
    if policy is not None:
      policy.close()
    conn.send(("done", os.getpid()))
    conn.close()


def _exit_reason(code: Optional[int]) -> str:
  if code is not None and code < 0:
    try:
      return f"exit code {code} ({signal.Signals(-code).name})"
    except ValueError:
      pass
  return f"exit code {code}"


def run_workers(policy_factory, protocol, units: Sequence[Tuple[int, List[int]]], workers: int,
                emit: Callable[[str, dict], None], *, video_dir: Optional[str] = None, videos_per_task: int = 0,
                env_factory: Callable = libero_episodes.open_task_env,
                on_policy: Optional[Callable] = None) -> Tuple[Dict[str, Any], List[dict]]:
  """Spawns `workers` processes and hands them `units` one at a time; returns (first policy info, deaths).

  `emit(kind, payload)` gets every "task" and "episode" report; `on_policy(info)` the first
  worker's policy info (it may raise to stop the run). A worker's Python exception is raised
  here (RuntimeError, its traceback printed). A worker whose pipe closes before its "done"
  died (killed, segfault, out of memory): it is reported at once on stderr and listed in the
  returned deaths `{"worker", "pid", "exitcode", "unit"}`; the others go on.
  """
  from multiprocessing.connection import wait
  ctx = mp.get_context("spawn")
  todo = list(units)
  workers = max(1, min(workers, len(todo)))
  env_vars = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
  saved = {k: os.environ.get(k) for k in env_vars}
  os.environ.update(env_vars)  # inherited by the spawned children
  procs, conns = [], []
  try:
    for i in range(workers):
      parent_end, child_end = ctx.Pipe()
      p = ctx.Process(target=_worker_main, args=(i, policy_factory, protocol, video_dir, videos_per_task,
                                                 env_factory, child_end), daemon=True)
      p.start()
      child_end.close()  # the parent's copy: with it closed, the child's death reads as EOF here
      procs.append(p)
      conns.append(parent_end)
  finally:
    for k, v in saved.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v
  info: Dict[str, Any] = {}
  deaths: List[dict] = []
  current: Dict[int, Any] = {}  # worker -> the unit it is running
  live = dict(enumerate(conns))
  try:
    while live:
      for conn in wait(list(live.values())):
        wid = next(w for w, c in live.items() if c is conn)
        try:
          kind, payload = conn.recv()
        except (EOFError, OSError):  # the pipe closed without "done": the process is gone
          procs[wid].join(timeout=5)
          unit = current.get(wid)
          deaths.append({"worker": wid, "pid": procs[wid].pid, "exitcode": procs[wid].exitcode, "unit": unit})
          where = f"task {unit[0]} init states {unit[1]}" if unit else "before its first episode"
          print(f"error: LIBERO worker {wid} (pid {procs[wid].pid}) died with {_exit_reason(procs[wid].exitcode)} "
                f"while running {protocol.suite} {where}; the other workers go on", file=sys.stderr, flush=True)
          del live[wid]
          continue
        if kind == "error":
          print(payload, file=sys.stderr, flush=True)  # the whole traceback above, its last line in the error
          raise RuntimeError(f"LIBERO worker {wid} (pid {procs[wid].pid}) failed: "
                             f"{payload.strip().splitlines()[-1]}")
        if kind == "next":
          current[wid] = todo.pop(0) if todo else None
          conn.send(current[wid])
        elif kind == "done":
          del live[wid]
        elif kind == "policy":
          if not info:
            info = payload
            if on_policy is not None:
              on_policy(info)
        else:
          emit(kind, payload)
  finally:
    for p in procs:
      if p.is_alive():
        p.terminate()
      p.join(timeout=10)
    for c in conns:
      c.close()
  return info, deaths


def describe_deaths(deaths: Sequence[dict]) -> str:
  """'worker 1 (pid 123, exit code -9 (SIGKILL))' for each death, comma-separated."""
  return ", ".join(f"worker {d['worker']} (pid {d['pid']}, {_exit_reason(d['exitcode'])})" for d in deaths)
