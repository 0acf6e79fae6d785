"""Benchmark the streaming SLAM runner against the number of keyframes, per KV-pruning schedule.

Every frame is a keyframe (`keyframe.mode=all`), so the keyframe count is exact; the
keyframe test's pair pass is timed separately per frame (`detect_ms`), since its cost does
not depend on the map. For each schedule (none, constant 0.5, log, sqrt) one run streams
`keyframes` frames with the backend every `backend_every` keyframes and records each
frontend step's latency, each backend pass's latency, the cache size and the peak memory.
Ratios are against the `none` run measured in the same invocation on the same input.

    .venv/bin/python benchmarks/slam.py                                    # CPU: small, 112 px, 120 keyframes
    .venv/bin/python benchmarks/slam.py device=cuda size=large width=518 keyframes=400 dtype=bfloat16

On CPU the schedules run interleaved in one process (frame i goes to every schedule's run
before frame i+1), so the load of a shared machine hits all of them alike; memory is then the
KV cache size per schedule. On CUDA each schedule runs in a fresh worker process with its own
torch.cuda.max_memory_allocated. Writes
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
    # auto: on CPU feed each frame to every schedule's run in turn in one process, so the load
    # of a shared machine hits all schedules alike; on CUDA run them one after another, each in
    # a fresh process (clean peak-memory counters).
    interleave: str = "auto"
    seed: int = 0
    out: str = "benchmarks/results/slam.json"


def _frames(cfg: SlamBenchConfig):
    import numpy as np
    rng = np.random.default_rng(cfg.seed)
    H = int(round(cfg.width * 3 / 4))
    return [rng.integers(0, 256, (H, cfg.width, 3), dtype=np.uint8) for _ in range(cfg.keyframes)]


def _rss_hwm_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _setup(cfg: SlamBenchConfig):
    import torch
    from slamformer.model import SLAMFormer
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    return SLAMFormer(cfg.size).eval().to(device), device


def _slam(model, cfg: SlamBenchConfig, schedule: str):
    from slamformer.slam import SLAM, SLAMConfig
    scfg = SLAMConfig(image_width=cfg.width, device=cfg.device, dtype=cfg.dtype)
    scfg.keyframe.mode = "all"
    scfg.backend.every = cfg.backend_every
    scfg.pruning.schedule, scfg.pruning.gamma, scfg.pruning.pool_frames = schedule, cfg.gamma, cfg.pool_frames
    return SLAM(model, scfg)


def _warm_up(model, cfg, frames) -> None:
    warm = _slam(model, cfg, "constant")
    for f in frames[:3]:
        warm.add_frame(f)
    warm.finish()


def _detect_ms(model, slam, cfg, frame) -> float:
    """The keyframe test's pair pass (per input frame; independent of the map)."""
    import torch
    from slamformer.slam import passes
    from slamformer.slam.images import preprocess
    pair = torch.stack([preprocess(frame, cfg.width, model.config.patch_size)] * 2)[None].to(slam.device)
    times = []
    with torch.inference_mode(), slam._context():
        for _ in range(cfg.detect_repeats):
            slam._sync()
            t = time.perf_counter()
            passes.pair_camera_poses(model, pair)
            slam._sync()
            times.append(time.perf_counter() - t)
    return 1000 * min(times)


def _record(slam, res, schedule: str, wall: float, detect_ms: float, peak: int | None, peak_kind: str) -> dict:
    st = res.stats
    cache = slam.cache
    kv_bytes = sum(t.numel() * t.element_size() for t in cache.keys + cache.values)
    return {"schedule": schedule, "frames": st["frames"], "keyframes": st["keyframes"], "wall_s": wall,
            "fps": st["fps"], "seconds": st["seconds"],
            # entry 0 is the 2-frame initialisation (at keyframe 2), then one per frontend step
            "frontend": [{"keyframes": i + 2, "ms": 1000 * t} for i, t in enumerate(slam.frontend_latency)],
            "backend": [{"keyframes": n, "ms": 1000 * t} for n, t in zip(slam.backend_keyframes, slam.backend_latency)],
            "cache_tokens": [{"keyframes": n, "tokens": t} for n, t in slam.cache_tokens],
            "cache_tokens_end": st["cache_tokens"], "kv_cache_bytes_end": int(kv_bytes),
            "tokens_per_frame": slam.model.tokens_per_frame(res.image_size), "image_size": list(res.image_size),
            "detect_ms": detect_ms, "peak_memory_bytes": peak, "peak_memory_kind": peak_kind}


def run_schedule(cfg: SlamBenchConfig, schedule: str) -> dict:
    """One schedule's run on its own (a worker process): peak memory is this run's."""
    import torch
    model, device = _setup(cfg)
    frames = _frames(cfg)
    _warm_up(model, cfg, frames)
    slam = _slam(model, cfg, schedule)
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = _rss_hwm_bytes()
    t0 = time.perf_counter()
    for f in frames:
        slam.add_frame(f)
    res = slam.finish()
    wall = time.perf_counter() - t0
    cuda = device.type == "cuda"
    peak = torch.cuda.max_memory_allocated() if cuda else _rss_hwm_bytes() - rss0
    return _record(slam, res, schedule, wall, _detect_ms(model, slam, cfg, frames[0]), int(peak),
                   "cuda_allocated" if cuda else "cpu_rss_growth")


def run_interleaved(cfg: SlamBenchConfig) -> dict:
    """All schedules in one process, each frame fed to every run in turn."""
    model, _ = _setup(cfg)
    frames = _frames(cfg)
    _warm_up(model, cfg, frames)
    slams = {s: _slam(model, cfg, s) for s in cfg.schedules}
    wall = dict.fromkeys(slams, 0.0)
    for f in frames:
        for s, slam in slams.items():
            t = time.perf_counter()
            slam.add_frame(f)
            wall[s] += time.perf_counter() - t
    out = {}
    for s, slam in slams.items():
        t = time.perf_counter()
        res = slam.finish()
        wall[s] += time.perf_counter() - t
        out[s] = _record(slam, res, s, wall[s], _detect_ms(model, slam, cfg, frames[0]), None, "not measured (interleaved)")
    return out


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
                  "kv_cache_bytes_end": r["kv_cache_bytes_end"], "cache_tokens_end": r["cache_tokens_end"], "at": rows}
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
             "Peak memory: CUDA max allocated per schedule (each run in its own process); on CPU the schedules run "
             "interleaved frame by frame in one process (so a shared machine's load hits all alike) and only the "
             "KV cache size (exact, from the tensors) is given per schedule.", ""]
    if not any(k.startswith("cuda") for k in results):
        lines += ["The GPU run (`device=cuda size=large width=518 keyframes=400 dtype=bfloat16`, the issue's "
                  "30 FPS target on an H100) has not been measured: no GPU was available when these results "
                  "were written.", ""]
    for key, e in results.items():
        c = e["config"]
        lines += [f"## {key}", "", f"{e['device_name']}, {c['dtype']}, {c['keyframes']} keyframes, threads {c['threads']}, "
                  f"image {e['runs']['none']['image_size'][1]}x{e['runs']['none']['image_size'][0]}, "
                  f"keyframe test {e['runs']['none']['detect_ms']:.1f} ms/frame. {e.get('note', '')}", "",
                  "| schedule | FPS | FPS ratio | cache tokens at end | KV cache at end (MB) | peak memory (MB) |",
                  "|---|---|---|---|---|---|"]
        for s, v in e["summary"].items():
            peak = "-" if v["peak_memory_bytes"] is None else f"{v['peak_memory_bytes'] / 2**20:.0f}"
            lines.append(f"| {s} | {v['fps']:.2f} | {v['fps_ratio']:.2f} | {v['cache_tokens_end']} | "
                         f"{v['kv_cache_bytes_end'] / 2**20:.1f} | {peak} |")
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
    interleave = cfg.interleave == "true" or (cfg.interleave == "auto" and not cfg.device.startswith("cuda"))
    if interleave:
        log.info("schedules %s interleaved: %d keyframes, %s %s at %d px", cfg.schedules, cfg.keyframes, cfg.device,
                 cfg.size, cfg.width)
        runs = run_interleaved(cfg)
    else:
        runs = {}
        ctx = mp.get_context("spawn")
        for s in cfg.schedules:
            log.info("schedule %s: %d keyframes, %s %s at %d px", s, cfg.keyframes, cfg.device, cfg.size, cfg.width)
            with ctx.Pool(1) as pool:
                runs[s] = pool.map(_worker, [(cfg, s)])[0]
    for s, r in runs.items():
        log.info("  %s: %.2f FPS, last backend %.0f ms, cache %d tokens", s, r["fps"], r["backend"][-1]["ms"],
                 r["cache_tokens_end"])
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
