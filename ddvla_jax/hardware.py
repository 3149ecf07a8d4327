"""Device facts for results files: what ran a measurement, and its HBM bandwidth and peak FLOP/s.

`device_specs` is the one device table (benchmark floors and MFU); every
results file records `device_info()`, so numbers from different machines are
never compared by accident.
"""
from __future__ import annotations

import datetime
import platform
from typing import Any, Dict, Optional, Tuple

import jax

# Device-kind substring -> (HBM bytes/s, dense bf16 FLOP/s without sparsity). First match wins,
# so more specific names come first. H100 SXM and H200 are the same compute die.
DEVICE_SPECS: Tuple[Tuple[str, Tuple[float, float]], ...] = (
    ("H200", (4.8e12, 989e12)),
    ("H100 PCIe", (2.0e12, 756e12)),
    ("H100", (3.35e12, 989e12)),
    ("H800", (3.35e12, 989e12)),
    ("A100", (2.0e12, 312e12)),
)


def jaxlib_version() -> Optional[str]:
  try:
    import jaxlib
    return jaxlib.__version__
  except Exception:  # noqa: BLE001
    return None


def device_name() -> str:
  """'platform:device_kind' of the first JAX device, as results files record it, e.g.
  'gpu:NVIDIA H100 80GB HBM3', 'cpu:cpu'."""
  d = jax.devices()[0]
  return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def device_info() -> Dict[str, Any]:
  """What ran the benchmark: first device's kind, platform, device count, versions, UTC date."""
  dev = jax.devices()[0]
  return dict(device=str(dev), device_kind=getattr(dev, "device_kind", str(dev)), platform=dev.platform,
              num_devices=jax.device_count(), num_processes=jax.process_count(),
              jax_version=jax.__version__, jaxlib_version=jaxlib_version(),
              python=platform.python_version(), hostname=platform.node(),
              date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))


def device_specs(kind: Optional[str] = None, hbm_bandwidth: Optional[float] = None,
                 peak_flops: Optional[float] = None) -> Tuple[Optional[float], Optional[float]]:
  """(HBM bytes/s, peak dense bf16 FLOP/s) for `kind` (default: the first device's).

  Explicit values win; unknown devices (CPU) give None for what was not given.
  """
  kind = kind if kind is not None else getattr(jax.devices()[0], "device_kind", "")
  spec = next((s for key, s in DEVICE_SPECS if key.lower() in kind.lower()), (None, None))
  return (hbm_bandwidth or spec[0], peak_flops or spec[1])
