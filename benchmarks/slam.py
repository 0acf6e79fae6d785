"""Benchmark the streaming SLAM runner against the number of keyframes, per KV-pruning schedule.

Every frame is a keyframe (`keyframe.mode=all`), so the keyframe count is exact; the
keyframe test's pair pass is timed separately per frame (`detect_ms`), since its cost does
not depend on the map. For each schedule (none, constant 0.5, log, sqrt) one run streams
`keyframes` frames with the backend every `backend_every` keyframes and records each
frontend step's latency, each backend pass's latency, the cache size and the peak memory.
Ratios are against the `none` run measured in the same invocation on the same input.

    .venv/bin/python benchmarks/slam.py                                    # CPU: small, 112 px, 120 keyframes
    .venv/bin/python benchmarks/slam.py device=cuda size=large width=518 keyframes=400 dtype=bfloat16

Each schedule runs in a fresh worker process (CPU peak memory = growth of the worker's RSS
high-water mark over the run; CUDA: torch.cuda.max_memory_allocated). Writes
benchmarks/results/slam.json (entries keyed by device/size/width, updated in place),
slam.md and slam_<device>_<size>.png.
"""
from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import platform
import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slamformer.core.config import load_config  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.slam")


@dataclass
class SlamBenchConfig:
    device: str = "cpu"
    size: str = "small"
    width: int = 112                  # input 4:3, so height = 3/4 width rounded to the patch
    keyframes: int = 120               # CPU default; the GPU run uses 400
    backend_every: int = 10
    schedules: list[str] = field(default_factory=lambda: ["none", "constant", "log", "sqrt"])
    gamma: float = 0.5
    pool_frames: int = 10
    dtype: str = "float32"
    threads: int = 1                  # CPU threads (1: timings immune to other load on a shared machine)
    detect_repeats: int = 5
    seed: int = 0
    out: str = "benchmarks/results/slam.json"


def _frames(cfg: SlamBenchConfig):
    import numpy as np
    rng = np.random.default_rng(cfg.seed)
    H = int(round(cfg.width * 3 / 4))
    return [rng.integers(0, 256, (H, cfg.width, 3), dtype=np.uint8) for _ in range(cfg.keyframes)]


def _rss_hwm_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run_schedule(cfg: SlamBenchConfig, schedule: str) -> dict:
    """One SLAM run (in a worker process): latencies per keyframe and per backend pass."""
    import torch
    from slamformer.model import SLAMFormer
    from slamformer.slam import SLAM, SLAMConfig
    from slamformer.slam import passes
    from slamformer.slam.images import preprocess

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    model = SLAMFormer(cfg.size).eval().to(device)
    frames = _frames(cfg)
    scfg = SLAMConfig(image_width=cfg.width, device=cfg.device, dtype=cfg.dtype)
    scfg.keyframe.mode = "all"
    scfg.backend.every = cfg.backend_every
    scfg.pruning.schedule, scfg.pruning.gamma, scfg.pruning.pool_frames = schedule, cfg.gamma, cfg.pool_frames
    slam = SLAM(model, scfg)
    # warm-up (allocator, kernels) on a throwaway run
    warm = SLAM(model, scfg)
    for f in frames[:3]:
        warm.add_frame(f)
    warm.finish()
    del warm
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = _rss_hwm_bytes()
    t0 = time.perf_counter()
    for f in frames:
        slam.add_frame(f)
    res = slam.finish()
    wall = time.perf_counter() - t0
    # keyframe test cost per frame: the 2-frame pass, independent of the map
    pair = torch.stack([preprocess(frames[0], cfg.width, model.config.patch_size)] * 2)[None].to(device)
    detect = []
    with torch.inference_mode(), slam._context():
        for _ in range(cfg.detect_repeats):
            slam._sync()
            t = time.perf_counter()
            passes.pair_camera_poses(model, pair)
            slam._sync()
            detect.append(time.perf_counter() - t)
    st = res.stats
    # frontend latency per keyframe: entry 0 is the 2-frame init (keyframe 2), then one per step
    frontend = [{"keyframes": i + 2, "ms": 1000 * s} for i, s in enumerate(slam.frontend_latency)]
    backend = [{"keyframes": n, "ms": 1000 * s} for n, s in zip(slam.backend_keyframes, slam.backend_latency)]
    peak = (torch.cuda.max_memory_allocated() if device.type == "cuda" else _rss_hwm_bytes() - rss0)
    return {"schedule": schedule, "frames": st["frames"], "keyframes": st["keyframes"], "wall_s": wall,
            "fps": st["fps"], "seconds": st["seconds"], "frontend": frontend, "backend": backend,
            "cache_tokens": [{"keyframes": n, "tokens": t} for n, t in slam.cache_tokens],
            "cache_tokens_end": st["cache_tokens"], "tokens_per_frame": model.tokens_per_frame(res.image_size),
            "image_size": list(res.image_size), "detect_ms": 1000 * min(detect),
            "peak_memory_bytes": int(peak), "peak_memory_kind": "cuda_allocated" if device.type == "cuda" else "cpu_rss_growth"}


def _worker(args):
    cfg, schedule = args
    return run_schedule(cfg, schedule)


def _ms_at(series: list[dict], n: int) -> float | None:
    for e in series:
        if e["keyframes"] == n:
            return e["ms"]
    return None


def summarise(runs: dict) -> dict:
    """Ratios against the none run at the same keyframe counts."""
    base = runs["none"]
    marks = sorted({e["keyframes"] for e in base["backend"]})
    checkpoints = [n for n in marks if n in (25, 50, 100, 200, 400) or n == marks[-1]]
    out = {}
    for s, r in runs.items():
        rows = []
        for n in checkpoints:
            b, b0 = _ms_at(r["backend"], n), _ms_at(base["backend"], n)
            f, f0 = _ms_at(r["frontend"], n), _ms_at(base["frontend"], n)
            rows.append({"keyframes": n, "backend_ms": b, "backend_speedup": (b0 / b if b and b0 else None),
                         "frontend_ms": f, "frontend_speedup": (f0 / f if f and f0 else None)})
        out[s] = {"fps": r["fps"], "fps_ratio": r["fps"] / base["fps"], "peak_memory_bytes": r["peak_memory_bytes"],
                  "cache_tokens_end": r["cache_tokens_end"], "at": rows}
    return out


def plot(entry: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for s, r in entry["runs"].items():
        fx = [e["keyframes"] for e in r["frontend"]]
        axes[0].plot(fx, [e["ms"] for e in r["frontend"]], label=s, lw=0.8)
        axes[1].plot([e["keyframes"] for e in r["backend"]], [e["ms"] for e in r["backend"]], "o-", label=s, ms=3)
        axes[2].plot([e["keyframes"] for e in r["cache_tokens"]], [e["tokens"] for e in r["cache_tokens"]], label=s, lw=0.8)
    c = entry["config"]
    axes[0].set(title="frontend step latency", xlabel="keyframes", ylabel="ms")
    axes[1].set(title=f"backend pass latency (every {c['backend_every']})", xlabel="keyframes", ylabel="ms")
    axes[2].set(title="cached tokens (all global blocks share it)", xlabel="keyframes", ylabel="tokens")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(f"SLAM runner, {c['size']} at {entry['runs']['none']['image_size'][1]}x{entry['runs']['none']['image_size'][0]}, "
                 f"{entry['device_name']}, {c['dtype']}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_md(results: dict) -> str:
    lines = ["# SLAM runner benchmark (`benchmarks/slam.py`)", "",
             "Every frame a keyframe; the backend every T keyframes; latencies per frontend step and per backend "
             "pass; speedups against the `none` schedule of the same run at the same keyframe count. "
             "Peak memory: CUDA max allocated, or the CPU worker's RSS growth.", ""]
    if not any(k.startswith("cuda") for k in results):
        lines += ["The GPU run (`device=cuda size=large width=518 keyframes=400 dtype=bfloat16`, the issue's "
                  "30 FPS target on an H100) has not been measured: no GPU was available when these results "
                  "were written.", ""]
    for key, e in results.items():
        c = e["config"]
        lines += [f"## {key}", "", f"{e['device_name']}, {c['dtype']}, {c['keyframes']} keyframes, threads {c['threads']}, "
                  f"image {e['runs']['none']['image_size'][1]}x{e['runs']['none']['image_size'][0]}, "
                  f"keyframe test {e['runs']['none']['detect_ms']:.1f} ms/frame. {e.get('note', '')}", "",
                  "| schedule | FPS | FPS ratio | cache tokens at end | peak memory (MB) |", "|---|---|---|---|---|"]
        for s, v in e["summary"].items():
            lines.append(f"| {s} | {v['fps']:.2f} | {v['fps_ratio']:.2f} | {v['cache_tokens_end']} | {v['peak_memory_bytes'] / 2**20:.0f} |")
        lines += ["", "| schedule | keyframes | backend ms | backend speedup | frontend ms | frontend speedup |",
                  "|---|---|---|---|---|---|"]
        f = lambda x, p=".1f": "-" if x is None else format(x, p)  # noqa: E731
        for s, v in e["summary"].items():
            for row in v["at"]:
                lines.append(f"| {s} | {row['keyframes']} | {f(row['backend_ms'])} | {f(row['backend_speedup'], '.2f')} | "
                             f"{f(row['frontend_ms'])} | {f(row['frontend_speedup'], '.2f')} |")
        lines.append("")
        lines.append(f"![plot]({Path(e['plot']).name})")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="*")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    cfg = load_config(SlamBenchConfig, None, args.overrides)
    if "none" not in cfg.schedules:
        cfg.schedules = ["none", *cfg.schedules]  # the baseline of every ratio
    import torch
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        log.error("device %s asked for, but CUDA is not available", cfg.device)
        return 2
    runs = {}
    ctx = mp.get_context("spawn")
    for s in cfg.schedules:
        log.info("schedule %s: %d keyframes, %s %s at %d px", s, cfg.keyframes, cfg.device, cfg.size, cfg.width)
        with ctx.Pool(1) as pool:
            runs[s] = pool.map(_worker, [(cfg, s)])[0]
        log.info("  %s: %.2f FPS, last backend %.0f ms, cache %d tokens", s, runs[s]["fps"],
                 runs[s]["backend"][-1]["ms"], runs[s]["cache_tokens_end"])
    device_name = torch.cuda.get_device_name(0) if cfg.device.startswith("cuda") else (platform.processor() or platform.machine())
    key = f"{cfg.device.split(':')[0]}/{cfg.size}/{cfg.width}px"
    out = ROOT / cfg.out
    plot_path = out.with_name(f"slam_{cfg.device.split(':')[0]}_{cfg.size}.png")
    entry = {"config": asdict(cfg), "device_name": device_name, "torch": torch.__version__,
             "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
             "runs": runs, "summary": summarise(runs), "plot": plot_path.name}
    results = json.loads(out.read_text()) if out.exists() else {}
    results[key] = entry
    atomic_write_json(out, results)
    plot(entry, plot_path)
    atomic_write_text(out.with_suffix(".md"), render_md(results))
    for s, v in entry["summary"].items():
        last = v["at"][-1]
        print(f"{s:9s} FPS {v['fps']:7.2f} (x{v['fps_ratio']:.2f})  backend@{last['keyframes']} {last['backend_ms']:.0f} ms "
              f"(x{(last['backend_speedup'] or 0):.2f})  cache {v['cache_tokens_end']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
