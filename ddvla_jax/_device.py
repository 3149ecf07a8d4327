"""The name results files record for the device a number was measured on."""
from __future__ import annotations


def device_name() -> str:
  """'platform:device_kind' of the first JAX device, e.g. 'gpu:NVIDIA H100 80GB HBM3', 'cpu:cpu'."""
  import jax
  d = jax.devices()[0]
  return f"{d.platform}:{getattr(d, 'device_kind', '')}"
