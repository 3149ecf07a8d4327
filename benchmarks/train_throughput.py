"""Train-step throughput (samples/s) and model FLOPs utilization of the jitted VLA train step.

What is timed: `ddvla_jax.train_step.make_train_step` (discrete-diffusion
objective, AdamW with clipping, state donated) on the mesh of
`ddvla_jax.sharding.make_mesh(data=-1, fsdp=--fsdp)` over all local devices,
params and optimizer state sharded by the logical-axis rules (as train.py
does), one fixed random batch sharded over data x fsdp. fp32 params and
optimizer state, bf16 compute (LLM and towers). Warm-up steps (compile
included) are excluded; the timed steps run back to back with one sync per
window (`--windows`), and the median window gives the step time.

Configs (all with 2 views at 128x128, proprio, 32 prompt slots, L = 56 action
tokens: sequence 1 + 2*64 + 1 + 32 + 56 = 218 tokens):
  small   the `small` VLA preset (~100M: Llama d 768 x 12 + ViT-S/16 SigLIP + DINOv2 towers)
  1b      the same towers with a TinyLlama-1.1B-shaped LLM (d 2048 x 22, FFN 5632, 32/4 heads,
          vocab 32000): a full VLA, not the LLM alone
  7b      the same towers with Llama-2-7B (needs --fsdp over several GPUs: fp32 Adam state is
          112 GB)
  --tiny  the `tiny` preset (and a 4-layer variant for "1b") for CPU smoke runs

Model FLOPs per step (`ddvla_jax.flops.llama_forward_flops` / `vit_forward_flops`):
  3 x forward, forward = towers (2 N_vit T_vit + 4 blocks T_vit^2 d per image, both towers, every
  view) + projector + proprio MLP + LLM (2 N_llm S + 4 layers S^2 d) + action head (2 d K L),
  i.e. 6 N tokens + 12 layers seq^2 width per sample for every transformer; only matmuls,
  masked attention counted in full, rematerialization not counted.
MFU = model FLOPs per step / (step time x peak FLOP/s per device x devices). The XLA count
(`flops.lowered_flops`: the lowered program's `cost_analysis()['flops']` / devices, includes remat
recompute and elementwise work; the compiled program's count misses cuBLAS matmuls on GPUs)
is reported beside it as a cross-check (`xla_over_model`).

  python benchmarks/train_throughput.py --out benchmarks/results/train_throughput_h100.json \\
      --md benchmarks/results/train_throughput_h100.md
  python benchmarks/train_throughput.py --configs 1b --batches 32,64 --remat --out /tmp/t.json
  python benchmarks/train_throughput.py --tiny --out /tmp/tiny.json          # CPU smoke run
XLA_FLAGS from the environment are used as given (recorded in the JSON).
"""
from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax import benchmarking as bench, flops as flops_lib, hardware, profiling, sharding
from ddvla_jax import train_step as ts
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.tokenizer import ActionTokenizer
from ddvla_jax.weights.random import random_params, tree_size

CONFIGS = ("small", "1b", "7b")
# Default per-device batch sizes of the default sweep (`--batches` overrides).
DEFAULT_BATCHES = {"small": (256,), "1b": (32, 64), "7b": (8,)}
TINY_BATCHES = {"small": (4,), "1b": (4,), "7b": (2,)}
ANCHORS = {
    "maxtext_llama2_7b_h100_mfu": 0.50,
    "pytorch_fsdp_mfu_range": [0.37, 0.46],
    "goal_mfu_1b": 0.45,
    "note": "MaxText reports ~50% MFU for Llama-2-7B training on H100; PyTorch FSDP reports 37-46%. "
            "Goal here: >= 45% MFU for the ~1B config.",
}


def model_config(name: str, *, tiny: bool = False, remat: bool = False, scan_layers: bool = False,
                 num_views: int = 2) -> vla_lib.VLAConfig:
  """fp32 params, bf16 compute; `small` towers for every config (see the module docstring)."""
  if name not in CONFIGS:
    raise ValueError(f"config {name!r} is not one of {CONFIGS}")
  base = vla_lib.preset("tiny" if tiny else "small")
  llm = base.llm
  if tiny and name != "small":
    llm = llm.replace(num_layers=4, hidden_size=128, intermediate_size=256, num_heads=4, num_kv_heads=2)
  elif name == "1b":
    llm = llama_lib.LlamaConfig.tinyllama_1b()
  elif name == "7b":
    llm = llama_lib.LlamaConfig.llama2_7b()
  llm = llm.replace(param_dtype=jnp.float32, dtype=jnp.bfloat16, remat=remat, scan_layers=scan_layers)
  vision = tuple(v.replace(param_dtype="float32", dtype="bfloat16", remat=remat, scan_layers=scan_layers)
                 for v in base.vision)
  return base.replace(llm=llm, vision=vision, num_views=num_views, proprio_dim=8, horizon=8)


def model_flops_per_sample(cfg: vla_lib.VLAConfig) -> float:
  """Model FLOPs of one training sample (forward + backward = 3 x forward)."""
  s, l = cfg.seq_len, cfg.action_len
  forward = (flops_lib.vla_vision_flops(cfg, 1) + flops_lib.llama_forward_flops(cfg.llm, 1, s)
             + flops_lib.vla_head_flops(cfg, l))
  return 3.0 * forward


def random_batch(cfg: vla_lib.VLAConfig, batch: int, seed: int = 0) -> dict:
  """Host numpy batch of the train step's fields (actions in [-1, 1])."""
  g = np.random.default_rng(seed)
  s = cfg.image_size
  return {"images": g.integers(0, 256, (batch, cfg.num_views, s, s, 3), dtype=np.uint8),
          "view_valid": np.ones((batch, cfg.num_views), bool),
          "proprio": g.uniform(-1, 1, (batch, cfg.proprio_dim)).astype(np.float32),
          "prompt_ids": g.integers(2, cfg.llm.vocab_size, (batch, cfg.max_prompt_len), dtype=np.int32),
          "prompt_valid": np.ones((batch, cfg.max_prompt_len), bool),
          "actions": g.uniform(-1, 1, (batch, cfg.horizon, cfg.action_dim)).astype(np.float32),
          "action_pad_mask": np.ones((batch, cfg.horizon), bool)}


def build(cfg: vla_lib.VLAConfig, mesh, seed: int = 0):
  """(state, jitted step): the training state of `ts.create_train_state` (train.py's builder), random params."""
  state, state_sh = ts.create_train_state(
      cfg, ts.OptimizerConfig(weight_decay=0.01), mesh, jax.random.key(seed),
      init_params=lambda abstract, param_sh: random_params(abstract, seed, out_shardings=param_sh))
  rep = state_sh.step
  tokenizer = ActionTokenizer.from_stats(-np.ones(cfg.action_dim), np.ones(cfg.action_dim),
                                         num_bins=cfg.num_bins)
  step = ts.make_train_step(ts.vla_apply_fn(vla_lib.VLA(cfg)), tokenizer, ts.ObjectiveConfig(),
                            out_shardings=(state_sh, rep))
  return state, step


def run_one(name: str, per_device_batch: int, args, mesh, peak) -> dict:
  cfg = model_config(name, tiny=args.tiny, remat=args.remat, scan_layers=args.scan_layers)
  n_dev = mesh.devices.size
  batch = per_device_batch * n_dev
  row = dict(config=name, per_device_batch=per_device_batch, global_batch=batch, seq_len=cfg.seq_len,
             remat=args.remat, scan_layers=args.scan_layers)
  bench.log(f"{name}: building state (B={batch}, {n_dev} devices)")
  state, step = build(cfg, mesh, args.seed)
  n_params = tree_size(state.params)
  row.update(params=n_params, llm_params=tree_size(state.params["llm"]))
  host = random_batch(cfg, batch, args.seed)
  data = sharding.shard_batch(host, mesh)
  rng = jax.random.key(args.seed)
  lowered = step.lower(state, data, rng)
  exe = lowered.compile(bench.smoke_compiler_options(args.tiny))
  bench.log(f"{name}: compiled")
  # The lowered program's count: the compiled one leaves out the GPU's library matmuls (flops.py).
  xla_flops = flops_lib.lowered_flops(lowered, n_dev)
  mem = bench.compiled_memory(exe)
  losses = []

  def one(st):
    st, metrics = exe(st, data, rng, *step.codec_args)  # the codec is an argument of the program
    losses.append(metrics["loss"])
    return st

  per_step_ms, state = bench.time_windows(one, state, steps=args.steps, windows=args.windows, warmup=args.warmup)
  loss = float(losses[-1])
  if not np.isfinite(loss):
    raise FloatingPointError(f"non-finite loss {loss} after {len(losses)} steps")
  step_ms = float(np.median(per_step_ms))
  flops = model_flops_per_sample(cfg) * batch
  row.update(step_ms=round(step_ms, 3), step_ms_windows=[round(x, 3) for x in per_step_ms],
             samples_per_s=round(batch / step_ms * 1e3, 2),
             samples_per_s_per_device=round(batch / step_ms * 1e3 / n_dev, 2),
             tokens_per_s=round(batch * cfg.seq_len / step_ms * 1e3, 1),
             model_tflops_per_step=round(flops / 1e12, 4),
             model_tflops_per_s_per_device=round(flops / (step_ms / 1e3) / n_dev / 1e12, 3),
             xla_tflops_per_step_per_device=None if xla_flops is None else round(xla_flops / 1e12, 4),
             xla_over_model=None if xla_flops is None else round(xla_flops * n_dev / flops, 4),
             mfu=None, xla_flops_utilization=None, loss=round(loss, 4), memory=mem,
             timed_steps=args.steps, warmup_steps=args.warmup)
  if peak:
    row["mfu"] = round(flops / (step_ms / 1e3) / (peak * n_dev), 4)
    if xla_flops is not None:
      row["xla_flops_utilization"] = round(xla_flops / (step_ms / 1e3) / peak, 4)
  if args.profile_calls:
    box = [state]  # the step donates its state: each traced call takes the previous one's

    def call():
      box[0] = one(box[0])
      return box[0].step
    row.update(bench.profile_fields(call, (), args.profile_calls))
    state = box[0]
  del state, exe
  return row


def markdown(report: dict) -> str:
  head = (f"Train-step throughput on **{report['device_kind']}** x{report['num_devices']} (jax "
          f"{report['jax_version']}, {report['date']}); mesh {report['mesh']}, fp32 params + AdamW, bf16 compute, "
          f"2 views 128x128, {_seq_lens(report)}; peak "
          f"{bench.sci(report['peak_flops'])} FLOP/s per device. MFU = analytic model FLOPs / (step time x peak x devices); "
          f"anchors: MaxText Llama-2-7B ~50% on H100, PyTorch FSDP 37-46%, goal >= 45% at 1B.")
  rows = []
  for r in report["results"]:
    if "error" in r:
      rows.append([r["config"], r.get("params"), r["global_batch"], r["remat"], "error: " + r["error"][:60],
                   "-", "-", "-", "-", "-"])
      continue
    rows.append([r["config"], f"{r['params'] / 1e6:.0f}M", r["global_batch"], r["remat"], r["step_ms"],
                 r["samples_per_s"], r["model_tflops_per_s_per_device"],
                 None if r["mfu"] is None else f"{100 * r['mfu']:.1f}%", r["xla_over_model"], r["loss"]])
  text = head + "\n\n" + bench.markdown_table(
      ["config", "params", "global B", "remat", "step ms", "samples/s", "model TFLOP/s/device", "MFU",
       "XLA/model FLOPs", "loss"], rows)
  prof = profiling.markdown(report["results"], ["config", "global B", "remat"],
                            lambda r: (r["config"], r["global_batch"], r["remat"]))
  return text + ("\n\n" + prof if prof else "")


def _seq_lens(report: dict) -> str:
  lens = sorted({c["max_prompt_len"] and c.get("seq_len") for c in report["configs"].values()} - {None})
  return "seq " + "/".join(map(str, lens)) if lens else ""


def parse_args(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  bench.add_common_args(ap)
  ap.add_argument("--configs", "--config", dest="configs", default="small,1b",
                  help=f"comma list of {CONFIGS} (default small,1b)")
  ap.add_argument("--batches", "--batch", dest="batches", default=None,
                  help="comma list of per-device batch sizes for every config (default per config: "
                       + ", ".join(f"{k} {','.join(map(str, v))}" for k, v in DEFAULT_BATCHES.items()) + ")")
  ap.add_argument("--steps", type=int, default=None, help="timed steps (default 20; tiny 3)")
  ap.add_argument("--windows", type=int, default=None, help="timing windows, one sync each (default 4; tiny 1)")
  ap.add_argument("--fsdp", type=int, default=1, help="fsdp mesh axis size (data axis takes the rest)")
  ap.add_argument("--remat", action="store_true", help="rematerialize every LLM and ViT block")
  ap.add_argument("--scan-layers", action="store_true", help="nn.scan the blocks (faster compile)")
  ap.add_argument("--profile-calls", type=int, default=0,
                  help="also trace this many train steps with jax.profiler and add where the device time goes "
                       "to the row (`profile`: busy / idle ms, kernels per step, by category)")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  if args.profile_calls < 0:
    ap.error(f"--profile-calls must be >= 0; got {args.profile_calls}")
  args.configs = bench.parse_list(args.configs, str, "configs")
  for c in args.configs:
    if c not in CONFIGS:
      ap.error(f"--configs: {c!r} is not one of {CONFIGS}")
  args.batches = bench.parse_list(args.batches, int, "batches") or None
  if args.batches and min(args.batches) < 1:
    ap.error(f"--batches must be positive; got {args.batches}")
  bench.apply_common_args(args, repeats=1, warmup=2, tiny_repeats=1, tiny_warmup=1)
  args.steps = args.steps or (3 if args.tiny else 20)
  args.windows = args.windows or (1 if args.tiny else 4)
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  info = hardware.device_info()
  _, peak = hardware.device_specs(info["device_kind"], args.hbm_bandwidth, args.peak_flops)
  mesh = sharding.make_mesh(data=-1, fsdp=args.fsdp)
  report = dict(benchmark="train_throughput", **info, peak_flops=peak, tiny=args.tiny,
                mesh=dict(mesh.shape), xla_flags=os.environ.get("XLA_FLAGS", ""),
                compiler_options=bench.smoke_compiler_options(args.tiny), objective="diffusion",
                optimizer="adamw (clip 1.0, b2 0.95, wd 0.01)", param_dtype="float32", compute_dtype="bfloat16",
                flops_formula="3 x forward; forward = sum over transformers of 2 N_matmul tokens + "
                              "4 layers q_len kv_len width (+ projector, proprio MLP, action head)",
                anchors=ANCHORS, configs={}, results=[])
  for name in args.configs:
    cfg = model_config(name, tiny=args.tiny, remat=args.remat, scan_layers=args.scan_layers)
    report["configs"][name] = dict(cfg.to_dict(), seq_len=cfg.seq_len,
                                   model_flops_per_sample=model_flops_per_sample(cfg))
    batches = args.batches or (TINY_BATCHES if args.tiny else DEFAULT_BATCHES)[name]
    for b in batches:
      try:
        row = run_one(name, b, args, mesh, peak)
      except Exception as e:  # noqa: BLE001  (an OOM at one batch size keeps the other rows)
        row = dict(config=name, per_device_batch=b, global_batch=b * mesh.devices.size, remat=args.remat,
                   error=bench.error_text(e), oom=bench.is_oom(e))
      report["results"].append(row)
      bench.log(" ".join(f"{k}={v}" for k, v in row.items() if k not in ("memory", "step_ms_windows")))
      bench.write_report(report, args.out, args.md, markdown(report))
  print(markdown(report))
  return report


if __name__ == "__main__":
  main()
