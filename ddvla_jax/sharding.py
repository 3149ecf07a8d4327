"""Device mesh, logical-axis rules and multi-host start-up.

Every param carries logical axis names (models/llama.py, models/vit.py,
models/vla.py). `LOGICAL_RULES` maps them to the mesh axes `data`, `fsdp`
and `tensor`: with FSDP the large `embed`/`vision_embed` dims of weights are
split over `fsdp`, the batch over `data` x `fsdp`. A dim that the mesh axis
does not divide stays replicated (so tiny test models shard on any mesh).
"""
from __future__ import annotations

import os
from typing import Any, Sequence, Tuple

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

MESH_AXES = ("data", "fsdp", "tensor")
BATCH_AXES = ("data", "fsdp")

LOGICAL_RULES: Tuple[Tuple[str, Any], ...] = (
    ("embed", "fsdp"),
    ("vision_embed", "fsdp"),
    ("embed_in", None),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("head_dim", None),
    ("vocab", "tensor"),
    ("action_vocab", None),
    ("proprio", None),
    ("layers", None),
)


def maybe_initialize_distributed() -> None:
  """`jax.distributed.initialize()` when launched as one of several processes.

  Detects an explicit coordinator (JAX_COORDINATOR_ADDRESS), SLURM with more
  than one task, or a multi-host TPU slice (jax auto-detects the rest).
  """
  if getattr(jax.distributed, "is_initialized", lambda: False)():
    return
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    jax.distributed.initialize(
        coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
        num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
        process_id=int(os.environ["JAX_PROCESS_ID"]))
  elif int(os.environ.get("SLURM_NTASKS", "1")) > 1 or os.environ.get("TPU_WORKER_HOSTNAMES", "").count(",") > 0:
    jax.distributed.initialize()


def make_mesh(data: int = -1, fsdp: int = 1, tensor: int = 1, devices: Sequence[Any] | None = None) -> Mesh:
  """Mesh of shape (data, fsdp, tensor) over all devices; -1 takes what is left."""
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  sizes = [data, fsdp, tensor]
  if sizes.count(-1) > 1:
    raise ValueError(f"at most one mesh axis may be -1; got data={data}, fsdp={fsdp}, tensor={tensor}")
  known = int(np.prod([s for s in sizes if s != -1]))
  if -1 in sizes:
    if n % known:
      raise ValueError(f"{n} devices are not divisible by fsdp*tensor={known}")
    sizes[sizes.index(-1)] = n // known
  if int(np.prod(sizes)) != n:
    raise ValueError(f"mesh data={sizes[0]} x fsdp={sizes[1]} x tensor={sizes[2]} needs "
                     f"{int(np.prod(sizes))} devices; {n} are present")
  arr = np.asarray(devices, dtype=object).reshape(sizes)
  return Mesh(arr, MESH_AXES)


def _fit_spec(spec: P, shape: Tuple[int, ...], mesh: Mesh) -> P:
  """Drops mesh axes that do not divide the corresponding dim."""
  out = []
  for dim, axes in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
    names = (axes,) if isinstance(axes, str) else tuple(axes or ())
    size = int(np.prod([mesh.shape[a] for a in names])) if names else 1
    out.append(axes if names and dim % size == 0 else None)
  return P(*out)


def param_shardings(boxed_abstract_params, mesh: Mesh, rules=LOGICAL_RULES):
  """NamedShardings for a (boxed, possibly abstract) param tree from its logical names."""
  specs = nn.get_partition_spec(boxed_abstract_params)
  with nn.logical_axis_rules(rules):
    mesh_specs = nn.logical_to_mesh(specs)
  shapes = jax.tree_util.tree_map(lambda x: tuple(x.shape), nn.unbox(boxed_abstract_params))
  return jax.tree_util.tree_map(
      lambda spec, shape: NamedSharding(mesh, _fit_spec(spec, shape, mesh)), mesh_specs, shapes,
      is_leaf=lambda x: isinstance(x, P))


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
  """Leading (batch) dim split over data x fsdp, the rest replicated."""
  return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def shard_batch(batch: dict, mesh: Mesh) -> dict:
  """Host-local numpy batch -> global jax.Arrays sharded on the batch dim.

  Each process passes its own slice (per-host data sharding); the global
  batch is the concatenation over processes.
  """
  def put(x):
    x = np.asarray(x)
    return jax.make_array_from_process_local_data(batch_sharding(mesh, x.ndim), x)
  return jax.tree_util.tree_map(put, batch)
