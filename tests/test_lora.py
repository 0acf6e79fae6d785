"""LoRA fine-tuning (`training.lora`, `model.lora`): adapters start at the base model, only they
train (their count by hand), the merged plain model gives the adapted model's outputs, the
trainer's checkpoints hold the adapters only and resume exactly, the final `model.safetensors`
is the plain merged model, a changed base under the adapters is refused, and the memory planner
counts the adapters as the trainable part."""
from __future__ import annotations

import fnmatch
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from slamformer.checkpoint import load_pretrained, save_model
from slamformer.core.config import ConfigError
from slamformer.model import SLAMFormer
from test_train import dataset, metrics, run, train_cmd, write_config  # noqa: F401 (dataset: the fixture)
from training.config import LoRAConfig, ModelConfig, TrainConfig
from training.lora import LoRALinear, apply_lora, merge_lora_state_dict, set_trainable_parts
from training.step import ThreeModeStep

TARGETS = ["decoder.*.attn.*", "decoder.*.mlp.*", "*_decoder.blocks.*"]


def three_modes(model, images) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        out = ThreeModeStep(model.eval())(images)
    return {f"{m}/{k}": o[k] for m, o in out.items() for k in ("local_points", "conf", "camera_poses")}


def hand_count(rank: int, targets: list[str]) -> tuple[int, int]:
    """(layers, adapter parameters) from a fresh model's names: r * (in + out) per matched nn.Linear."""
    model = SLAMFormer("tiny")
    layers = [m for n, m in model.named_modules()
              if type(m) is torch.nn.Linear and any(fnmatch.fnmatchcase(n, p) for p in targets)]
    return len(layers), sum(rank * (m.in_features + m.out_features) for m in layers)


def test_adapters_start_at_the_base_model_and_merge_into_its_weights():
    torch.manual_seed(0)
    model = SLAMFormer("tiny")
    images = torch.rand(1, 4, 3, 42, 56)
    base = three_modes(model, images)
    cfg = LoRAConfig(rank=4, alpha=8.0, targets=TARGETS)
    apply_lora(model, cfg)
    start = three_modes(model, images)
    for k in base:  # B = 0: the adapted model is the base model, exactly
        assert torch.equal(start[k], base[k]), k
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n.endswith("lora_b"):
                p.normal_(0.0, 0.2)
    adapted = three_modes(model, images)
    plain = SLAMFormer("tiny")
    plain.load_state_dict(merge_lora_state_dict(model.state_dict(), cfg))  # strict: the plain keys exactly
    merged = three_modes(plain, images)
    for k in base:
        scale = adapted[k].abs().max()
        assert (merged[k] - adapted[k]).abs().max() <= 1e-5 * scale + 1e-6, k
    # ... and the adapters did change the outputs (the comparison above is not of two base models)
    assert (adapted["full/local_points"] - base["full/local_points"]).abs().max() > 1e-2


def test_only_the_adapters_train_and_are_counted_by_hand():
    layers, adapters = hand_count(4, TARGETS)
    assert layers == 28  # tiny: 4 linears x (4 decoder blocks + 3 head decoders' blocks)
    model = SLAMFormer("tiny")
    line = set_trainable_parts(model, ModelConfig(size="tiny", lora=LoRAConfig(rank=4, targets=TARGETS)))
    trainable = {n: p for n, p in model.named_parameters() if p.requires_grad}
    assert all(n.endswith((".lora_a", ".lora_b")) for n in trainable)
    assert sum(p.numel() for p in trainable.values()) == adapters and "28 linear layers" in line
    assert sum(isinstance(m, LoRALinear) for m in model.modules()) == 28
    # The base keys are unchanged: a LoRA model's state dict is the plain one plus the adapters.
    assert set(model.state_dict()) - set(trainable) == set(SLAMFormer("tiny").state_dict())
    with pytest.raises(ConfigError, match="model.lora.*match no linear layer"):
        set_trainable_parts(SLAMFormer("tiny"), ModelConfig(lora=LoRAConfig(rank=4, targets=["decoder.*.atn.*"])))


def test_the_memory_planner_counts_the_adapters():
    from slamformer.core.config import load_config
    from training.memory import MB, estimate

    tiny = Path(__file__).resolve().parents[1] / "configs" / "train" / "tiny.yaml"
    full = estimate(load_config(TrainConfig, tiny, ["model.freeze_encoder=false"]), views=4, resolution=(56, 42))
    lora = estimate(load_config(TrainConfig, tiny, ["model.lora.rank=4", f"model.lora.targets={TARGETS}"]),
                    views=4, resolution=(56, 42))
    _, adapters = hand_count(4, TARGETS)
    assert lora.trainable == adapters and lora.parameters == full.parameters + adapters
    assert lora.grads_mb == pytest.approx(4 * adapters / MB)
    assert lora.optimizer_mb < 0.1 * full.optimizer_mb


@pytest.mark.slow
def test_a_lora_run_checkpoints_adapters_resumes_exactly_and_ends_merged(tmp_path, dataset):
    torch.manual_seed(7)
    init = tmp_path / "init.safetensors"
    save_model(SLAMFormer("tiny"), init)
    cfg = write_config(tmp_path / "cfg.yaml", dataset, validation=False, max_steps=4, save_every=2, init=str(init),
                       model={"size": "auto", "lora": {"rank": 4, "alpha": 8.0, "targets": TARGETS}},
                       optim={"lr": 1e-2, "min_lr": 1e-4, "warmup_epochs": 0.0})
    out = tmp_path / "run"
    r = run(train_cmd(cfg))
    assert r.returncode == 0, r.stderr[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trainable_parameters"] == hand_count(4, TARGETS)[1]

    # Checkpoints hold the adapters only (the frozen base is `init`).
    last = out / "checkpoints" / "step-00000004"
    adapters = load_file(str(last / "model.safetensors"))
    assert len(adapters) == 56 and all(k.endswith((".lora_a", ".lora_b")) for k in adapters)

    # The final weights are the plain model: the base keys, the untargeted tensors bit-identical
    # to init, the targeted weights moved; and its outputs are those of init + the adapters.
    final, report = load_pretrained(out / "model.safetensors")
    assert report.missing == [] and report.unexpected == []
    base_sd, final_sd = load_file(str(init)), load_file(str(out / "model.safetensors"))
    assert final_sd.keys() == base_sd.keys()
    targeted = {k[len("model."):-len("lora_a")] + "weight" for k in adapters if k.endswith("lora_a")}
    for k in base_sd:
        assert torch.equal(final_sd[k], base_sd[k]) == (k not in targeted), k
    adapted, _ = load_pretrained(init)
    apply_lora(adapted, LoRAConfig(rank=4, alpha=8.0, targets=TARGETS))
    missing, unexpected = adapted.load_state_dict({k[len("model."):]: v for k, v in adapters.items()}, strict=False)
    assert not unexpected and all(not k.endswith(("lora_a", "lora_b")) for k in missing)
    images = torch.rand(1, 4, 3, 42, 56, generator=torch.Generator().manual_seed(1))
    want, got = three_modes(adapted, images), three_modes(final, images)
    for k in want:
        assert (got[k] - want[k]).abs().max() <= 1e-5 * want[k].abs().max() + 1e-6, k

    # Resume from the step-2 adapters: the same final weights, bit for bit.
    reference = dict(final_sd)
    shutil.rmtree(last)
    (out / "model.safetensors").unlink()
    r = run(train_cmd(cfg))
    assert r.returncode == 0, r.stderr[-4000:]
    resumed = load_file(str(out / "model.safetensors"))
    assert all(torch.equal(resumed[k], reference[k]) for k in reference)
    assert [m["step"] for m in metrics(out)] == [1, 2, 3, 4]

    # Other base weights under the same path: the adapters would mean something else. Refused.
    torch.manual_seed(8)
    save_model(SLAMFormer("tiny"), init)
    r = run(train_cmd(cfg, "max_steps=6", "--allow-config-change"))
    assert r.returncode == 2
    assert "LoRA adapters were trained on an `init` whose sha256" in r.stderr, r.stderr[-2000:]
