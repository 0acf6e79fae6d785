"""`python -m slamformer.slam --checkpoint CKPT --input PATH --out DIR [key=value ...]`

Runs streaming SLAM on an image folder, a video file or `-` (standard input, see
`slamformer.slam.inputs`) and writes trajectory.txt, points.ply, keyframes.npz and
summary.json into DIR (`slamformer.slam.outputs`). Config: configs/slam/default.yaml plus
overrides (`slamformer.slam.config`). Exit codes: 0 done, 2 bad input / config / checkpoint /
viewer request, 130 interrupted; nothing is written into DIR unless the run completes.

`viewer=rerun` shows the run live in rerun (`slamformer.slam.viewer`; the `viz` extra);
`viewer.save=run.rrd` writes the recording as the run goes (`rerun run.rrd` opens it).
"""
from __future__ import annotations

import argparse
import logging
import resource
import sys
import time
from pathlib import Path

from slamformer.core.config import ConfigError, config_to_dict, load_config, save_config
from slamformer.core.logs import add_logging_args, progress, setup_logging

log = logging.getLogger("slamformer.slam")
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "slam" / "default.yaml"
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def load_model(checkpoint: str, model_size: str = "", device: str = "auto"):
    """load_pretrained(checkpoint) (strict; the size from the file, or `model_size`), in eval
    mode on `device` (auto: CUDA when available)."""
    from slamformer.checkpoint import load_pretrained
    from slamformer.slam.runner import resolve_device
    target = resolve_device(device)  # before loading: a wrong device is a config error, not a late crash
    kwargs = {"size": model_size} if model_size else {}
    model, _ = load_pretrained(checkpoint, **kwargs)  # logs what it loaded and renamed
    return model.eval().to(target)


def run(model, frames, cfg, out_dir: Path, input_name: str = "", viewer=None) -> dict:
    """Feed `frames` ((rgb, timestamp, name) tuples) through a SLAM run and write its outputs
    (`viewer`: an open `SLAMViewer` the run is logged to; the caller closes it)."""
    from slamformer.slam import SLAM, InputError
    from slamformer.slam.outputs import write_outputs

    if out_dir.exists() and not out_dir.is_dir():  # before the run, not after it
        raise InputError(f"--out {out_dir}: exists and is not a folder")
    slam = SLAM(model, cfg, viewer=viewer)
    t0 = time.perf_counter()
    bar = progress(desc="slam", unit="frame")
    taken = 0
    for rgb, ts, name in frames:
        info = slam.add_frame(rgb, ts, name)
        bar.update(1)
        if info is not None:
            taken += 1
            bar.set_postfix(fps=f"{taken / (time.perf_counter() - t0):.1f}", keyframes=info.keyframe_count, refresh=False)
        if cfg.max_frames and taken >= cfg.max_frames:
            break
    bar.close()
    if slam.num_frames < 2:
        raise InputError(f"{input_name or 'input'}: {slam.num_frames} frame(s); SLAM needs at least 2")
    result = slam.finish()
    if slam.num_keyframes < 2:  # nothing above the keyframe test's threshold: no trajectory to speak of
        log.warning("%s: %d frames gave 1 keyframe: the model saw no motion above keyframe.tau=%g (keyframe.rotation_deg=%g); the "
                    "trajectory is one pose. Lower keyframe.tau, or take every frame with keyframe.mode=all",
                    input_name or "input", slam.num_frames, cfg.keyframe.tau, cfg.keyframe.rotation_deg)
    wall = time.perf_counter() - t0
    extra = {"input": input_name, "wall_seconds": wall, "fps_wall": slam.num_frames / wall,
             "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    summary = write_outputs(out_dir, result, cfg, config_to_dict(cfg), extra)
    save_config(cfg, out_dir / "config.yaml")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m slamformer.slam", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="SLAM-Former checkpoint (published .pth or our model.safetensors)")
    parser.add_argument("--input", required=True, help="image folder, video file, or - for standard input")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config (default: configs/slam/default.yaml)")
    parser.add_argument("overrides", nargs="*", help="key.sub=value overrides, e.g. pruning.schedule=sqrt")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)

    from slamformer.checkpoint import CheckpointError
    from slamformer.core.viewer import ViewerError
    from slamformer.slam import InputError
    from slamformer.slam.config import SLAMConfig, validate
    from slamformer.slam.inputs import open_input
    viewer = None
    try:
        cfg = validate(load_config(SLAMConfig, args.config, args.overrides))
        frames = open_input(args.input)
        if cfg.viewer.kind != "none":  # before the model loads: a viewer mistake is found in a second
            from slamformer.slam.viewer import SLAMViewer
            viewer = SLAMViewer(cfg.viewer, name=Path(args.input).name or "stdin", conf_percentile=cfg.output.conf_percentile)
        model = load_model(args.checkpoint, cfg.model_size, cfg.device)
        summary = run(model, frames, cfg, Path(args.out), args.input, viewer)
    except (ConfigError, CheckpointError, InputError, ViewerError) as e:
        log.error("%s", e)
        _close(viewer)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        log.error("interrupted; nothing written%s", " (but the recording so far)" if viewer and viewer.stream.save else "")
        _close(viewer)
        return EXIT_INTERRUPTED
    log.info("%d frames, %d keyframes, %d backend passes, %.2f FPS -> %s", summary["frames"], summary["keyframes"],
             summary["backend_passes"], summary["fps"] or 0.0, args.out)
    if viewer is not None:
        viewer.close()  # live=serve: keeps serving until Ctrl-C
    return 0


def _close(viewer) -> None:
    """Flush a recording after a failed or interrupted run (what it holds so far), no waiting."""
    if viewer is not None:
        viewer.stream.close(wait_if_serving=False)


if __name__ == "__main__":
    sys.exit(main())
