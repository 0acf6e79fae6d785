"""Training-loader throughput: frames per second per DataLoader worker at 518x392 and 224x224,
and its ratio to the rate one GPU consumes frames while training.

Times are CPU seconds of the (single-threaded) worker process, not wall time: this machine's
two cores are shared with other jobs, and a worker's rate on a core of its own is what scales
to a training node. Wall-clock rates are recorded beside them.

Data: shards generated here with datagen.shards (640x480 JPEG RGB of photo-like content, uint16
PNG depth of a tilted plane with noise: the format and sizes the converters write). Each
"worker" measurement runs the real path in one process with one OpenCV thread
(`PlanDataset[i]`: tar seek, decode, crop/resize, jitter, points, collate), which is exactly
what one DataLoader worker does per batch. A per-stage breakdown per frame is timed on the
same frames. Then the full DataLoader with `--workers` processes is timed (on this shared
2-core machine that number says little; the per-worker rate is the one to scale).

GPU consumption (an assumption, stated in the results): frames/s one H100 trains the `large`
model at, from its parameter counts (meta device: nothing is allocated) as
    FLOPs/frame = tokens x 2 x [encoder params (frozen, forward once)
                                + 3 (fwd+bwd) x (decoder + heads params) x 2.5 (causal on N,
                                  mixed on N/2, full on N frames)]
                  + attention (global layers over N=12 frames, fwd+bwd, all three modes),
at 989 TFLOP/s dense bf16 and 40 % MFU, i.e. a fast trainer: a loader that keeps up with
it keeps up with the real one. The paper's own rate (10 epochs x 17,400 samples x 12 frames in
11 h on 32 A100s = 1.65 frames/s per A100) is reported beside it for reference.

    OPENBLAS_NUM_THREADS=1 python benchmarks/dataloader.py [--batches 6] [--workers 2]

Writes benchmarks/results/dataloader.json and dataloader.md.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # spinning BLAS threads steal the other core

import argparse
import logging
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from datagen.shards import Frame, shard_name, write_manifest, write_shard  # noqa: E402
from slamformer.core.geometry import make_pose, quat_wxyz_to_matrix  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, progress, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.dataloader")

RESOLUTIONS = [(518, 392), (224, 224)]
SRC_W, SRC_H = 640, 480
NUM_VIEWS = 12
H100_BF16_DENSE_FLOPS = 989e12
ASSUMED_MFU = 0.40
PAPER_FRAMES_PER_GPU_S = 10 * 17400 * 12 / (11 * 3600) / 32  # A100, from the paper's setup


# ------------------------------------------------------------------ data
def photo_like(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
    """Smooth colour regions plus fine texture: q95 JPEGs of ~100-150 kB, like real 640x480 photos."""
    low = cv2.resize(rng.uniform(0, 255, (H // 32, W // 32, 3)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    mid = cv2.resize(rng.normal(0, 25, (H // 4, W // 4, 3)).astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    fine = rng.normal(0, 2.5, (H, W, 3)).astype(np.float32)
    return np.clip(low + mid + fine, 0, 255).astype(np.uint8)


def make_dataset(root: Path, sequences: int, frames: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    K = np.array([[520.0, 0, 318.7], [0, 521.0, 242.2], [0, 0, 1]])
    v, u = np.mgrid[0:SRC_H, 0:SRC_W].astype(np.float32)
    entries = []
    for s in progress(range(sequences), desc="shards"):
        seq = []
        for i in range(frames):
            T = make_pose(quat_wxyz_to_matrix([1.0, *rng.normal(scale=0.05, size=3)]), [0.02 * i, 0, 0])
            depth = (2.0 + 0.002 * u + 0.003 * v + rng.normal(0, 0.002, (SRC_H, SRC_W))).astype(np.float32)
            depth[rng.random((SRC_H, SRC_W)) < 0.02] = 0.0  # sensor holes
            seq.append(Frame(photo_like(rng, SRC_H, SRC_W), depth, K, T, timestamp=i / 30))
        sid = f"bench-{s:03d}"
        name = shard_name("train", s)
        write_shard(root / "shards" / name, [(sid, seq)], rgb_format="jpg", depth_format="png")
        entries.append({"id": sid, "shard": name, "num_frames": frames})
    write_manifest(root, {"seed": seed, "sequences": entries, "source": {"backend": "benchmark", "metric": True}})
    return root


# ------------------------------------------------------------------ GPU consumption assumption
def gpu_frames_per_s(size: tuple[int, int]) -> dict:
    import torch

    from slamformer.model import SLAMFormer

    with torch.device("meta"):
        m = SLAMFormer("large")
    count = {n: sum(p.numel() for p in c.parameters()) for n, c in m.named_children()}
    enc = count.get("encoder", 0)
    trained = sum(v for k, v in count.items() if k != "encoder")
    tokens = m.tokens_per_frame((size[1], size[0]))
    dim, depth = m.config.dim, m.config.depth
    linear = tokens * 2 * (enc + 3 * trained * 2.5)
    # global attention: half the decoder layers, QK^T and AV (4 L^2 d per layer, forward) over
    # all N frames' tokens, x3 for fwd+bwd, in 2.5 mode-equivalents; per frame: / N.
    L = NUM_VIEWS * tokens
    attn = (depth / 2) * 4 * L * L * dim * 3 * 2.5 / NUM_VIEWS
    flops = linear + attn
    return {"tokens_per_frame": int(tokens), "params_encoder": int(enc), "params_trained_path": int(trained),
            "tflop_per_frame": flops / 1e12,
            "frames_per_s": H100_BF16_DENSE_FLOPS * ASSUMED_MFU / flops}


# ------------------------------------------------------------------ measurements
def data_config(path: Path, size: tuple[int, int]):
    from training.data import BucketConfig, DataConfig, SourceConfig

    return DataConfig(sources=[SourceConfig(name="bench", paths=[str(path)], samples_per_epoch=10_000,
                                            num_views=NUM_VIEWS, max_interval=4, unordered_prob=0.2)],
                      buckets=BucketConfig(resolutions=[list(size)], weights=[1.0], zoom_px=16))


def time_worker(path: Path, size, batches: int, batch_size: int) -> dict:
    """One worker's work, in this process: materialise `batches` batches."""
    from training.data import build_train_loader

    loader = build_train_loader(data_config(path, size), batch_size=batch_size, num_workers=0, seed=0)
    ds = loader.dataset
    ds[0]  # warm-up: tar index, opencv first-call costs
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, batches + 1):
        ds[i]
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    frames = batches * batch_size * NUM_VIEWS
    # CPU seconds, not wall: this machine's cores are shared with other jobs, and a worker's
    # rate on a core of its own is what scales (one thread: CPU time = its busy time).
    return {"frames": frames, "cpu_seconds": dc, "wall_seconds": dt, "frames_per_s": frames / dc,
            "frames_per_wall_s": frames / dt}


def time_stages(path: Path, size, n: int) -> dict:
    """Milliseconds per frame of each stage, on the same frames the loader reads."""
    from datagen.shards import decode_sample
    from training.data.augment import apply_jitter, augment_views, crop_resize, draw_jitter, points_from_depth
    from training.data.config import JitterConfig
    from training.data.reader import ShardReader, index_source

    rec = index_source(data_config(path, size).sources[0])[0]
    reader = ShardReader()
    idx = list(range(min(n, rec.num_frames)))
    reader.read_raw(rec.shard, rec.sequence_id, idx[:1])
    rng = np.random.default_rng(0)
    jit = draw_jitter(JitterConfig(), rng)
    state: dict = {}

    def read():
        state["raw"] = reader.read_raw(rec.shard, rec.sequence_id, idx)

    def decode():
        state["frames"] = [decode_sample(s) for s in state["raw"]]

    def crop():
        state["out"] = [crop_resize(f.rgb, f.depth_m, f.K, size, 8) for f in state["frames"]]

    def jitter():
        for rgb, _, _ in state["out"]:
            apply_jitter(rgb.astype(np.float32) * np.float32(1 / 255), jit)

    def points():
        for (_, d, K), f in zip(state["out"], state["frames"]):
            points_from_depth(d, K, f.cam2world)

    def total():
        augment_views(state["frames"], size, 16, JitterConfig(), rng)

    t = {}
    for name, fn in [("read", read), ("decode", decode), ("crop_resize", crop), ("to_float_jitter", jitter),
                     ("points", points), ("augment_views_total", total)]:
        best = float("inf")
        for _ in range(3):  # best of 3: other jobs on the shared cores only ever add time
            c0 = time.process_time()
            fn()
            best = min(best, time.process_time() - c0)
        t[name] = best
    return {k: 1000 * v / len(idx) for k, v in t.items()}


def time_loader(path: Path, size, batches: int, batch_size: int, workers: int) -> dict:
    from training.data import build_train_loader

    loader = build_train_loader(data_config(path, size), batch_size=batch_size, num_workers=workers, seed=1)
    it = iter(loader)
    next(it)  # worker start-up is not throughput
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        next(it)
        n += 1
    dt = time.perf_counter() - t0
    del it
    frames = n * batch_size * NUM_VIEWS
    return {"workers": workers, "frames": frames, "seconds": dt, "frames_per_s": frames / dt}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, default=6, help="batches timed per measurement")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers for the whole-loader run")
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    add_logging_args(ap)
    args = ap.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    cv2.setNumThreads(1)
    import torch

    torch.set_num_threads(1)

    results = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
                           "opencv": cv2.__version__},
               "source": {"width": SRC_W, "height": SRC_H, "rgb": "jpg q95", "depth": "png uint16 mm"},
               "num_views": NUM_VIEWS, "batch_size": args.batch_size,
               "assumption": {
                   "gpu": "one H100, bf16 dense peak 989 TFLOP/s at 40% MFU, training `large` in the three modes "
                          "(encoder frozen, forward once; decoder+heads fwd+bwd over 2.5 x N frames; global attention over N=12)",
                   "paper_frames_per_s_per_A100": PAPER_FRAMES_PER_GPU_S},
               "resolutions": {}}
    with tempfile.TemporaryDirectory() as tmp:
        path = make_dataset(Path(tmp) / "bench", args.sequences, args.frames)
        shard_mb = sum(p.stat().st_size for p in (path / "shards").iterdir()) / 1e6
        results["source"]["bytes_per_frame_kb"] = 1000 * shard_mb / (args.sequences * args.frames)
        for size in RESOLUTIONS:
            key = f"{size[0]}x{size[1]}"
            log.info("%s: one worker", key)
            worker = time_worker(path, size, args.batches, args.batch_size)
            stages = time_stages(path, size, 24)
            loader = time_loader(path, size, args.batches, args.batch_size, args.workers)
            gpu = gpu_frames_per_s(size)
            results["resolutions"][key] = {
                "per_worker": worker, "stage_ms_per_frame": stages, "loader": loader, "gpu_assumed": gpu,
                "ratio_worker_to_gpu": worker["frames_per_s"] / gpu["frames_per_s"],
                "workers_per_gpu_needed": gpu["frames_per_s"] / worker["frames_per_s"],
                "ratio_worker_to_paper_A100": worker["frames_per_s"] / PAPER_FRAMES_PER_GPU_S,
            }
            log.info("%s: %.1f frames/s per worker, GPU ~%.1f frames/s", key, worker["frames_per_s"], gpu["frames_per_s"])
    out = Path(args.out)
    atomic_write_json(out / "dataloader.json", results)
    atomic_write_text(out / "dataloader.md", render_md(results))
    print(render_md(results))
    return 0


def render_md(r: dict) -> str:
    lines = ["# Training loader throughput", "",
             f"Machine: {r['machine']['platform']}, {r['machine']['cpu_count']} cores (shared), OpenCV {r['machine']['opencv']}. "
             f"Source frames {r['source']['width']}x{r['source']['height']}, {r['source']['rgb']} + {r['source']['depth']}, "
             f"{r['source']['bytes_per_frame_kb']:.0f} kB/frame; samples of {r['num_views']} views, batch {r['batch_size']}.", "",
             "GPU consumption assumed: " + r["assumption"]["gpu"] + ". "
             f"The paper's end-to-end rate is {r['assumption']['paper_frames_per_s_per_A100']:.2f} frames/s per A100 "
             "(10 epochs x 17,400 samples x 12 frames, 11 h, 32 A100).", "",
             "| resolution | frames/s per worker | assumed H100 frames/s | worker / GPU | workers per GPU | worker / paper A100 | "
             f"loader frames/s ({next(iter(r['resolutions'].values()))['loader']['workers']} workers, shared cores) |",
             "|---|---|---|---|---|---|---|"]
    for key, v in r["resolutions"].items():
        lines.append(f"| {key} | {v['per_worker']['frames_per_s']:.1f} | {v['gpu_assumed']['frames_per_s']:.1f} "
                     f"({v['gpu_assumed']['tflop_per_frame']:.1f} TFLOP/frame) | {v['ratio_worker_to_gpu']:.2f} | "
                     f"{v['workers_per_gpu_needed']:.1f} | {v['ratio_worker_to_paper_A100']:.1f} | {v['loader']['frames_per_s']:.1f} |")
    lines += ["", "Per-worker rates are frames per CPU second of one single-threaded worker (the machine's cores "
              "are shared; wall-clock rates are in the JSON). 'workers per GPU' = assumed GPU rate / worker rate: "
              "a node with more free cores per GPU than that never makes the GPU wait on data; at twice the assumed "
              "GPU rate (a faster kernel stack) twice as many.", "",
              "Per-frame stage costs (CPU ms, one thread; augment_views_total = crop/resize + jitter + points + copies):", "",
              "| resolution | " + " | ".join(next(iter(r["resolutions"].values()))["stage_ms_per_frame"]) + " |",
              "|---|" + "---|" * len(next(iter(r["resolutions"].values()))["stage_ms_per_frame"])]
    for key, v in r["resolutions"].items():
        lines.append(f"| {key} | " + " | ".join(f"{x:.2f}" for x in v["stage_ms_per_frame"].values()) + " |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
