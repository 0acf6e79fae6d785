"""The trainer's resumable checkpoints: safe formats only, every file hashed, verified on resume.

A checkpoint folder `checkpoints/step-NNNNNNNN/` holds

    model.safetensors        the trained module's weights (the `ThreeModeStep`: keys `model.*`)
    optimizer.safetensors    every tensor of the optimizer's state (`state.<param>.<name>`)
    optimizer.json           the rest of it: param groups (hyper-parameters, param ids), non-tensor state
    rng-<rank>.safetensors   per process: torch CPU (and CUDA) generator states, numpy's MT19937 keys
    rng-<rank>.json          per process: numpy's position / gaussian cache, Python's `random` state
    trainer_state.json       the loop's position (`train.TrainState`: step, epoch, loader position, ...)
    scaler.json              the fp16 grad scaler's state (only under fp16 mixed precision)
    COMPLETE                 written last: format, step, epoch and the sha256 of every file above

Nothing is read with pickle (a run folder someone sent you cannot run code on resume), and a
folder is read only when every file it lists matches its hash: a damaged newest checkpoint is
skipped (the caller logs the file and takes the previous one). This replaces
`accelerator.save_state`, whose optimizer, RNG and custom-object files are pickles and whose
custom objects are read back with `weights_only=False`.

Under DDP every process holds the same model and optimizer: process 0 writes them, every
process writes its own RNG files, process 0 hashes the folder. Under FSDP each process holds a
part of them and writes it itself, so nothing is gathered on one process:

    model-<rank>.safetensors, optimizer-<rank>.safetensors, optimizer-<rank>.json

(`training.sharding`: the local parts of the DTensors, exactly as the process holds them).
The marker records the strategy and the process count; a checkpoint is resumed only by the
same strategy (and, sharded, the same count), else the run stops saying what to do.

With LoRA (`trainable_only`) the model files hold the trainable parameters only (the adapters):
the frozen rest is the run's `init` (or its seeded random init), rebuilt at every start.
"""
from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from datagen.manifest import file_digest
from slamformer.checkpoint import check_written_safetensors, non_finite_tensors
from slamformer.core.io import atomic_write_json

FORMAT = "slamformer-train-checkpoint/1"
MARKER = "COMPLETE"
MODEL_FILE = "model.safetensors"
OPTIMIZER_TENSORS = "optimizer.safetensors"
OPTIMIZER_JSON = "optimizer.json"
TRAINER_STATE = "trainer_state.json"
SCALER_JSON = "scaler.json"


class CheckpointUnusable(RuntimeError):
    """A checkpoint folder that must not be resumed from (the message names the file and why)."""


class WrongStrategy(RuntimeError):
    """A whole checkpoint written under another strategy / process count than this run's
    (every checkpoint of the run folder is: resuming stops instead of trying older ones)."""


def model_files(strategy: str, rank: int) -> tuple[str, str, str]:
    """(model, optimizer tensors, optimizer JSON) file names of one process's part."""
    if strategy == "fsdp":
        return f"model-{rank}.safetensors", f"optimizer-{rank}.safetensors", f"optimizer-{rank}.json"
    return MODEL_FILE, OPTIMIZER_TENSORS, OPTIMIZER_JSON


def _save(tensors: dict[str, torch.Tensor], path: Path) -> None:
    save_file(tensors, str(path))
    check_written_safetensors(path)  # whole before it is hashed


def _tensors(d: dict) -> dict[str, torch.Tensor]:
    # safetensors wants contiguous CPU tensors; a clone keeps views of one storage apart.
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in d.items()}


# ---------------------------------------------------------------- optimizer
def split_optimizer_state(state_dict: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """torch `Optimizer.state_dict()` -> (tensors, JSON-able rest). Inverse: `join_optimizer_state`."""
    tensors: dict[str, torch.Tensor] = {}
    plain_state: dict[str, dict] = {}
    for pid, entry in state_dict["state"].items():
        plain = {}
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{pid}.{name}"] = value
            else:
                plain[name] = value
        plain_state[str(pid)] = plain
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in state_dict["param_groups"]]
    return _tensors(tensors), {"state": plain_state, "param_groups": groups}


def join_optimizer_state(tensors: dict[str, torch.Tensor], rest: dict) -> dict:
    state: dict[int, dict] = {int(pid): dict(plain) for pid, plain in rest["state"].items()}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    groups = []
    for g in rest["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


# ---------------------------------------------------------------- RNG
def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    """Every generator a training step draws from: torch CPU / CUDA, numpy's global, Python's."""
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda.{i}"] = s
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["numpy_keys"] = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    version, internal, gauss_next = random.getstate()
    plain = {"numpy": {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "python": {"version": version, "state": list(internal), "gauss_next": gauss_next}}
    return _tensors(tensors), plain


def set_rng_state(tensors: dict[str, torch.Tensor], plain: dict) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    cuda = [tensors[k] for k in sorted((k for k in tensors if k.startswith("torch_cuda.")), key=lambda k: int(k[11:]))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    n = plain["numpy"]
    np.random.set_state((n["kind"], tensors["numpy_keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = plain["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


def rng_files(rank: int) -> tuple[str, str]:
    return f"rng-{rank}.safetensors", f"rng-{rank}.json"


# ---------------------------------------------------------------- write
def model_state(module: torch.nn.Module, trainable_only: bool) -> dict[str, torch.Tensor]:
    """What a checkpoint holds of the module: all of its state, or its trainable parameters."""
    state = module.state_dict()
    if not trainable_only:
        return state
    keep = {n for n, p in module.named_parameters() if p.requires_grad}
    return {k: v for k, v in state.items() if k in keep}


def write_files(folder: Path, *, rank: int, main_process: bool, module: torch.nn.Module, optimizer,
                trainer_state: dict, scaler=None, strategy: str = "ddp", trainable_only: bool = False) -> None:
    """This process's files of a checkpoint into `folder` (the caller renames the folder when
    every process is done and `write_marker` has run). A failed write (a full disk) is an
    OSError naming the folder; the previous checkpoints are untouched."""
    from safetensors import SafetensorError

    try:
        _write_files(folder, rank=rank, main_process=main_process, module=module, optimizer=optimizer,
                     trainer_state=trainer_state, scaler=scaler, strategy=strategy, trainable_only=trainable_only)
    except SafetensorError as exc:  # the library's own type for an IO error underneath
        raise OSError(f"{folder}: the checkpoint could not be written ({exc}); the previous complete "
                      "checkpoints are untouched") from None
    except OSError as exc:
        raise OSError(f"{folder}: the checkpoint could not be written ({exc.strerror or exc}); the previous "
                      "complete checkpoints are untouched") from None


def _write_files(folder: Path, *, rank: int, main_process: bool, module: torch.nn.Module, optimizer,
                 trainer_state: dict, scaler=None, strategy: str = "ddp", trainable_only: bool = False) -> None:
    from training.sharding import local

    folder.mkdir(parents=True, exist_ok=True)
    rng_tensors, rng_plain = rng_state()
    rng_st, rng_js = rng_files(rank)
    _save(rng_tensors, folder / rng_st)
    atomic_write_json(folder / rng_js, rng_plain)
    if strategy == "fsdp" or main_process:  # sharded: every process its part; else process 0 the whole
        model_st, opt_st, opt_js = model_files(strategy, rank)
        _save(_tensors({k: local(v) for k, v in model_state(module, trainable_only).items()}), folder / model_st)
        opt_state = optimizer.state_dict()
        opt_state = {**opt_state, "state": {pid: {k: local(v) if torch.is_tensor(v) else v for k, v in entry.items()}
                                            for pid, entry in opt_state["state"].items()}}
        opt_tensors, opt_rest = split_optimizer_state(opt_state)
        _save(opt_tensors, folder / opt_st)
        atomic_write_json(folder / opt_js, opt_rest)
    if not main_process:
        return
    atomic_write_json(folder / TRAINER_STATE, trainer_state)
    if scaler is not None:
        atomic_write_json(folder / SCALER_JSON, scaler.state_dict())


def write_marker(folder: Path, step: int, epoch: int, strategy: str = "ddp", processes: int = 1) -> None:
    """The marker, last: the hash of every file in the folder (all processes' files written)."""
    files = {p.name: file_digest(p)[1] for p in sorted(folder.iterdir()) if p.is_file() and p.name != MARKER}
    atomic_write_json(folder / MARKER, {"format": FORMAT, "step": step, "epoch": epoch, "strategy": strategy,
                                        "processes": processes, "files": files})


STRATEGY_CONFIGS = {"ddp": "a DDP or one-process accelerate config (e.g. configs/accelerate/cpu_2proc.yaml, "
                           "8gpu_bf16.yaml)",
                    "fsdp": "an FSDP accelerate config (distributed_type: FSDP, e.g. configs/accelerate/"
                            "fsdp_cpu_2proc.yaml, fsdp_8gpu_bf16.yaml)"}


def check_strategy(folder: Path, marker: dict, strategy: str, processes: int) -> None:
    """`WrongStrategy` when the checkpoint was written under another strategy (or, sharded,
    another process count) than this run's, saying how to resume it."""
    saved = marker.get("strategy", "ddp")
    saved_processes = marker.get("processes", 1)
    if saved not in ("ddp", "fsdp") or not isinstance(saved_processes, int) or saved_processes < 1:
        raise CheckpointUnusable(f"{folder / MARKER}: unknown strategy {saved!r} / process count {saved_processes!r}")
    if saved != strategy:
        what = {"ddp": "a DDP run (the whole model and optimizer in one file)",
                "fsdp": f"an FSDP run over {saved_processes} processes (each process's part in its own files)"}[saved]
        this_run = "FSDP" if strategy == "fsdp" else ("DDP" if processes > 1 else "one process, unsharded")
        raise WrongStrategy(f"{folder}: written by {what}, and this run is {this_run}. Resume it with "
                            f"{STRATEGY_CONFIGS[saved]}{f' of {saved_processes} processes' if saved == 'fsdp' else ''}, "
                            "or give this run another `out`")
    if strategy == "fsdp" and saved_processes != processes:
        raise WrongStrategy(f"{folder}: written by an FSDP run over {saved_processes} processes, and this run has "
                            f"{processes}: the parts are laid out per process. Resume it with {saved_processes} "
                            "processes (accelerate launch --num_processes), or give this run another `out`")


# ---------------------------------------------------------------- verify, read
def verify(folder: Path, rank: int, strategy: str = "ddp", processes: int = 1) -> dict:
    """The folder's marker when every file it lists matches its hash and the files this process
    needs are listed; else `CheckpointUnusable` naming the file and the problem (or
    `WrongStrategy`: `check_strategy`)."""
    try:
        marker = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointUnusable(f"{folder / MARKER}: unreadable ({exc})") from None
    if not isinstance(marker, dict) or marker.get("format") != FORMAT or not isinstance(marker.get("files"), dict):
        legacy = [p.name for p in folder.glob("*.pkl")] + [p.name for p in folder.glob("*.bin")]
        what = (f"an older accelerate save_state checkpoint ({', '.join(sorted(legacy))}: pickle, not read)"
                if legacy else f"not a {FORMAT} marker")
        raise CheckpointUnusable(f"{folder}: {what}")
    check_strategy(folder, marker, strategy, processes)
    needed = [*model_files(strategy, rank), TRAINER_STATE, *rng_files(rank)]
    for name in needed:
        if name not in marker["files"]:
            raise CheckpointUnusable(f"{folder / name}: not recorded in its {MARKER} (missing from the checkpoint)")
    for name, digest in marker["files"].items():
        path = folder / name
        if not path.is_file():
            raise CheckpointUnusable(f"{path}: missing")
        if file_digest(path)[1] != digest:
            raise CheckpointUnusable(f"{path}: its sha256 differs from the one recorded when it was written (damaged)")
    return marker


def read_files(folder: Path, *, rank: int, module: torch.nn.Module, optimizer, scaler=None,
               strategy: str = "ddp", trainable_only: bool = False) -> dict:
    """Load a verified checkpoint into `module`, `optimizer`, the RNGs (and `scaler`); returns the
    trainer state. Raises `CheckpointUnusable` when something in it does not fit the run."""
    from training.sharding import load_local_shards, optimizer_to_param_layout

    model_st, opt_st, opt_js = model_files(strategy, rank)
    try:
        weights = load_file(str(folder / model_st))
        bad = non_finite_tensors(weights)
        if bad:
            raise CheckpointUnusable(f"{folder / model_st}: non-finite values in {', '.join(bad[:3])}")
        expected = set(model_state(module, trainable_only))
        if strategy == "fsdp":
            missing, unexpected = load_local_shards(module, weights, expected)
        else:
            missing, unexpected = module.load_state_dict(weights, strict=False)
            missing = sorted(set(missing) & expected)  # the frozen rest (LoRA) is the run's init
        if missing or unexpected:
            raise CheckpointUnusable(f"{folder / model_st}: does not match the model (missing {list(missing)[:3]}, "
                                     f"unexpected or mis-shaped {list(unexpected)[:3]})")
        opt_rest = json.loads((folder / opt_js).read_text())
        optimizer.load_state_dict(join_optimizer_state(load_file(str(folder / opt_st)), opt_rest))
        optimizer_to_param_layout(optimizer)
        rng_st, rng_js = rng_files(rank)
        set_rng_state(load_file(str(folder / rng_st)), json.loads((folder / rng_js).read_text()))
        if scaler is not None and (folder / SCALER_JSON).is_file():
            scaler.load_state_dict(json.loads((folder / SCALER_JSON).read_text()))
        return json.loads((folder / TRAINER_STATE).read_text())
    except CheckpointUnusable:
        raise
    except (OSError, ValueError, KeyError, RuntimeError) as exc:  # a hash-valid file that does not fit this run
        raise CheckpointUnusable(f"{folder}: cannot be loaded into this run ({type(exc).__name__}: {exc})") from None
