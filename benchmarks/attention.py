"""Benchmark the global-attention executors of the three SLAM-Former modes.

For each mode (causal, mixed, full) and sequence length N, the fast executor (frame-block
SDPA on CPU, FlexAttention on CUDA: `attn_impl="auto"`) and the dense-mask reference
(`attn_impl="dense"`, a boolean (N*P)^2 mask) are timed in the same run, with their peak
memory, and reported as dense/fast ratios. Scope "decoder" times the 36-block (or sized)
backbone where the masks live; "model" the whole forward (encoder + decoder + heads).

    .venv/bin/python benchmarks/attention.py                       # CPU, small, fp32, forward
    .venv/bin/python benchmarks/attention.py device=cuda size=large height=392 width=518 \
        dtype=bf16 backward=true                                   # GPU: large at 518x392

Results go to benchmarks/results/attention.json (one entry per device/size/dtype/pass,
updated in place) and a rendered benchmarks/results/attention.md.
CPU peak memory is the growth of the RSS high-water mark (VmHWM, reset through
/proc/self/clear_refs) over one call in a fresh worker process, since torch's CPU allocator has
no peak counter; CUDA peak is torch.cuda.max_memory_allocated over one call.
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
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slamformer.core.config import load_config  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, progress, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.attention")


@dataclass
class AttentionBenchConfig:
    device: str = "cpu"
    size: str = "small"
    height: int = 140
    width: int = 140
    frames: list[int] = field(default_factory=lambda: [8, 16, 32])
    modes: list[str] = field(default_factory=lambda: ["causal", "mixed", "full"])
    dtype: str = "fp32"          # fp32 | bf16 (autocast)
    backward: bool = False       # time forward + backward
    grad_checkpointing: bool = False  # recompute decoder/head activations in backward
    scope: str = "decoder"       # decoder | model
    repeats: int = 5
    threads: int = 1             # CPU threads for torch (1: CPU time is immune to other load)
    out: str = "benchmarks/results/attention.json"


def _build(cfg: AttentionBenchConfig):
    import torch
    from slamformer.model import SLAMFormer
    torch.manual_seed(0)
    model = SLAMFormer(cfg.size).to(cfg.device)
    model.train(cfg.backward)
    model.set_grad_checkpointing(decoder=cfg.grad_checkpointing, heads=cfg.grad_checkpointing)
    return model


class Case:
    """One (mode, N) workload with a callable per executor; inputs and weights fixed by seed."""

    def __init__(self, cfg: AttentionBenchConfig, mode: str, frames: int) -> None:
        import torch
        torch.set_num_threads(cfg.threads)
        self.cfg, self.mode, self.frames = cfg, mode, frames
        self.dev = torch.device(cfg.device)
        self.model = _build(cfg)
        if cfg.backward:
            self.model.freeze()  # as in training: the encoder is frozen
        H, W = cfg.height, cfg.width
        self.P = self.model.tokens_per_frame((H, W))
        C = self.model.config.dim
        g = torch.Generator(device="cpu").manual_seed(1)
        self.images = torch.rand(1, frames, 3, H, W, generator=g).to(self.dev)
        self.tokens = torch.randn(1, frames, self.P, C, generator=g).to(self.dev)
        self.map_tokens = torch.randn(1, frames, self.P, 2 * C, generator=g).to(self.dev)
        self.rope = self.model.rope_tables((H, W), self.dev)

    def resolve(self, impl: str) -> str:
        from slamformer.masks import resolve_impl
        return resolve_impl(impl, self.dev)

    def run(self, impl: str) -> None:
        import torch
        from slamformer.masks import FrameMask
        cfg, impl = self.cfg, self.resolve(impl)
        self.model.zero_grad(set_to_none=True)
        autocast = torch.autocast(self.dev.type, dtype=torch.bfloat16, enabled=cfg.dtype == "bf16")
        with torch.set_grad_enabled(cfg.backward), autocast:
            if cfg.scope == "decoder":
                x = self.tokens.detach().requires_grad_(cfg.backward)
                mask = FrameMask(self.mode, self.frames, self.P, self.frames // 2, impl)
                out = self.model.decoder(x, self.rope, mask)
            else:
                out = self.model(self.images, mode=self.mode, map_tokens=self.map_tokens,
                                 image_size=(cfg.height, cfg.width), attn_impl=impl)["map_tokens"]
        if cfg.backward:
            out.float().square().mean().backward()
        if self.dev.type == "cuda":
            torch.cuda.synchronize()


def time_pair(cfg: AttentionBenchConfig, mode: str, frames: int) -> dict:
    """Fast and dense timed in one process, interleaved call by call so that load from other
    processes hits both alike; the first round is warm-up (and compilation on CUDA)."""
    case = Case(cfg, mode, frames)
    wall = {"auto": [], "dense": []}
    cpu = {"auto": [], "dense": []}
    for round_ in range(cfg.repeats + 1):
        # Alternate the order each round so neither executor always runs on a warmer cache.
        for impl in (("auto", "dense") if round_ % 2 else ("dense", "auto")):
            t0, c0 = time.perf_counter(), time.process_time()
            case.run(impl)
            if round_:
                wall[impl].append(time.perf_counter() - t0)
                cpu[impl].append(time.process_time() - c0)
    return {impl: {"impl": case.resolve(impl), "tokens": frames * case.P,
                   "time_ms_min": round(1e3 * min(wall[impl]), 2),
                   "time_ms_median": round(1e3 * statistics.median(wall[impl]), 2),
                   "cpu_ms_min": round(1e3 * min(cpu[impl]), 2)} for impl in wall}


def peak_memory_here(cfg: AttentionBenchConfig, mode: str, frames: int, impl: str) -> float:
    """MB allocated at the peak of one call above what was held before it."""
    import torch
    case = Case(cfg, mode, frames)
    if case.dev.type == "cuda":
        case.run(impl)  # warm-up / compile outside the measurement
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        case.run(impl)
        return (torch.cuda.max_memory_allocated() - base) / 2 ** 20
    # Touch the kernels' code pages and allocator pools first with a 2-frame call, so the
    # measured RSS growth is this call's tensors, not one-time library loading.
    Case(cfg, mode, 2).run(impl)
    before = _reset_peak_rss()
    case.run(impl)
    return _peak_rss_mb() - before


def _status_mb(field_name: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field_name + ":"):
                return int(line.split()[1]) / 1024  # kB
    raise RuntimeError(f"/proc/self/status has no {field_name}")


def _reset_peak_rss() -> float:
    """Reset the kernel's RSS high-water mark (VmHWM) to the current RSS; return that RSS."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return _status_mb("VmRSS")


def _peak_rss_mb() -> float:
    return _status_mb("VmHWM")


def peak_memory(cfg: AttentionBenchConfig, mode: str, frames: int, impl: str) -> float:
    """CPU: a fresh worker process per measurement, so the RSS high-water mark is this call's."""
    if cfg.device != "cpu":
        return peak_memory_here(cfg, mode, frames, impl)
    spec = json.dumps({"cfg": asdict(cfg), "mode": mode, "frames": frames, "impl": impl})
    # Allocations over 64 KiB go straight to mmap and back on free, so the RSS high-water mark
    # tracks live tensor memory instead of what glibc keeps cached from earlier calls.
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS=str(cfg.threads),
               MALLOC_MMAP_THRESHOLD_="65536")
    proc = subprocess.run([sys.executable, __file__, "--worker", spec], capture_output=True,
                          text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed for {mode} N={frames} {impl}:\n{proc.stderr[-2000:]}")
    return float(proc.stdout.strip().splitlines()[-1])


def run_key(cfg: AttentionBenchConfig) -> str:
    pass_ = "fwd+bwd" if cfg.backward else "fwd"
    return f"{cfg.device}-{cfg.size}-{cfg.height}x{cfg.width}-{cfg.dtype}-{pass_}-{cfg.scope}"


def render_markdown(runs: dict) -> str:
    lines = ["# Attention executors: fast path vs dense-mask reference", "",
             "Written by `benchmarks/attention.py`; ratios are dense / fast (> 1: the fast path "
             "is faster or smaller). Times are the minimum over repeats of process CPU time on CPU "
             "(one torch thread, so other load on the machine does not enter), of wall time on "
             "CUDA; wall-clock minima and medians are in the JSON. `mask MB` is the size of the "
             "boolean (N*P)^2 mask the dense path builds (the fast paths build none). In `full` mode "
             "both executors run the same unmasked SDPA: those rows are an A/A control that shows "
             "the measurement noise. Peak memory is the growth during one measured call after a "
             "2-frame warm-up (CPU: the RSS high-water mark, reset just before the call, of a fresh "
             "worker process; CUDA: max allocated).", ""]
    if not any(key.startswith("cuda") for key in runs):
        lines += ["No CUDA run is recorded yet (none was available). On a GPU run "
                  "`benchmarks/attention.py device=cuda size=large height=392 width=518 dtype=bf16 "
                  "backward=true` (fast path = FlexAttention); it adds its own section here.", ""]
    for key, run in sorted(runs.items()):
        env = run["environment"]
        lines += [f"## {key}", "",
                  f"{env['device_name']}, torch {env['torch']}, {env['threads']} threads, "
                  f"size `{run['config']['size']}`, {run['config']['height']}x{run['config']['width']} px, "
                  f"{run['tokens_per_frame']} tokens/frame, {run['config']['dtype']}, "
                  f"{'forward+backward' if run['config']['backward'] else 'forward'}, scope `{run['config']['scope']}`, "
                  f"measured {run['measured_at']} (load average {run['load_average'][0]:.1f}).", "",
                  "| mode | N | tokens | fast impl | fast ms | dense ms | time ratio | mask MB | fast MB | dense MB | mem ratio |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in run["ratios"]:
            lines.append(f"| {r['mode']} | {r['frames']} | {r['tokens']} | {r['fast_impl']} | "
                         f"{r['fast_ms']} | {r['dense_ms']} | {r['time_dense_over_fast']} | {r['dense_mask_mb']} | "
                         f"{r['fast_mb']} | {r['dense_mb']} | {r['mem_dense_over_fast']} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", help="optional YAML with AttentionBenchConfig keys")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    add_logging_args(parser)
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. device=cuda size=large")
    args = parser.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        cfg = AttentionBenchConfig(**spec["cfg"])
        print(peak_memory_here(cfg, spec["mode"], spec["frames"], spec["impl"]))
        return
    setup_logging(args.quiet, args.verbose)
    cfg = load_config(AttentionBenchConfig, args.config, args.overrides)
    import torch
    from slamformer.model import SLAMFormer

    with torch.device("meta"):
        P = SLAMFormer(cfg.size).tokens_per_frame((cfg.height, cfg.width))
    jobs = [(mode, n) for n in cfg.frames for mode in cfg.modes]
    ratios = []
    for mode, n in progress(jobs, desc="attention benchmark"):
        t = time_pair(cfg, mode, n)
        mem = {impl: round(peak_memory(cfg, mode, n, impl), 1) for impl in ("auto", "dense")}
        fast, dense = t["auto"], t["dense"]
        # On CPU the ratio uses process CPU time: with one thread it is what the work costs,
        # whatever else shares the cores. Wall-clock minima and medians are kept beside it.
        key = "cpu_ms_min" if cfg.device == "cpu" else "time_ms_min"
        r = {"mode": mode, "frames": n, "tokens": fast["tokens"], "fast_impl": fast["impl"],
             "fast_ms": fast[key], "dense_ms": dense[key],
             "fast_wall_ms_min": fast["time_ms_min"], "dense_wall_ms_min": dense["time_ms_min"],
             "fast_ms_median": fast["time_ms_median"], "dense_ms_median": dense["time_ms_median"],
             "time_dense_over_fast": round(dense[key] / fast[key], 2),
             "dense_mask_mb": round((n * P) ** 2 / 2 ** 20, 1),
             "fast_mb": mem["auto"], "dense_mb": mem["dense"],
             "mem_dense_over_fast": round(mem["dense"] / max(mem["auto"], 1e-3), 2)}
        log.info("%-6s N=%-3d fast %-6s %8.1f ms %8.1f MB | dense %8.1f ms %8.1f MB", mode, n,
                 r["fast_impl"], r["fast_ms"], r["fast_mb"], r["dense_ms"], r["dense_mb"])
        ratios.append(r)
    print(f"{'mode':<7}{'N':>4}{'tokens':>8}  {'fast':<6}{'time dense/fast':>16}{'mem dense/fast':>16}")
    for r in ratios:
        print(f"{r['mode']:<7}{r['frames']:>4}{r['tokens']:>8}  {r['fast_impl']:<6}"
              f"{r['time_dense_over_fast']:>16}{r['mem_dense_over_fast']:>16}")
    dev = torch.device(cfg.device)
    environment = {"torch": torch.__version__, "python": platform.python_version(),
                   "threads": cfg.threads if dev.type == "cpu" else None,
                   "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else
                   f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"}
    out = ROOT / cfg.out if not Path(cfg.out).is_absolute() else Path(cfg.out)
    runs = json.loads(out.read_text())["runs"] if out.is_file() else {}
    runs[run_key(cfg)] = {"config": asdict(cfg), "environment": environment, "tokens_per_frame": P,
                          "measured_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                          "load_average": os.getloadavg(), "ratios": ratios}
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, {"runs": runs})
    atomic_write_text(out.with_suffix(".md"), render_markdown(runs))
    log.info("wrote %s and %s", out, out.with_suffix(".md"))


if __name__ == "__main__":
    main()
