"""The SLAM-Former trainer: three attention modes per iteration, the published losses, Accelerate.

    accelerate launch [accelerate flags] -m training.train --config configs/train/tiny.yaml [key=value ...]
    python -m training.train --config configs/train/tiny.yaml out=/runs/tiny     # one process

Phases, top to bottom in `train`: run folder (config saved; a rerun resumes), data (the epoch
plan of `training.data`, sharded by rank; never passed through `accelerator.prepare`), model
(`init` weights, frozen encoder and register token, optional frozen camera head, gradient
checkpointing), optimiser (AdamW, the published decay groups, LR set every step from the
fractional epoch), the step (`ThreeModeStep` + `three_mode_loss` under
`accelerator.accumulate`; a non-finite loss or gradient skips the update on every rank), eval
(`training.validation`), checkpoint (`training.checkpointing`: safetensors + JSON, no pickle,
every file hashed, into a temporary folder renamed when complete; resume takes the newest one
that verifies; the final weights as `out/model.safetensors`). The strategy (DDP or FSDP) is the
accelerate config's: `accelerator.prepare` shards the model under FSDP, and only saving and
loading differ (`training.sharding`: each process writes its part, the final weights are
gathered whole).

Run folder `out/`: `config.yaml`, `metrics.jsonl` (one JSON line per logged step, `kind`
train or val), `tensorboard/`, `checkpoints/step-NNNNNNNN/` (`training.checkpointing`'s files),
`model.safetensors`, `loss_curve.png`, `summary.json`.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import resource
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from slamformer.core.config import ConfigError, config_to_dict, load_config, save_config
from slamformer.core.io import atomic_write_json
from slamformer.core.logs import add_logging_args, progress, setup_logging

from training.config import TrainConfig, check_train_config

log = logging.getLogger("training.train")

CHECKPOINT_DIR = "checkpoints"
CURVE_EVERY_S = 60.0  # loss_curve.png is redrawn at a checkpoint at most this often (always on a stop and at the end)
COMPLETE_MARKER = "COMPLETE"
# Keys that may differ on resume without changing what the run computes.
RESUME_FREE_KEYS = ("num_workers", "logging.", "data.pin_memory", "data.prefetch_factor")
RESUME_FREE_EXACT = ("out",)  # a run folder moved or copied elsewhere resumes there


class TrainingError(RuntimeError):
    """The run cannot go on (exit 1): e.g. too many non-finite steps in a row."""


class StopRequested(RuntimeError):
    """SIGTERM / SIGUSR1 arrived (a scheduler's pre-emption or time limit): a checkpoint of the
    step reached was written, exit 143; rerunning resumes there."""


class StopSignals:
    """Catches SIGTERM and SIGUSR1 while the loop runs: the signal only sets a flag, the loop
    stops at the next step boundary (all processes together) and checkpoints that step.
    The loader's workers ignore those signals (they would die first and fail the step), so the
    epoch's batch iterator is closed on leaving, however the loop ends: that ends the workers
    by their own protocol (at interpreter exit multiprocessing would only send them SIGTERM)."""

    SIGNALS = ("SIGTERM", "SIGUSR1")

    def __init__(self):
        self.received: str | None = None
        self.previous = {}
        self.batches = None  # the current epoch's batch iterator (a generator)

    def track(self, batches):
        """Make `batches` the iterator closed on exit (the previous one is closed now)."""
        if self.batches is not None:
            self.batches.close()
        self.batches = batches
        return batches

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():  # signal handlers: main thread only
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        import signal

        self.received = signal.Signals(signum).name

    def __exit__(self, *exc):
        import signal

        if self.batches is not None:
            self.batches.close()
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


@dataclass
class TrainState:
    """Everything of the loop's position that a resume needs besides model/optimizer/RNG
    (`trainer_state.json` of a checkpoint). The LR schedule is a function of `step`, so this is
    also the scheduler's state."""

    step: int = 0                   # optimizer steps done (updates and skipped ones)
    epoch: int = 0
    micro_batches_in_epoch: int = 0  # the loader's `batches_consumed` in `epoch`
    samples_seen: int = 0           # sequences, all processes
    skipped_steps: int = 0
    consecutive_skips: int = 0
    loader: dict = field(default_factory=dict)  # the epoch loader's state_dict at the save
    base_sha256: str = ""           # LoRA: the sha256 of `init`, the frozen base the adapters belong to

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v)


# ---------------------------------------------------------------- run folder
def complete_checkpoints(out: Path) -> list[tuple[int, Path]]:
    """(step, folder) of every complete checkpoint, oldest first. A folder is complete when it
    was renamed from its temporary name and holds the marker (written last)."""
    root = out / CHECKPOINT_DIR
    found = []
    if root.is_dir():
        for d in root.iterdir():
            if d.is_dir() and d.name.startswith("step-") and (d / COMPLETE_MARKER).is_file():
                try:
                    found.append((int(d.name[5:]), d))
                except ValueError:
                    continue
    return sorted(found)


def flat_items(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_items(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(saved: dict, current: dict, defaults: dict | None = None) -> list[str]:
    """'key: saved -> current' for every key whose value differs (resume-free keys ignored). A
    key the saved config lacks counts as its `defaults` value (a run folder written before the
    key existed ran with what is now its default)."""
    a, b = flat_items(saved), flat_items(current)
    for key, value in flat_items(defaults or {}).items():
        a.setdefault(key, value)
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key.startswith(RESUME_FREE_KEYS) or key in RESUME_FREE_EXACT or a.get(key) == b.get(key):
            continue
        diffs.append(f"{key}: {a.get(key, '<absent>')!r} -> {b.get(key, '<absent>')!r}")
    return diffs


CHECKPOINT_CONFIG = "config.json"  # the resolved run config, in every checkpoint (hashed with it)


def run_config_of(checkpoints: list[tuple[int, Path]], saved_config: Path) -> dict | None:
    """The config the checkpoints were written under: the newest one's own `config.json`, else
    (checkpoints from before it was written there) `out/config.yaml`; None when neither reads."""
    import yaml
    from omegaconf import OmegaConf

    try:
        return json.loads((checkpoints[-1][1] / CHECKPOINT_CONFIG).read_text())
    except (OSError, ValueError):
        pass
    try:
        return OmegaConf.to_container(OmegaConf.load(saved_config)) if saved_config.is_file() else None
    except (OSError, ValueError, yaml.YAMLError):  # a damaged YAML: as if absent
        return None


def check_run_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"key 'out': {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise ConfigError(f"key 'out': {out} is not writable")


def save_checkpoint(accelerator, out: Path, state: TrainState, keep_last: int, module, optimizer,
                    trainable_only: bool = False, config: dict | None = None) -> Path:
    """Every process's files (`training.checkpointing`) into `checkpoints/.tmp-step-N`, the
    hashes in the marker, rename to `step-N` (a rename is atomic: a folder under the final name
    is always whole); prune old ones."""
    from training import checkpointing
    from training.sharding import strategy

    root = out / CHECKPOINT_DIR
    final = root / f"step-{state.step:08d}"
    tmp = root / f".tmp-step-{state.step:08d}"
    if accelerator.is_main_process:
        root.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
    accelerator.wait_for_everyone()
    checkpointing.write_files(tmp, rank=accelerator.process_index, main_process=accelerator.is_main_process,
                              module=module, optimizer=optimizer, trainer_state=state.state_dict(),
                              scaler=accelerator.scaler, strategy=strategy(accelerator), trainable_only=trainable_only)
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        if config is not None:  # the run config it belongs to, whatever becomes of out/config.yaml
            atomic_write_json(tmp / CHECKPOINT_CONFIG, config)
        checkpointing.write_marker(tmp, state.step, state.epoch, strategy(accelerator), accelerator.num_processes)
        if final.exists():  # a complete one of the same step (a rerun after a crash past it)
            shutil.rmtree(final)
        os.replace(tmp, final)
        for _, old in complete_checkpoints(out)[:-keep_last]:
            shutil.rmtree(old, ignore_errors=True)
        for stale in root.glob(".tmp-step-*"):
            shutil.rmtree(stale, ignore_errors=True)
    accelerator.wait_for_everyone()
    return final


def resume(out: Path, checkpoints: list[tuple[int, Path]], accelerator, module, optimizer, state: TrainState,
           trainable_only: bool = False):
    """Load the newest complete checkpoint whose files verify (`training.checkpointing`) into
    `module`, `optimizer`, the RNGs and `state`; a damaged one is skipped with a warning naming
    its file. The decision is collective: a folder that fails on any process is skipped on all.
    Returns the folder, None when there is no checkpoint; `TrainingError` when none verifies;
    `ConfigError` when the checkpoints were written under another strategy (DDP / FSDP)."""
    import torch

    from training import checkpointing
    from training.sharding import strategy

    problems = []
    for _, folder in reversed(checkpoints):
        problem = None
        try:
            checkpointing.verify(folder, accelerator.process_index, strategy(accelerator), accelerator.num_processes)
            loaded = checkpointing.read_files(folder, rank=accelerator.process_index, module=module,
                                              optimizer=optimizer, scaler=accelerator.scaler,
                                              strategy=strategy(accelerator), trainable_only=trainable_only)
        except checkpointing.WrongStrategy as exc:  # the same verdict on every process: no collective needed
            raise ConfigError(str(exc)) from None
        except checkpointing.CheckpointUnusable as exc:
            problem = str(exc)
        ok = accelerator.reduce(torch.tensor([0.0 if problem else 1.0], device=accelerator.device), reduction="sum")
        if problem is None and int(ok.item()) == accelerator.num_processes:
            state.load_state_dict(loaded)
            return folder
        problem = problem or "unusable on another process"
        problems.append(problem)
        if accelerator.is_main_process:
            log.warning("not resuming from %s: %s; trying the previous checkpoint", folder.name, problem)
    if problems:
        raise TrainingError(f"none of the {len(problems)} checkpoint(s) in {out / CHECKPOINT_DIR} can be resumed from "
                            f"(newest: {problems[0]}); move that folder away to start the run over")
    return None


class MetricsLog:
    """`metrics.jsonl`, appended by the main process; on resume, lines after the resumed step
    (written by the interrupted run past its last checkpoint) are dropped."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def truncate_after(self, step: int) -> None:
        if not self.enabled or not self.path.is_file():
            return
        from training.curves import read_metrics
        from slamformer.core.io import atomic_write_text

        kept = [r for r in read_metrics(self.path) if r.get("step", 0) <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))

    def write(self, record: dict) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")


# ---------------------------------------------------------------- model
def build_model(cfg: TrainConfig):
    """The network of the run: `init` loaded strictly (size and head variant from the file),
    else a random init of `model.size`; then freezing and gradient checkpointing."""
    import torch
    from slamformer.checkpoint import load_pretrained
    from slamformer.model import SLAMFormer
    from training.lora import set_trainable_parts

    torch.manual_seed(cfg.seed)  # the same initial weights on every process
    m = cfg.model
    if cfg.init:
        model, report = load_pretrained(cfg.init, size=None if m.size == "auto" else m.size, attn_impl=m.attn_impl)
        log.info("init: %s", report.summary())
    else:
        model = SLAMFormer(m.size, conv_point_head=m.conv_point_head, attn_impl=m.attn_impl, init_std=m.init_std)
        log.info("init: random %s SLAM-Former", m.size)
    trainable_parts = set_trainable_parts(model, m)
    if m.grad_checkpointing:
        model.set_grad_checkpointing(decoder=True, heads=True)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log.info("model: %.1f M parameters, %.1f M trainable (%s)",
             sum(p.numel() for p in model.parameters()) / 1e6, trainable / 1e6, trainable_parts)
    return model.train()


# ---------------------------------------------------------------- helpers of the loop
def peak_memory_mb(device) -> float:
    import torch

    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def all_finite(accelerator, value) -> bool:
    """True on every process iff `value` is finite on every process (a collective)."""
    import torch

    flag = torch.isfinite(value.detach()).all().to(torch.float32).reshape(1)
    return bool(accelerator.gather(flag).min() > 0)


def stop_requested(accelerator, stop: StopSignals) -> bool:
    """True on every process iff a stop signal reached any of them (one all-reduce a step when
    there are several: they stop at the same step, or the checkpoint's collectives would hang)."""
    import torch

    if accelerator.num_processes == 1:
        return stop.received is not None
    flag = torch.tensor([0.0 if stop.received is None else 1.0], device=accelerator.device)
    return bool(accelerator.reduce(flag, reduction="sum") > 0)


def to_device(batch: dict, device) -> dict:
    import torch

    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def new_log_window() -> dict:
    """What the loop sums between two metrics lines (loss logs, timings, counts)."""
    return {"sums": {}, "n": 0, "t0": time.perf_counter(), "wait": 0.0, "samples": 0, "grad_norm": 0.0,
            "updates": 0, "bad_frames": 0}


def save_grads(path: Path, model, main_process: bool) -> None:
    """The gradients whole (gathered from the parts under FSDP: every process calls this)."""
    from safetensors.torch import save_file

    from training.sharding import full_tensor

    grads = {n: full_tensor(p.grad.detach()).float().contiguous().cpu()
             for n, p in model.named_parameters() if p.grad is not None}
    if main_process:
        save_file(grads, str(path))


def whole_model(accelerator, step_module, model, lora_cfg):
    """The trained network whole on the main process, None on the others: `model` itself
    unless it is sharded, else a plain copy built from its gathered parts, adapters merged
    (every process calls this)."""
    from training.lora import merge_lora_state_dict
    from training.sharding import consolidated_state_dict, strategy

    if strategy(accelerator) == "ddp":
        return model if accelerator.is_main_process else None
    state = consolidated_state_dict(accelerator, accelerator.unwrap_model(step_module))
    if not accelerator.is_main_process:
        return None
    from slamformer.model import SLAMFormer

    copy = SLAMFormer(model.config)
    state = {k.removeprefix("model."): v for k, v in state.items()}
    copy.load_state_dict(merge_lora_state_dict(state, lora_cfg) if lora_cfg.rank > 0 else state)
    return copy.to(accelerator.device).train(model.training)


# ---------------------------------------------------------------- the run
def train(cfg: TrainConfig, allow_config_change: bool = False) -> dict:
    """Run (or resume) a training run; returns the summary written to out/summary.json."""
    import torch
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, set_seed

    from slamformer.checkpoint import non_finite_tensors, save_model
    from training.curves import write_loss_curve
    from training.data import build_train_loader, check_sources, index_sources
    from datagen.manifest import file_digest
    from training.lora import merge_lora_state_dict
    from training.losses import three_mode_loss
    from training.sharding import check_fsdp_plugin, consolidated_state_dict, enable_fsdp_on_cpu, strategy
    from training.step import ThreeModeStep, learning_rate, param_groups
    from training.validation import build_val_loader, slam_validation, val_data_config, validate

    check_train_config(cfg)
    out = Path(cfg.out)
    check_run_folder(out)
    if cfg.logging.tensorboard:
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:  # accelerate would skip the tracker silently
            raise ConfigError("key 'logging.tensorboard': the tensorboard package is not installed "
                              "(pip install tensorboard), or set logging.tensorboard=false")

    # ------------------------------------------------------------ run folder, resume
    resolved = config_to_dict(cfg)
    checkpoints = complete_checkpoints(out)
    saved_config = out / "config.yaml"
    previous = run_config_of(checkpoints, saved_config) if checkpoints else None
    if checkpoints and previous is None and not allow_config_change:
        raise ConfigError(f"{out / CHECKPOINT_DIR} holds checkpoints whose run config is gone ({saved_config} and the "
                          "checkpoints' config.json are missing): there is no telling whether this run's config is "
                          "theirs. Use another `out`, or pass --allow-config-change to resume anyway")
    if previous is not None:
        diffs = config_differences(previous, resolved, defaults=config_to_dict(TrainConfig()))
        if diffs and not allow_config_change:
            raise ConfigError(f"{out} holds a run with another config; differing keys: " + "; ".join(diffs)
                              + ". Use another `out`, or pass --allow-config-change to resume anyway")
        if diffs:
            log.warning("resuming with a changed config (--allow-config-change): %s", "; ".join(diffs))

    # Launched as several processes on a machine without an accelerator (e.g. `accelerate launch
    # --multi_gpu --num_processes 2` on a CPU box): accelerate only forms the gloo group with cpu=True.
    cpu_group = not torch.cuda.is_available() and int(os.environ.get("WORLD_SIZE", "1")) > 1
    accelerator = Accelerator(
        cpu=cpu_group,
        mixed_precision=cfg.mixed_precision or None,
        gradient_accumulation_steps=cfg.optim.grad_accum,
        log_with="tensorboard" if cfg.logging.tensorboard else None,
        project_dir=str(out),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=cfg.find_unused_parameters)],
    )
    enable_fsdp_on_cpu(accelerator)
    check_fsdp_plugin(accelerator, cfg.model.grad_checkpointing)
    main_process = accelerator.is_main_process
    rank, world = accelerator.process_index, accelerator.num_processes
    if main_process:
        save_config(cfg, saved_config)
    log.info("run %s: %d process(es) on %s, %s, mixed precision %s", out, world, accelerator.device,
             strategy(accelerator).upper() if world > 1 else "unsharded", accelerator.mixed_precision)

    # ------------------------------------------------------------ data
    # Up front (manifests, tar indexes, one decode per folder), not hours in when a bad frame is drawn.
    report = check_sources(cfg.data)
    log.info("data check: %s", report.summary())
    if cfg.val.sources:
        check_sources(val_data_config(cfg))
    records = index_sources(cfg.data)
    log.info("data: %s", ", ".join(f"{s.name} ({len(r)} sequences)" for s, r in zip(cfg.data.sources, records)))

    def epoch_loader(epoch: int):
        return build_train_loader(cfg.data, rank=rank, world_size=world, epoch=epoch, batch_size=cfg.batch_size,
                                  num_workers=cfg.num_workers, seed=cfg.seed, records=records)

    accum = cfg.optim.grad_accum
    steps_per_epoch = len(epoch_loader(0)) // accum
    if steps_per_epoch < 1:
        raise ConfigError(f"an epoch gives fewer than optim.grad_accum={accum} batches of {cfg.batch_size} x {world} "
                          "sequences: raise the sources' samples_per_epoch")
    total_steps = cfg.max_steps or cfg.epochs * steps_per_epoch
    views = cfg.data.sources[0].num_views
    val_loader = build_val_loader(cfg, rank, world) if cfg.val.sources else None

    # ------------------------------------------------------------ model, optimiser
    model = build_model(cfg)
    step_module = ThreeModeStep(model)
    optimizer = torch.optim.AdamW(param_groups(model, cfg.optim.weight_decay), lr=cfg.optim.lr,
                                  betas=tuple(cfg.optim.betas))
    step_module, optimizer = accelerator.prepare(step_module, optimizer)
    trainable = [p for p in model.parameters() if p.requires_grad]
    state = TrainState()
    set_seed(cfg.seed, device_specific=True)  # seed + process index, as published

    metrics = MetricsLog(out / "metrics.jsonl", main_process)
    lora = cfg.model.lora.rank > 0
    base_sha256 = file_digest(Path(cfg.init))[1] if lora and cfg.init else ""
    resumed = resume(out, checkpoints, accelerator, accelerator.unwrap_model(step_module), optimizer, state,
                     trainable_only=lora)
    if resumed is not None and state.base_sha256 != base_sha256:
        # The checkpoints hold the adapters only: they mean nothing on other base weights.
        raise ConfigError(f"{resumed}: its LoRA adapters were trained on an `init` whose sha256 was "
                          f"{state.base_sha256[:12] or '(none: a random init)'}, and {cfg.init or 'the random init'} "
                          f"is {base_sha256[:12] or '(none)'} now: resume with the same base weights, or another `out`")
    state.base_sha256 = base_sha256
    if resumed is not None:
        log.info("resuming from %s (step %d, epoch %d, batch %d of the epoch)", resumed, state.step, state.epoch,
                 state.micro_batches_in_epoch)
        metrics.truncate_after(state.step)
    elif main_process:
        metrics.truncate_after(-1)  # a fresh run in a folder with an old metrics file
    accelerator.wait_for_everyone()
    if cfg.logging.tensorboard:
        hparams = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in flat_items(resolved).items()}
        accelerator.init_trackers("tensorboard", config=hparams)

    if state.step >= total_steps and (out / "model.safetensors").is_file():
        log.info("run already complete at step %d of %d; nothing to do", state.step, total_steps)
        summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
        accelerator.end_training()
        return summary

    log.info("training %d steps (%d per epoch of %d batches x %d x %d sequences x %d views), from step %d",
             total_steps, steps_per_epoch, steps_per_epoch * accum, cfg.batch_size, world, views, state.step)

    def run_validation() -> dict:
        t0 = time.perf_counter()
        result = validate(accelerator.unwrap_model(step_module), val_loader, cfg, accelerator)
        if cfg.val.slam_sequences:
            result.update(slam_validation(whole_model(accelerator, step_module, model, cfg.model.lora), cfg, accelerator))
        record = {"kind": "val", "step": state.step, "epoch": state.step / steps_per_epoch, **result,
                  "time_s": time.perf_counter() - t0}
        metrics.write(record)
        if cfg.logging.tensorboard:
            accelerator.log({k: v for k, v in result.items() if isinstance(v, (int, float))}, step=state.step)
        log.info("validation at step %d: total %.4g, full-mode AbsRel %.3f (constant depth %.3f), delta1 %.3f (%.3f), "
                 "rot %.2f deg (identity %.2f), trans dir %.2f deg (random 90)%s",
                 state.step, result["val/total"], result["val/full/abs_rel"], result["val/baseline/abs_rel"],
                 result["val/full/delta1"], result["val/baseline/delta1"], result["val/full/rot_err_deg"],
                 result["val/baseline/rot_err_deg"], result["val/full/trans_dir_err_deg"],
                 f"; SLAM ATE {result['val/slam/ate_rmse_m']:.4f} (static camera {result['val/slam/static_ate_rmse_m']:.4f})"
                 if "val/slam/ate_rmse_m" in result else "")
        return result

    if val_loader is not None and cfg.val.at_start and state.step == 0:
        run_validation()  # the initial weights: "before" of a fine-tuning run

    # ------------------------------------------------------------ the loop
    bar = progress(total=total_steps, initial=state.step, desc="train", disable=not main_process, leave=True)
    window = new_log_window()
    last_val = None
    last_saved = state.step if resumed is not None else -1
    curve_drawn = -math.inf  # the first checkpoint draws loss_curve.png
    with StopSignals() as stop:  # SIGTERM / SIGUSR1: checkpoint at the next step boundary, exit 143
        while state.step < total_steps:
            loader = epoch_loader(state.epoch)
            loader.load_state_dict({**loader.state_dict(), "batches_consumed": state.micro_batches_in_epoch})
            batches = stop.track(iter(loader))
            limit = steps_per_epoch * accum
            while state.micro_batches_in_epoch < limit and state.step < total_steps:
                lr = learning_rate(state.step / steps_per_epoch, cfg.optim.lr, cfg.optim.min_lr, cfg.optim.warmup_epochs,
                                   total_steps / steps_per_epoch)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                update_ok = True
                for _ in range(accum):
                    t_wait = time.perf_counter()
                    batch = to_device(next(batches), accelerator.device)
                    window["wait"] += time.perf_counter() - t_wait
                    if "bad_frames" in batch:  # frames replaced because they did not decode (data.skip_bad_frames)
                        window["bad_frames"] += int(batch["bad_frames"].sum())
                    state.micro_batches_in_epoch += 1
                    with accelerator.accumulate(step_module):
                        outputs = step_module(batch["images"])
                        with torch.autocast(device_type=accelerator.device.type, enabled=False):
                            outputs = {m: {k: v.float() for k, v in o.items() if k != "map_tokens"}
                                       for m, o in outputs.items()}
                            total, logs = three_mode_loss(outputs, batch, cfg.loss)
                        if state.step in cfg.fault.nan_loss_steps and main_process:
                            total = total * float("nan")
                        if all_finite(accelerator, total):
                            accelerator.backward(total)
                            for k, v in logs.items():
                                window["sums"][k] = window["sums"].get(k, 0.0) + v
                            window["n"] += 1
                        else:
                            update_ok = False
                            log.warning("step %d (rank %d): non-finite loss on sequences %s; skipping the update",
                                        state.step, rank, batch["sequence_id"])
                if not accelerator.sync_gradients:
                    raise TrainingError("internal: the optimizer step fell off a gradient-accumulation boundary")
                if update_ok:
                    if cfg.fault.save_first_step_grads and state.step == 0:
                        save_grads(out / "first_step_grads.safetensors", model, main_process)
                    grad_norm = accelerator.clip_grad_norm_(trainable, cfg.optim.clip_grad or float("inf"))
                    if torch.isfinite(grad_norm):
                        optimizer.step()
                        window["grad_norm"] += float(grad_norm)
                        window["updates"] += 1
                    else:
                        update_ok = False
                        log.warning("step %d: non-finite gradient norm (%s); skipping the update", state.step, float(grad_norm))
                optimizer.zero_grad(set_to_none=True)
                state.step += 1
                state.samples_seen += cfg.batch_size * world * accum
                window["samples"] += cfg.batch_size * world * accum
                if update_ok:
                    state.consecutive_skips = 0
                else:
                    state.skipped_steps += 1
                    state.consecutive_skips += 1
                    if state.consecutive_skips >= cfg.max_consecutive_skips:
                        raise TrainingError(f"{state.consecutive_skips} consecutive steps with a non-finite loss or gradient "
                                            f"(last: step {state.step - 1}); stopping. The last complete checkpoint is "
                                            f"step {last_saved} in {out / CHECKPOINT_DIR}")
                bar.update(1)

                # -------------------------------------------------------- logging
                if state.step % cfg.logging.log_every == 0 or state.step == total_steps:
                    elapsed = time.perf_counter() - window["t0"]
                    names = sorted(window["sums"])
                    local = torch.tensor([float(window["sums"][k]) / max(window["n"], 1) for k in names] or [0.0],
                                         dtype=torch.float64, device=accelerator.device)
                    mean = accelerator.reduce(local, reduction="mean")
                    record = {"kind": "train", "step": state.step, "epoch": state.step / steps_per_epoch, "lr": lr,
                              **{f"loss/{k}": float(mean[i]) for i, k in enumerate(names)},
                              "grad_norm": window["grad_norm"] / max(window["updates"], 1),
                              "samples_per_s": window["samples"] / elapsed, "frames_per_s": window["samples"] * views / elapsed,
                              "data_wait_share": window["wait"] / elapsed, "peak_memory_mb": peak_memory_mb(accelerator.device),
                              "skipped_steps": state.skipped_steps, "bad_frames": window["bad_frames"]}
                    metrics.write(record)
                    if cfg.logging.tensorboard:
                        accelerator.log({k: v for k, v in record.items() if k != "kind"}, step=state.step)
                    if "loss/total" in record:
                        bar.set_postfix(loss=f"{record['loss/total']:.4g}", samples_s=f"{record['samples_per_s']:.2f}")
                    window = new_log_window()

                # -------------------------------------------------------- eval, checkpoint
                stopping = stop_requested(accelerator, stop)
                if (val_loader is not None and cfg.eval_every and state.step % cfg.eval_every == 0
                        and state.step < total_steps and not stopping):
                    last_val = run_validation()
                if state.step % cfg.save_every == 0 or state.step == total_steps or stopping:
                    state.loader = loader.state_dict()
                    save_checkpoint(accelerator, out, state, cfg.checkpoint.keep_last, accelerator.unwrap_model(step_module),
                                    optimizer, trainable_only=lora, config=resolved)
                    last_saved = state.step
                    # the curve follows the checkpoints, at most once a minute: drawing it takes
                    # ~0.3 s, most of a short run's checkpoint time; a stop and the end of a run
                    # always draw it
                    if main_process and (stopping or time.monotonic() - curve_drawn >= CURVE_EVERY_S):
                        write_loss_curve(out / "metrics.jsonl", out / "loss_curve.png")
                        curve_drawn = time.monotonic()
                if stopping and state.step < total_steps:
                    bar.close()
                    raise StopRequested(f"{stop.received or 'a stop signal'} received: stopped after step {state.step} "
                                        f"of {total_steps} with its checkpoint written ({out / CHECKPOINT_DIR}); "
                                        "rerun the same command to resume there")
            if state.micro_batches_in_epoch >= limit:
                state.epoch += 1
                state.micro_batches_in_epoch = 0
        bar.close()

    # ------------------------------------------------------------ the end
    if val_loader is not None:
        last_val = run_validation()
    # Never "done" with weights that are not numbers: nothing is written as the run's result.
    # The weights whole on the main process (gathered from the parts under FSDP), checked there.
    whole = consolidated_state_dict(accelerator, accelerator.unwrap_model(step_module))
    final_state = {k.removeprefix("model."): v for k, v in whole.items()}
    if lora:  # the plain model: adapters folded into the weights they adapt
        final_state = merge_lora_state_dict(final_state, cfg.model.lora)
    non_finite = non_finite_tensors(final_state) if main_process else []
    if int(accelerator.reduce(torch.tensor([float(len(non_finite))], device=accelerator.device), reduction="sum")):
        non_finite = non_finite or ["(found on the main process)"]
        raise TrainingError(f"the weights after step {state.step} hold NaN or inf ({', '.join(non_finite[:3])}); "
                            f"out/model.safetensors not written. The last checkpoint is step {last_saved}")
    checked = ("val/total", "val/full/loss", "val/full/abs_rel")  # the others may be undefined (no translation)
    bad = [k for k in checked if last_val is not None and not math.isfinite(float(last_val.get(k, 0.0)))]
    if bad:
        raise TrainingError(f"the final validation is not finite ({', '.join(bad)}): the weights do not give "
                            f"numbers on held-out data; out/model.safetensors not written")
    if main_process:
        save_model(model, out / "model.safetensors", state_dict=final_state)
        write_loss_curve(out / "metrics.jsonl", out / "loss_curve.png")
    from training.curves import read_metrics

    train_records = [r for r in read_metrics(out / "metrics.jsonl") if r.get("kind") == "train"] if main_process else []
    summary = {"steps": state.step, "epochs": state.step / steps_per_epoch, "samples_seen": state.samples_seen,
               "skipped_steps": state.skipped_steps, "processes": world,
               "parameters": sum(p.numel() for p in model.parameters()),  # the adapters included (LoRA)
               "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
               "first_loss": train_records[0].get("loss/total") if train_records else None,
               "last_loss": train_records[-1].get("loss/total") if train_records else None,
               "validation": last_val, "model": str(out / "model.safetensors")}
    if main_process:
        atomic_write_json(out / "summary.json", summary)
        log.info("done: %d steps, loss %s -> %s; weights %s, curve %s", state.step, summary["first_loss"],
                 summary["last_loss"], out / "model.safetensors", out / "loss_curve.png")
    accelerator.wait_for_everyone()
    accelerator.end_training()
    return summary


# ---------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="a YAML under configs/train/")
    parser.add_argument("overrides", nargs="*", help="key=value overrides of TrainConfig")
    parser.add_argument("--allow-config-change", action="store_true",
                        help="resume a run although its config changed (the differing keys are logged)")
    add_logging_args(parser)
    args = parser.parse_intermixed_args(argv)
    rank = int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0")))
    # Other processes log warnings only (every message would appear once per process).
    setup_logging(args.quiet or rank != 0, args.verbose and rank == 0)
    from slamformer.checkpoint import CheckpointError
    from training.data.reader import BadFrameLimit

    # Under `accelerate launch` every process fails the same way on a config error: only process 0
    # says so (the launcher then adds its own ChildFailedError report and exits 1 whatever the
    # code: torch's elastic agent does not pass a child's exit code on). Other errors may be one
    # process's own (its shard of the data), so every process reports those, naming itself.
    prefix = f"train (process {rank})" if int(os.environ.get("WORLD_SIZE", "1")) > 1 else "train"

    def fail(code: int, message: str, every_process: bool = True) -> None:
        if rank == 0 or every_process:
            print(f"{prefix}: {message}", file=sys.stderr)
        sys.exit(code)

    try:
        cfg = load_config(TrainConfig, args.config, args.overrides)
        train(cfg, allow_config_change=args.allow_config_change)
    except (ConfigError, CheckpointError) as exc:
        fail(2, str(exc), every_process=False)
    except (TrainingError, BadFrameLimit) as exc:
        fail(1, str(exc), every_process=False)
    except StopRequested as exc:
        fail(143, str(exc), every_process=False)
    except KeyboardInterrupt:
        fail(130, "interrupted; rerun the same command to resume from the last complete checkpoint", every_process=False)
    except (ValueError, OSError) as exc:  # bad data (missing shard, bad manifest), full disk, ...
        fail(1, error_line(exc))


def error_line(exc: BaseException) -> str:
    """One line for an error, also one re-raised from a DataLoader worker (whose message carries
    the worker's whole traceback: its last line is the error itself)."""
    text = str(exc).strip()
    if "Original Traceback" in text:
        return text.splitlines()[-1]
    return f"{type(exc).__name__}: {text}"


if __name__ == "__main__":
    main()
