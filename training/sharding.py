"""What the trainer needs to know about a sharded (FSDP2) model, and nothing else.

The strategy comes from the accelerate config (`distributed_type: FSDP`, `fsdp_version: 2`;
`configs/accelerate/fsdp_*.yaml`): `accelerator.prepare` shards the model (`fully_shard` per
`Block`, then the root) and the loop is the same for DDP and FSDP. Only saving and loading
differ, and they go through this module:

- `local(t)`: this process's part of a parameter / optimizer tensor (a DTensor under FSDP);
- `load_local_shards` / `optimizer_to_param_layout`: a checkpoint's parts back in place;
- `consolidated_state_dict`: the whole model on the main process (the final weights, SLAM
  validation), gathered from the parts; the optimizer state is never gathered.

`enable_fsdp_on_cpu` exists because accelerate (1.16) turns FSDP on only for accelerator
devices: on a CPU machine it sets up a gloo group as MULTI_CPU and ignores the FSDP plugin,
although FSDP2's `fully_shard` runs over gloo. The tests (and a user checking a config on a
laptop) use that: the same accelerate code path as on GPUs, the process group on CPU.
"""
from __future__ import annotations

import os

import torch


def enable_fsdp_on_cpu(accelerator) -> None:
    """Under an FSDP accelerate config on CPU processes, give the accelerator state the FSDP
    plugin accelerate built from the config's environment (it keeps it only on GPUs)."""
    from accelerate.state import PartialState
    from accelerate.utils import DistributedType, FullyShardedDataParallelPlugin

    wanted = os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true"
    if wanted and accelerator.state.distributed_type == DistributedType.MULTI_CPU:
        plugin = FullyShardedDataParallelPlugin()
        if accelerator.mixed_precision != "no":  # what accelerate does with the plugin on GPUs
            plugin.set_mixed_precision(accelerator.mixed_precision)
        # Both shared states: an AcceleratorState built later (prepare builds some) copies the
        # PartialState's distributed_type over its own.
        PartialState._shared_state["distributed_type"] = DistributedType.FSDP
        accelerator.state.distributed_type = DistributedType.FSDP
        accelerator.state.fsdp_plugin = plugin


def strategy(accelerator) -> str:
    """'fsdp' when the model is sharded over processes, else 'ddp' (also one process)."""
    from accelerate.utils import DistributedType

    return "fsdp" if accelerator.distributed_type == DistributedType.FSDP else "ddp"


def check_fsdp_plugin(accelerator, model_checkpointing: bool) -> None:
    """Refuse FSDP set-ups the trainer does not support, before anything is sharded."""
    from slamformer.core.config import ConfigError

    if strategy(accelerator) != "fsdp":
        return
    import warnings

    # FSDP2 warns once per output that ThreeModeStep returns views (an in-place op on one would
    # skip its all-gather hook). Nothing writes into the outputs in place: the loss reads them
    # (and the first step's gradients equal DDP's, tests/test_train_fsdp.py).
    warnings.filterwarnings("ignore", message=r"FSDP2-wrapped module .* returned a view tensor")
    plugin = accelerator.state.fsdp_plugin
    if plugin.fsdp_version != 2:
        raise ConfigError("the accelerate config asks for FSDP version 1: set fsdp_version: 2 in its fsdp_config "
                          "(the trainer's sharded checkpoints are FSDP2's DTensor parts)")
    if plugin.activation_checkpointing and model_checkpointing:
        raise ConfigError("activation checkpointing is on twice: in the accelerate config (fsdp_activation_checkpointing) "
                          "and in the train config (model.grad_checkpointing); turn one off (the shipped FSDP configs "
                          "leave it to model.grad_checkpointing, which also covers the heads)")


def is_dtensor(t) -> bool:
    from torch.distributed.tensor import DTensor

    return isinstance(t, DTensor)


def local(t: torch.Tensor) -> torch.Tensor:
    """This process's part of `t` (the whole of a plain tensor)."""
    return t.to_local() if is_dtensor(t) else t


def local_state_dict(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: local(v) for k, v in module.state_dict().items()}


@torch.no_grad()
def load_local_shards(module: torch.nn.Module, tensors: dict[str, torch.Tensor],
                      keys: set[str] | None = None) -> tuple[list, list]:
    """Copy saved parts into the module's own (sharded) tensors (those named in `keys`, default
    all), in place; returns (missing, mismatched) names. Same process count and layout as when
    saved, which the caller checked."""
    own = {k: v for k, v in module.state_dict().items() if keys is None or k in keys}
    missing = sorted(set(own) - set(tensors))
    mismatched = sorted(k for k in set(own) & set(tensors) if local(own[k]).shape != tensors[k].shape)
    mismatched += sorted(set(tensors) - set(own))
    if not missing and not mismatched:
        for k, v in own.items():
            local(v).copy_(tensors[k])
    return missing, mismatched


def optimizer_to_param_layout(optimizer) -> None:
    """After `optimizer.load_state_dict` of saved parts: each state tensor shaped like its
    parameter's part becomes a DTensor laid out like the parameter (torch loads it as a plain
    tensor, which the step cannot mix with DTensor parameters)."""
    from torch.distributed.tensor import DTensor

    for group in optimizer.param_groups:
        for p in group["params"]:
            if not is_dtensor(p):
                continue
            state = optimizer.state.get(p, {})
            for name, value in list(state.items()):
                if torch.is_tensor(value) and not is_dtensor(value) and value.shape == p.to_local().shape \
                        and value.dim() > 0:
                    state[name] = DTensor.from_local(value, p.device_mesh, p.placements, run_check=False,
                                                     shape=p.shape, stride=p.stride())


def consolidated_state_dict(accelerator, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The whole module's state on the main process (CPU tensors), {} on the others. Under
    FSDP every process must call it (the parts are gathered one tensor at a time)."""
    if strategy(accelerator) == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        return get_model_state_dict(module, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    if not accelerator.is_main_process:
        return {}
    return {k: v.detach().to("cpu") for k, v in module.state_dict().items()}


def full_tensor(t: torch.Tensor) -> torch.Tensor:
    """The whole of `t` on every process (a collective for a DTensor)."""
    return t.full_tensor() if is_dtensor(t) else t
