"""Training and prediction throughput of EgoPHI against the per-sample-loop baseline.

Synthetic inputs: two hands (778 vertices each by default) and an object (1000 and 4000
vertices by default) on sphere-like surfaces with mesh-like kNN edge graphs. For each object
size and batch size it times full training steps (forward, losses, backward, gradient clip,
AdamW, fused on CUDA) of the batched model and of `BaselineEgoPHI` (same config, same initial
weights), reports samples/s, model FLOPs utilization (analytic FLOPs, training = 3 x forward),
peak GPU memory, the first step's extra seconds (compilation; graph capture) and predict
latency at batch 1. On CUDA the steps run under bf16 autocast by default. `--compile`,
`--compile-regions` and `--cuda-graph` add rows of the compiled (as `fit --compile`: the whole
forward and losses one graph), the region-compiled and the graph-replayed model; `--profile
FILE` adds a table of the top kernels of one step of every training row; `--data DIR`
measures the training input pipeline alone.

Examples:
  egophi-learn bench --config paper --device cuda --batch 8 32 64 --out bench.json
  egophi-learn bench --config paper --device cuda --batch 8 --compile --cuda-graph --no-baseline
  egophi-learn bench --config paper --device cuda --batch 8 --object-verts 1000 --profile prof.txt
  egophi-learn bench --config tiny --device cpu --batch 2 --object-verts 300 --steps 2
  egophi-learn bench --data DATASET --batch 8 --workers 8     # the input pipeline alone
"""

from __future__ import annotations

import argparse
import json

from egophi.learn.evaluate.throughput import peak_flops, time_predict, time_training


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="paper", choices=("paper", "tiny"),
                        help="named model config (egophi.learn.model.config)")
    parser.add_argument("--batch", type=int, nargs="+", default=[8, 32, 64],
                        help="training batch sizes (samples)")
    parser.add_argument("--object-verts", type=int, nargs="+", default=[1000, 4000],
                        help="object vertex counts to benchmark")
    parser.add_argument("--hand-verts", type=int, default=778,
                        help="vertices per hand (778 = MANO)")
    parser.add_argument("--device", default=None,
                        help="torch device; default: cuda if available, else cpu")
    parser.add_argument("--dtype", default="auto", choices=("auto", "bf16", "fp32"),
                        help="autocast precision; auto = bf16 on CUDA, fp32 on CPU")
    parser.add_argument("--steps", type=int, default=10, help="timed training steps per point")
    parser.add_argument("--warmup", type=int, default=2,
                        help="untimed steps before timing (compilation, allocator warm-up)")
    parser.add_argument("--predict-steps", type=int, default=10,
                        help="timed batch-1 predict calls")
    parser.add_argument("--compile", action="store_true",
                        help="add rows of the training step compiled as fit --compile does "
                             "(learn.model.compile.compile_step: forward and losses one "
                             "torch.compile graph, fullgraph; predict: the forward compiled)")
    parser.add_argument("--bucket", type=int, default=256, metavar="N",
                        help="with --compile: pad the compiled rows' batches to object-vertex "
                             "buckets of a multiple of N, as fit --compile does "
                             "(learn.data.buckets); 0 = no padding")
    parser.add_argument("--compile-regions", action="store_true",
                        help="add rows of the model with its repeated blocks compiled "
                             "(learn.model.compile.compile_regions)")
    parser.add_argument("--compile-mode", default=None,
                        choices=["default", "reduce-overhead", "max-autotune",
                                 "max-autotune-no-cudagraphs"],
                        help="torch.compile mode with --compile")
    parser.add_argument("--cuda-graph", action="store_true",
                        help="add rows of the training step and batch-1 predict replayed from "
                             "CUDA graphs (CUDA only)")
    parser.add_argument("--checkpoint", action="store_true",
                        help="activation checkpointing of the interaction blocks (both models)")
    parser.add_argument("--selective-recompute", action="store_true",
                        help="ModelConfig.selective_recompute: recompute the blocks' GELU and GAT "
                             "aggregate in backward, keep every matmul output (less memory)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the per-sample baseline")
    parser.add_argument("--mask-left", action="store_true",
                        help="left hand invalid in half of each training batch (the key-mask "
                             "path of the cross-attention)")
    parser.add_argument("--profile", default=None, metavar="FILE",
                        help="profile one more step of every training row (torch.profiler) and "
                             "write the top kernels by device time (CPU ops on CPU) to FILE; "
                             "also kept in the JSON as each row's `profile`")
    parser.add_argument("--profile-top", type=int, default=15,
                        help="kernels per row in the --profile table")
    parser.add_argument("--peak-tflops", type=float, default=None,
                        help="accelerator peak dense TFLOP/s for MFU; default: from the GPU "
                             "name (bf16 dense), none on CPU")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights and inputs")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="measure only the training input pipeline on this dataset "
                             "(loader samples/s, no model)")
    parser.add_argument("--workers", type=int, default=8, help="DataLoader workers with --data")
    parser.add_argument("--data-batches", type=int, default=50,
                        help="timed batches with --data (after the first)")
    parser.add_argument("--out", default=None, help="write the results as JSON to this path")


def run_benchmark(config: str = "paper", batches=(8, 32, 64), object_sizes=(1000, 4000),
                  hand_verts: int = 778, device=None, dtype: str = "auto", steps: int = 10,
                  warmup: int = 2, predict_steps: int = 10, compile_model: bool = False,
                  baseline: bool = True, peak_tflops: float | None = None, seed: int = 0,
                  checkpointing: bool = False, progress: bool = True, on_row=None,
                  compile_mode: str | None = None, cuda_graph: bool = False,
                  compile_regions_too: bool = False, mask_left: bool = False,
                  profile_top: int = 0, bucket: int = 256,
                  selective_recompute: bool = False) -> dict:
    """Run the benchmark and return its results (see module docstring).

    Rows (`model`): `batched` (eager), `graphed` (`cuda_graph`, CUDA: step and predict replayed
    from CUDA graphs), `compiled` (`compile_model`: `compile_step`; predict: the forward compiled
    whole), `regions` (`compile_regions_too`: `compile_regions`), with `cuda_graph` also
    `compiled+graphed` / `regions+graphed` predict rows, and `baseline`. `mask_left`: left hand
    invalid in half of each batch. `profile_top > 0`: a `profile` of one more step per row.
    `bucket`: the `compiled` rows train on batches padded as `fit --compile` pads them
    (`learn.data.buckets.pad_batch`; 0 = not padded).
    `on_row(results)` is called after every point with the results so far.

    Returns:
      dict with `device`, `dtype`, `config`, `params`, `flops` (object size -> per-component
      forward FLOPs per sample), `train` (rows per model/object size/batch), `predict` rows,
      and `speedup` (object size -> batch -> batched / baseline samples/s).
    """
    import copy

    import torch
    from tqdm import tqdm

    from egophi.learn.model.baseline_loop import BaselineEgoPHI
    from egophi.learn.model.config import loss_config, model_config
    from egophi.learn.model.egophi import EgoPHI

    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    amp = {"bf16": torch.bfloat16, "fp32": None}.get(dtype)
    if dtype == "auto":
        amp = torch.bfloat16 if device.type == "cuda" else None
    cfg = model_config(config, activation_checkpointing=checkpointing,
                       selective_recompute=selective_recompute)
    torch.manual_seed(seed)
    reference = EgoPHI(cfg)
    initial = copy.deepcopy(reference.state_dict())
    results: dict = {"config": config, "device": str(device), "dtype": str(amp or "float32"),
                     "compile": compile_model and (compile_mode or "default"),
                     "mask_left": mask_left,
                     "checkpointing": checkpointing,
                     "selective_recompute": selective_recompute,
                     "device_name": (torch.cuda.get_device_name(device)
                                     if device.type == "cuda" else "cpu"),
                     "params": sum(p.numel() for p in reference.parameters()),
                     "flops": _forward_flops(reference, object_sizes, hand_verts, seed),
                     "train": [], "predict": [], "speedup": {}}
    del reference
    loss_cfg = loss_config("paper")
    point = _Point(device, amp, hand_verts, seed, steps, warmup, predict_steps,
                   loss_cfg, peak_flops(device, peak_tflops), mask_left, profile_top, bucket)
    graphs = cuda_graph and device.type == "cuda"
    # (row name, class, compiled: None | "step" | "regions", replay the step from a CUDA graph)
    kinds = [(k, BaselineEgoPHI if k == "baseline" else EgoPHI, c, g) for k, c, g, on in (
        ("batched", None, False, True), ("graphed", None, True, graphs),
        ("compiled", "step", False, compile_model),
        ("regions", "regions", False, compile_regions_too), ("baseline", None, False, baseline))
        if on]
    bar = tqdm(total=len(kinds) * len(object_sizes) * (len(batches) + 1), desc="bench",
               disable=not progress)

    def done(rows: list, row: dict) -> None:
        rows.append(row)
        bar.update()
        if on_row is not None:
            on_row(results)

    for kind, cls, compiled, graphed in kinds:
        model, step_fn, predictor = _build(cls, cfg, initial, device, compiled, compile_mode,
                                           loss_cfg)
        for size in object_sizes:
            flops_fwd, oom = results["flops"][str(size)]["total"], False
            for b in batches:
                row = {"model": kind, "object_verts": size, "batch": b}
                if oom:
                    row["oom"] = True
                else:
                    model.load_state_dict(initial)
                    row.update(point.train(model, size, b, flops_fwd, cuda_graph=graphed,
                                           forward_losses=step_fn))
                    oom = bool(row.get("oom"))
                done(results["train"], row)
            done(results["predict"], {"model": kind, "object_verts": size, "batch": 1,
                                      **point.predict(predictor, size, cuda_graph=graphed)})
            if graphs and compiled:  # the compiled eval forward, graphed
                results["predict"].append({"model": f"{kind}+graphed", "object_verts": size,
                                           "batch": 1,
                                           **point.predict(predictor, size, cuda_graph=True)})
        del model
        if device.type == "cuda":
            torch.cuda.empty_cache()
    bar.close()
    results["speedup"] = _speedups(results["train"])
    return results


def _build(cls, cfg, initial: dict, device, compiled: str | None, compile_mode, loss_cfg):
    """(model, the compiled forward-and-losses or None, the predict module) of one row kind."""
    import torch

    from egophi.learn.model.compile import compile_regions, compile_step
    from egophi.learn.model.losses import compute_losses

    model = cls(cfg)
    model.load_state_dict(initial)
    model.to(device)
    if compiled == "regions":
        compile_regions(model, mode=compile_mode)
    elif compiled == "step":
        return (model, compile_step(model, compute_losses, loss_cfg, mode=compile_mode),
                torch.compile(model, fullgraph=True, dynamic=False, mode=compile_mode))
    return model, None, model


def _forward_flops(model, object_sizes, hand_verts: int, seed: int) -> dict:
    """Object size -> the model's analytic forward FLOPs per sample, per component."""
    from egophi.learn.testing import synthetic_batch

    out = {}
    for size in object_sizes:
        probe = synthetic_batch(1, size, hand_verts, "cpu", seed, targets=False)
        graphs = model.graphs(probe["edges"], {"left": hand_verts, "right": hand_verts,
                                               "object": size})
        out[str(size)] = model.forward_flops({m: g.num_vertices for m, g in graphs.items()},
                                             {m: g.num_edges for m, g in graphs.items()})
    return out


class _Point:
    """Measures one (model, object size, batch) point; out of memory is a result, not an error."""

    def __init__(self, device, amp, hand_verts, seed, steps, warmup, predict_steps, loss_cfg, peak,
                 mask_left: bool = False, profile_top: int = 0, bucket: int = 0):
        self.device, self.amp, self.hand_verts, self.seed = device, amp, hand_verts, seed
        self.steps, self.warmup, self.predict_steps = steps, warmup, predict_steps
        self.loss_cfg, self.peak = loss_cfg, peak
        self.mask_left, self.profile_top, self.bucket = mask_left, profile_top, bucket

    def train(self, model, size: int, batch_size: int, flops_fwd: float,
              cuda_graph: bool = False, forward_losses=None) -> dict:
        """Training throughput (samples/s, TFLOP/s, MFU), or {"oom": True}."""
        import torch

        from egophi.learn.testing import synthetic_batch

        row: dict = {}
        try:
            batch = synthetic_batch(batch_size, size, self.hand_verts, self.device, self.seed)
            if self.mask_left:
                batch["left_valid"][: max(1, batch_size // 2)] = False
            if forward_losses is not None and self.bucket:  # the compiled step, as in fit
                from egophi.learn.data.buckets import pad_batch

                batch = pad_batch(batch, self.bucket)
                row["padded_object_verts"] = batch["bucket"]["object_verts"]
            row.update(time_training(model, batch, self.steps, self.warmup, self.amp, self.loss_cfg,
                                     cuda_graph, forward_losses, self.profile_top))
            achieved = 3 * flops_fwd * row["samples_per_s"]
            row["tflops"] = achieved / 1e12
            row["mfu"] = achieved / self.peak if self.peak else None
        except torch.OutOfMemoryError:
            row["oom"] = True
        except (RuntimeError, torch._dynamo.exc.FailOnRecompileLimitHit) as e:
            if not cuda_graph:  # a capture that fails is a result of that row
                raise
            row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        batch = None
        if self.device.type == "cuda":
            torch.cuda.empty_cache()
        return row

    def predict(self, model, size: int, cuda_graph: bool = False) -> dict:
        """Batch-1 predict latency, or {"oom": True}."""
        import torch

        from egophi.learn.testing import synthetic_batch

        try:
            one = synthetic_batch(1, size, self.hand_verts, self.device, self.seed, targets=False)
            return time_predict(model, one, self.predict_steps, self.amp, cuda_graph)
        except torch.OutOfMemoryError:
            return {"oom": True}
        except (RuntimeError, torch._dynamo.exc.FailOnRecompileLimitHit) as e:
            if not cuda_graph:  # a capture that fails is a result of that row
                raise
            return {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}


def _speedups(rows: list[dict]) -> dict:
    """Object size -> batch -> batched / baseline samples/s (None without a baseline row)."""
    out: dict = {}
    for row in rows:
        if row["model"] != "batched" or "samples_per_s" not in row:
            continue
        base = next((r for r in rows if r["model"] == "baseline"
                     and r["object_verts"] == row["object_verts"] and r["batch"] == row["batch"]),
                    None)
        ratio = (row["samples_per_s"] / base["samples_per_s"]
                 if base and "samples_per_s" in base else None)
        out.setdefault(str(row["object_verts"]), {})[str(row["batch"])] = ratio
    return out


def format_profiles(results: dict) -> str:
    """The `--profile` table: per training row, its top kernels."""
    lines = [f"EgoPHI bench --profile: config={results['config']} "
             f"device={results['device_name']} dtype={results['dtype']}"]
    for row in results["train"]:
        prof = row.get("profile")
        if not prof:
            continue
        lines.append("")
        lines.append(f"{row['model']} object {row['object_verts']} v, batch {row['batch']}: "
                     f"{prof['total_ms']:.1f} ms {prof['unit']} time in {prof['launches']} "
                     f"{'kernels' if prof['unit'] == 'device' else 'operator calls'}; "
                     f"timed step {1e3 * row['step_s']:.1f} ms")
        lines.append(f"  {'share':>6} {'ms':>8} {'calls':>6}  name")
        for k in prof["top"]:
            lines.append(f"  {100 * k['share']:5.1f}% {k['ms']:8.2f} {k['count']:>6}  "
                         f"{k['name'][:120]}")
        for name, count in prof["sdpa_ops"].items():
            lines.append(f"  SDPA {count}x {name}")
    return "\n".join(lines)


def format_table(results: dict) -> str:
    """Human-readable summary of `run_benchmark` results."""
    lines = [f"EgoPHI bench: config={results['config']} device={results['device_name']} "
             f"dtype={results['dtype']} params={results['params'] / 1e6:.1f}M"]
    for size, flops in results["flops"].items():
        parts = ", ".join(f"{k} {v / 1e9:.2f}" for k, v in flops.items() if k != "total")
        lines.append(f"forward GFLOP/sample (object {size} v): {flops['total'] / 1e9:.2f} "
                     f"= {parts}")
    lines.append(f"{'model':<9} {'obj_v':>6} {'batch':>5} {'samples/s':>10} {'TFLOP/s':>8} "
                 f"{'MFU':>6} {'peak GiB':>8} {'speedup':>8} {'setup s':>9}")
    for row in results["train"]:
        head = f"{row['model']:<9} {row['object_verts']:>6} {row['batch']:>5} "
        if row.get("oom") or row.get("error"):
            lines.append(head + ("OOM" if row.get("oom") else row["error"]).rjust(10))
            continue
        mfu = f"{100 * row['mfu']:.1f}%" if row.get("mfu") is not None else "n/a"
        mem = f"{row['peak_mem_gib']:.1f}" if "peak_mem_gib" in row else "n/a"
        speed = results["speedup"].get(str(row["object_verts"]), {}).get(str(row["batch"]))
        speed = f"{speed:.1f}x" if (row["model"] == "batched" and speed) else ""
        first = row.get("compile_s", row.get("capture_s"))
        first = f"{first:.1f}" if first is not None else ""
        lines.append(head + f"{row['samples_per_s']:>10.1f} {row['tflops']:>8.2f} {mfu:>6} "
                     f"{mem:>8} {speed:>8} {first:>9}")
    for row in results["predict"]:
        lat = ("OOM" if row.get("oom") else row["error"] if row.get("error")
               else f"{row['latency_ms']:.1f} ms")
        if "capture_s" in row:
            lat += f" (capture {row['capture_s']:.1f} s, max |dF| from eager {row['max_dev_from_eager']:.2g} N)"
        lines.append(f"predict batch 1: {row['model']:<16} object {row['object_verts']} v: {lat}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from egophi.sim.core.errors import InputError
    from egophi.sim.core.fileio import atomic_path, save_json

    for name in ("steps", "predict_steps"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1")
    if min(args.batch) < 1 or min(args.object_verts) < 8 or args.hand_verts < 8:
        raise InputError("--batch must be >= 1 and vertex counts >= 8")
    if args.profile_top < 1:
        raise InputError("--profile-top must be >= 1")
    if args.bucket < 0:
        raise InputError("--bucket must be >= 0")
    if args.device is not None:
        import torch

        try:
            device = torch.device(args.device)
        except RuntimeError as e:
            raise InputError(f"--device: {e}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available")
    def write(results: dict) -> None:
        if args.out:
            save_json(args.out, json.loads(json.dumps(results, default=str)))

    if args.data is not None:
        if args.workers < 0 or args.data_batches < 1:
            raise InputError("--workers must be >= 0 and --data-batches >= 1")
        import torch

        from egophi.learn.data.dataset import EgoPHIDataset
        from egophi.learn.data.sampling import loader_throughput

        device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        results = loader_throughput(EgoPHIDataset(args.data, "train"), args.batch[0],
                                    args.workers, args.data_batches, device)
        results["dataset"] = str(args.data)
        print(f"loader: {results['samples_per_s']:.1f} samples/s ({args.data}, split train, "
              f"{results['frames']} frames at {results['image_size']} px, batch "
              f"{results['batch']}, {results['workers']} workers, device {results['device']}; "
              f"first batch {results['first_batch_s']:.2f} s)")
        write(results)
        return 0

    results = run_benchmark(args.config, args.batch, args.object_verts, args.hand_verts,
                            args.device, args.dtype, args.steps, args.warmup, args.predict_steps,
                            args.compile, not args.no_baseline, args.peak_tflops, args.seed,
                            args.checkpoint, on_row=write, compile_mode=args.compile_mode,
                            cuda_graph=args.cuda_graph, compile_regions_too=args.compile_regions,
                            mask_left=args.mask_left,
                            profile_top=args.profile_top if args.profile else 0,
                            bucket=args.bucket, selective_recompute=args.selective_recompute)
    print(format_table(results))
    write(results)
    if args.profile:
        with atomic_path(args.profile) as tmp:
            tmp.write_text(format_profiles(results) + "\n")
        print(f"wrote {args.profile}")
    return 0
