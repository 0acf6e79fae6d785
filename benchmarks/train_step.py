"""Benchmark one full SLAM-Former training step, and the trainer's end-to-end throughput.

Part 1, `step`: one three-mode iteration (forward causal -> mixed -> full, the losses, backward,
AdamW step) with the fast attention executors (`attn_impl=auto`: frame-block SDPA on CPU,
FlexAttention on CUDA) against the dense-mask reference (`attn_impl=dense`, what the published
code runs), time and peak memory, at N = 12 and 24 views, both measured in the same run on the
same batch. Ratios are dense / fast (> 1: the fast path is faster or smaller).

Part 2, `throughput` (CPU, tiny): `python -m training.train` on a generated dataset (the demo's,
`outputs/demo/dataset`, by default) with 0 and 1 DataLoader workers: frames/s and the share of
step time spent waiting for data (from the run's metrics.jsonl), ratio against 0 workers.

    .venv/bin/python benchmarks/train_step.py                                   # CPU: small, both parts
    .venv/bin/python benchmarks/train_step.py device=cuda size=large height=392 width=518 \\
        dtype=bf16 parts=[step]                                                 # GPU: large, bf16

Results: benchmarks/results/train_step.json (one entry per device/size/dtype, updated in place)
and benchmarks/results/train_step.md. CPU time is process CPU time with one torch thread (other
load on the machine does not enter); CPU peak memory is the RSS high-water-mark growth over one
step in a fresh worker process (see benchmarks/attention.py); CUDA: wall time and
max_memory_allocated.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from attention import _peak_rss_mb, _reset_peak_rss  # noqa: E402
from slamformer.core.config import load_config  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.train_step")


@dataclass
class TrainStepBenchConfig:
    parts: list[str] = field(default_factory=lambda: ["step", "throughput"])
    device: str = "cpu"
    size: str = "small"
    height: int = 112
    width: int = 140
    frames: list[int] = field(default_factory=lambda: [12, 24])
    dtype: str = "fp32"               # fp32 | bf16 (autocast; heads and loss stay fp32)
    grad_checkpointing: bool = False
    repeats: int = 2
    threads: int = 1
    # throughput part
    dataset: str = "outputs/demo/dataset"
    throughput_steps: int = 30
    throughput_resolution: list[int] = field(default_factory=lambda: [112, 84])
    throughput_views: int = 6
    out: str = "benchmarks/results/train_step.json"


class StepCase:
    """Model, optimiser and one synthetic batch with exact geometry (plane-free random depth,
    poses near the identity), for N views at (height, width)."""

    def __init__(self, cfg: TrainStepBenchConfig, frames: int, impl: str) -> None:
        import torch

        from slamformer.geometry import make_intrinsics, transform_points, unproject_depth
        from slamformer.model import SLAMFormer
        from training.step import ThreeModeStep, param_groups

        torch.manual_seed(0)
        self.dev = torch.device(cfg.device)
        self.dtype = torch.bfloat16 if cfg.dtype == "bf16" else None
        model = SLAMFormer(cfg.size, attn_impl=impl).to(self.dev)
        model.freeze()
        if cfg.grad_checkpointing:
            model.set_grad_checkpointing()
        self.model = model
        self.step_module = ThreeModeStep(model)
        self.optimizer = torch.optim.AdamW(param_groups(model, 0.05), lr=1e-5, betas=(0.9, 0.95))
        H, W = cfg.height, cfg.width
        g = torch.Generator().manual_seed(1)
        depth = 1.0 + 2.0 * torch.rand(1, frames, H, W, generator=g)
        K = make_intrinsics(0.8 * W, 0.8 * W, (W - 1) / 2, (H - 1) / 2, dtype=torch.float32).expand(1, frames, 3, 3)
        cam2world = torch.eye(4).repeat(1, frames, 1, 1)
        cam2world[..., :3, 3] = 0.05 * torch.arange(frames, dtype=torch.float32)[None, :, None]
        local = unproject_depth(depth, K)
        self.batch = {"images": torch.rand(1, frames, 3, H, W, generator=g), "depth": depth,
                      "valid": torch.ones(1, frames, H, W, dtype=torch.bool), "K": K.contiguous(),
                      "cam2world": cam2world, "local_points": local,
                      "world_points": transform_points(cam2world, local)}
        self.batch = {k: v.to(self.dev) for k, v in self.batch.items()}

    def run(self) -> None:
        import torch

        from training.losses import three_mode_loss

        with torch.autocast(self.dev.type, dtype=self.dtype or torch.float32, enabled=self.dtype is not None):
            outputs = self.step_module(self.batch["images"])
        outputs = {m: {k: v.float() for k, v in o.items() if k != "map_tokens"} for m, o in outputs.items()}
        total, _ = three_mode_loss(outputs, self.batch)
        total.backward()
        torch.nn.utils.clip_grad_norm_([p for p in self.model.parameters() if p.requires_grad], 1.0)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.dev.type == "cuda":
            torch.cuda.synchronize()


def time_step(cfg: TrainStepBenchConfig, frames: int, impl: str) -> dict:
    import torch

    torch.set_num_threads(cfg.threads)
    case = StepCase(cfg, frames, impl)
    case.run()  # warm-up (and FlexAttention compilation on CUDA)
    wall, cpu = [], []
    for _ in range(cfg.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        case.run()
        wall.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return {"wall_ms_min": round(min(wall), 1), "wall_ms_median": round(statistics.median(wall), 1),
            "cpu_ms_min": round(min(cpu), 1), "impl": case.model.config.attn_impl}


def peak_memory_here(cfg: TrainStepBenchConfig, frames: int, impl: str) -> float:
    import torch

    if cfg.device != "cpu":
        case = StepCase(cfg, frames, impl)
        case.run()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        case.run()
        return (torch.cuda.max_memory_allocated() - base) / 2 ** 20
    torch.set_num_threads(cfg.threads)
    case = StepCase(cfg, frames, impl)
    case.run()  # optimizer state and allocator pools exist before the measured step
    before = _reset_peak_rss()
    case.run()
    return _peak_rss_mb() - before


def peak_memory(cfg: TrainStepBenchConfig, frames: int, impl: str) -> float:
    if cfg.device != "cpu":
        return peak_memory_here(cfg, frames, impl)
    spec = json.dumps({"cfg": asdict(cfg), "frames": frames, "impl": impl})
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS=str(cfg.threads), MALLOC_MMAP_THRESHOLD_="65536")
    proc = subprocess.run([sys.executable, __file__, "--worker", spec], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed for N={frames} {impl}:\n{proc.stderr[-2000:]}")
    return float(proc.stdout.strip().splitlines()[-1])


def step_part(cfg: TrainStepBenchConfig) -> list[dict]:
    rows = []
    for n in cfg.frames:
        t = {impl: time_step(cfg, n, impl) for impl in ("auto", "dense")}
        mem = {impl: round(peak_memory(cfg, n, impl), 1) for impl in ("auto", "dense")}
        key = "cpu_ms_min" if cfg.device == "cpu" else "wall_ms_min"
        fast, dense = t["auto"], t["dense"]
        row = {"frames": n, "fast_ms": fast[key], "dense_ms": dense[key],
               "fast_wall_ms_median": fast["wall_ms_median"], "dense_wall_ms_median": dense["wall_ms_median"],
               "time_dense_over_fast": round(dense[key] / fast[key], 2), "fast_mb": mem["auto"], "dense_mb": mem["dense"],
               "mem_fast_over_dense": round(mem["auto"] / max(mem["dense"], 1e-3), 2)}
        log.info("N=%d fast %.0f ms %.0f MB | dense %.0f ms %.0f MB", n, row["fast_ms"], row["fast_mb"],
                 row["dense_ms"], row["dense_mb"])
        rows.append(row)
    return rows


def throughput_part(cfg: TrainStepBenchConfig) -> list[dict]:
    from training.curves import read_metrics

    dataset = ROOT / cfg.dataset if not Path(cfg.dataset).is_absolute() else Path(cfg.dataset)
    if not (dataset / "manifest.json").is_file():
        raise SystemExit(f"throughput: no dataset at {dataset} (run `make demo` first, or set dataset=...)")
    W, H = cfg.throughput_resolution
    rows = []
    for workers in (0, 1):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "training.train", "--config", str(ROOT / "configs/train/tiny.yaml"), "--quiet",
                   f"out={tmp}/run", f"data.sources.0.paths=[{dataset}]", "val.sources=[]", "eval_every=0",
                   f"max_steps={cfg.throughput_steps}", f"save_every={cfg.throughput_steps}", f"num_workers={workers}",
                   f"data.buckets.resolutions=[[{W},{H}]]", "data.buckets.weights=[1.0]",
                   f"data.sources.0.num_views={cfg.throughput_views}", "logging.log_every=5", "logging.tensorboard=false"]
            env = dict(os.environ, OMP_NUM_THREADS=str(cfg.threads), OPENBLAS_NUM_THREADS="1")
            proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"training run failed:\n{proc.stderr[-2000:]}")
            records = [r for r in read_metrics(Path(tmp) / "run" / "metrics.jsonl") if r["kind"] == "train"][1:]
        rows.append({"num_workers": workers,
                     "frames_per_s": round(statistics.median(r["frames_per_s"] for r in records), 2),
                     "data_wait_share": round(statistics.median(r["data_wait_share"] for r in records), 3)})
        log.info("workers=%d: %.2f frames/s, waiting on data %.1f %% of the time", workers, rows[-1]["frames_per_s"],
                 100 * rows[-1]["data_wait_share"])
    base = rows[0]["frames_per_s"]
    for r in rows:
        r["frames_per_s_over_0_workers"] = round(r["frames_per_s"] / base, 2)
    return rows


def render_markdown(runs: dict) -> str:
    lines = ["# Training step: fast attention vs dense-mask reference; trainer throughput", "",
             "Written by `benchmarks/train_step.py`. Step: one three-mode iteration (forward causal -> mixed -> full, "
             "losses, backward, AdamW) on one synthetic sequence; time ratio dense / fast (> 1: fast is faster), memory "
             "ratio fast / dense (< 1: fast is smaller). CPU times are process CPU time with one torch thread; CPU "
             "memory is the RSS high-water-mark growth over one step in a fresh process. Throughput: the trainer "
             "(`python -m training.train`, tiny) on the demo's generated dataset, medians over its log windows.", ""]
    if not any(k.startswith("cuda") for k in runs):
        lines += ["No CUDA run is recorded yet (no GPU was available). On a GPU run "
                  "`benchmarks/train_step.py device=cuda size=large height=392 width=518 dtype=bf16 parts=[step]`; "
                  "targets: time ratio >= 2 and memory ratio <= 0.6 at N = 24, and large x 12 views x 518x392 fits "
                  "one 80 GB GPU.", ""]
    for key, run in runs.items():
        c = run["config"]
        lines += [f"## {key}", "", f"{run['environment']['device_name']}, torch {run['environment']['torch']}, "
                  f"{c['threads']} thread(s), measured {run['measured_at']} (load average "
                  f"{', '.join(f'{x:.1f}' for x in run['load_average'])}).", ""]
        if run.get("step"):
            lines += [f"Step at `{c['size']}`, {c['width']}x{c['height']}, {c['dtype']}:", "",
                      "| N | fast ms | dense ms | time dense/fast | fast MB | dense MB | memory fast/dense |",
                      "|---|---|---|---|---|---|---|"]
            lines += [f"| {r['frames']} | {r['fast_ms']} | {r['dense_ms']} | {r['time_dense_over_fast']} | {r['fast_mb']} | "
                      f"{r['dense_mb']} | {r['mem_fast_over_dense']} |" for r in run["step"]]
            lines.append("")
        if run.get("throughput"):
            W, H = c["throughput_resolution"]
            lines += [f"Trainer throughput, tiny, {W}x{H}, {c['throughput_views']} views, {c['throughput_steps']} steps:",
                      "", "| DataLoader workers | frames/s | share of time waiting for data | frames/s vs 0 workers |",
                      "|---|---|---|---|"]
            lines += [f"| {r['num_workers']} | {r['frames_per_s']} | {100 * r['data_wait_share']:.1f} % | "
                      f"{r['frames_per_s_over_0_workers']} |" for r in run["throughput"]]
            lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", help="optional YAML with TrainStepBenchConfig keys")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    add_logging_args(parser)
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. device=cuda size=large")
    args = parser.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        print(peak_memory_here(TrainStepBenchConfig(**spec["cfg"]), spec["frames"], spec["impl"]))
        return
    setup_logging(args.quiet, args.verbose)
    cfg = load_config(TrainStepBenchConfig, args.config, args.overrides)
    import torch

    result = {"config": asdict(cfg), "measured_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "load_average": os.getloadavg(),
              "environment": {"torch": torch.__version__, "python": platform.python_version(),
                              "device_name": torch.cuda.get_device_name(0) if cfg.device.startswith("cuda") else
                              f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"}}
    if "step" in cfg.parts:
        result["step"] = step_part(cfg)
    if "throughput" in cfg.parts:
        result["throughput"] = throughput_part(cfg)
    out = ROOT / cfg.out if not Path(cfg.out).is_absolute() else Path(cfg.out)
    runs = json.loads(out.read_text())["runs"] if out.is_file() else {}
    key = f"{cfg.device.split(':')[0]}-{cfg.size}-{cfg.width}x{cfg.height}-{cfg.dtype}"
    runs[key] = {**runs.get(key, {}), **result}
    atomic_write_json(out, {"runs": runs})
    atomic_write_text(out.with_suffix(".md"), render_markdown(runs))
    for r in result.get("step", []):
        print(f"step N={r['frames']}: time dense/fast {r['time_dense_over_fast']}, memory fast/dense {r['mem_fast_over_dense']}")
    for r in result.get("throughput", []):
        print(f"throughput workers={r['num_workers']}: {r['frames_per_s']} frames/s, waiting {100 * r['data_wait_share']:.1f} %")
    log.info("wrote %s and %s", out, out.with_suffix(".md"))


if __name__ == "__main__":
    main()
