"""Evaluate SLAM on a dataset in the shard format: trajectory (ATE, RPE) and reconstruction
(accuracy, completion, chamfer) against the ground truth, per sequence and averaged.

    python -m training.evaluate --checkpoint CKPT --dataset DIR --out OUT [key=value ...]
    python -m training.evaluate --benchmark {tum,7scenes,replica} --root RAW --checkpoint CKPT --out OUT [--runs K]
        (the paper's tables from a raw download: `training.paper_benchmarks`)

For each sequence the frames are fed to the SLAM runner (`slamformer.slam.SLAM`) as it would
take a video; its keyframe trajectory and the GT poses of the same frames are written as TUM
files with the same timestamps (`OUT/<sequence_id>/trajectory.txt`, `groundtruth.txt`), so
`evo_ape tum OUT/s/groundtruth.txt OUT/s/trajectory.txt -as` gives `ate_rmse_m`. Metrics
(`slamformer.metrics`): ATE after Sim(3) Umeyama alignment with scale on the keyframes; RPE
between consecutive keyframes; the frontend-only ATE (a second run with the backend off, the
paper's Table 6 ablation); accuracy / completion / chamfer by the NICER-SLAM recipe against the
keyframes' GT depth back-projected with the GT poses. Also FPS and the keyframe count; `trajectory.png` shows GT and aligned estimate from above. Writes
`OUT/results.json` ({"sequences": {...}, "mean": {...}}), `OUT/results.md`, `OUT/config.yaml`.
With `recording=true` also `OUT/<sequence_id>/recording.rrd` (rerun, the `viz` extra): the run
as `python -m slamformer.slam ... viewer.save=` logs it, plus the keyframes' ground truth and the
Sim(3)-aligned estimate in the dataset's world (`slamformer.slam.viewer`); `rerun FILE` opens it.

`training.evaluation.evaluate_sequences(model, dataset_dir, sequence_ids, cfg)` is the same
evaluation as a function (trainer validation, the demo, `training.paper_benchmarks`). Exit codes: 0 done, 1 no sequence could be scored, 2 bad input,
130 interrupted.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from datagen.shards import ShardFormatError, read_manifest
from slamformer.core.config import ConfigError, load_config, save_config
from slamformer.core.logs import add_logging_args, setup_logging
from training.evaluation import (DEFAULT_CONFIG, EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_NO_RESULT, EvalConfig,
                                 evaluate_sequences, validate)

log = logging.getLogger("training.evaluate")


# ---------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--dataset", help="dataset folder (manifest.json + shards/)")
    parser.add_argument("--benchmark", choices=("tum", "7scenes", "replica"),
                        help="the paper's evaluation on a raw download (--root), see training.paper_benchmarks")
    parser.add_argument("--root", help="with --benchmark: the download's folder, as unpacked")
    parser.add_argument("--runs", type=int, default=1, help="with --benchmark: repeat K times, mean and std")
    parser.add_argument("--out", required=True)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("overrides", nargs="*", help="key.sub=value, e.g. slam.pruning.schedule=sqrt keyframes=dataset")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    from slamformer.checkpoint import CheckpointError
    from slamformer.core.viewer import ViewerError, require_rerun
    from slamformer.slam import InputError
    from slamformer.slam.__main__ import load_model
    if args.benchmark:
        return benchmark_main(args)
    if not args.dataset:
        log.error("give --dataset DIR (a shard dataset) or --benchmark NAME --root DIR (a raw download)")
        return EXIT_BAD_INPUT
    try:
        cfg = validate(load_config(EvalConfig, args.config, args.overrides))
        read_manifest(args.dataset)  # fail on a bad dataset before loading a large model
        out = Path(args.out)
        if out.exists() and not out.is_dir():  # before the runs, not after them
            raise InputError(f"--out {out}: exists and is not a folder")
        if cfg.recording:
            require_rerun()
        model = load_model(args.checkpoint, cfg.slam.model_size, cfg.slam.device)
        results = evaluate_sequences(model, args.dataset, None, cfg, out)
        save_config(cfg, out / "config.yaml")
    except (ConfigError, CheckpointError, InputError, ShardFormatError, ViewerError) as e:
        log.error("%s", e)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        log.error("interrupted")
        return EXIT_INTERRUPTED
    mean = results["mean"]
    if not mean["sequences_scored"]:
        log.error("no sequence could be scored (see %s/results.md)", args.out)
        return EXIT_NO_RESULT
    ratio = f"{mean['ate_ratio']:.3f}" if mean["ate_ratio"] is not None else "-"
    log.info("%d/%d sequences scored: ATE %.4f m (a camera that never moves: %.4f m, ratio %s), chamfer %s -> %s",
             mean["sequences_scored"], mean["sequences"], mean["ate_rmse_m"], mean["static_ate_rmse_m"],
             ratio, f"{mean['chamfer_m']:.4f} m" if mean["chamfer_m"] is not None else "-", args.out)
    return 0


def benchmark_main(args) -> int:
    """`--benchmark`: the paper's protocol on a raw download (training.paper_benchmarks)."""
    from slamformer.checkpoint import CheckpointError
    from slamformer.slam import InputError
    from training.data.convert import ConvertError
    from slamformer.core.viewer import ViewerError
    from training.paper_benchmarks import run_benchmark

    if not args.root:
        log.error("--benchmark needs --root DIR (the %s download, as unpacked)", args.benchmark)
        return EXIT_BAD_INPUT
    try:
        res = run_benchmark(args.benchmark, args.root, args.checkpoint, args.out, args.overrides, args.runs)
    except (ConfigError, CheckpointError, InputError, ShardFormatError, ConvertError, ViewerError) as e:
        log.error("%s", e)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        log.error("interrupted (a rerun reuses the converted data)")
        return EXIT_INTERRUPTED
    mean = res["mean"]
    if not mean["sequences_scored"]:
        log.error("no sequence could be scored (see %s/results.md)", args.out)
        return EXIT_NO_RESULT
    ratio = f"{mean['ate_ratio_to_paper']:.2f} x the paper's" if mean["ate_ratio_to_paper"] else "not over the paper's full list"
    log.info("%s: %d/%d sequences scored, mean ATE %.4f m (paper %.3f m: %s) -> %s/results.md", args.benchmark,
             mean["sequences_scored"], mean["sequences"], mean["ate_rmse_m"], mean["paper_ate_m"], ratio, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
