"""`load_pretrained` on checkpoints this test writes itself (random tiny weights) in every
container format, plus the refusal paths: wrong, truncated, unsafe or mismatching files."""
import argparse
import pickle

import pytest
import torch
from safetensors.torch import save_file

from slamformer.checkpoint import (CheckpointError, checkpoint_filter_fn, detect_head_variant,
                                   load_pretrained)
from slamformer.model import SLAMFormer


def tiny(conv=False, seed=0):
    torch.manual_seed(seed)
    return SLAMFormer("tiny", conv_point_head=conv)


def assert_same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def with_published_quirks(sd, prefix=""):
    """A published-style dict: optional `module.` prefix and DINOv2's extra mask_token."""
    out = {prefix + k: v.clone() for k, v in sd.items()}
    out[prefix + "encoder.mask_token"] = torch.zeros(1, sd["encoder.cls_token"].shape[-1])
    return out


@pytest.mark.parametrize("conv", [False, True])
@pytest.mark.parametrize("container", ["pth_model_dict", "pt_bare_module_prefix", "safetensors",
                                       "published_v1_name"])
def test_round_trip_every_container(tmp_path, conv, container):
    src = tiny(conv)
    sd = src.state_dict()
    if container == "pth_model_dict":
        path = tmp_path / "ckpt.pth"
        torch.save({"model": with_published_quirks(sd), "epoch": 3,
                    "args": argparse.Namespace(lr=1e-4)}, path)
    elif container == "pt_bare_module_prefix":
        path = tmp_path / "ckpt.pt"
        torch.save(with_published_quirks(sd, "module."), path)
    elif container == "safetensors":
        path = tmp_path / "model.safetensors"
        save_file({k: v.contiguous() for k, v in with_published_quirks(sd).items()}, str(path))
    else:
        path = tmp_path / "checkpoint-10.pth.model"
        torch.save({"model": with_published_quirks(sd, "module.")}, path)

    loaded, report = load_pretrained(path, size="tiny")
    assert_same_weights(src, loaded)
    assert loaded.config.conv_point_head is conv
    assert report.head_variant == ("conv" if conv else "linear")
    assert report.dropped and report.dropped[0].endswith("encoder.mask_token")
    assert not report.missing and not report.unexpected and not report.mismatched
    if "module" in container or container == "published_v1_name":
        assert len(report.renamed) == len(sd) and all(o == "module." + n for o, n in report.renamed)
    else:
        assert report.renamed == []
    # The loaded model computes what the source computes.
    x = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)["points"], src(x)["points"], atol=0, rtol=0)


def test_load_into_given_model(tmp_path):
    src, dst = tiny(seed=0), tiny(seed=1)
    torch.save(src.state_dict(), tmp_path / "a.pth")
    out, report = load_pretrained(tmp_path / "a.pth", model=dst)
    assert out is dst
    assert_same_weights(src, dst)


def test_head_variant_mismatch_with_given_model(tmp_path):
    torch.save(tiny(conv=True).state_dict(), tmp_path / "conv.pth")
    with pytest.raises(CheckpointError, match="conv point head"):
        load_pretrained(tmp_path / "conv.pth", model=tiny(conv=False))


def test_missing_unexpected_and_shape_errors_name_the_keys(tmp_path):
    sd = tiny().state_dict()
    missing = dict(sd)
    del missing["decoder.1.attn.q_norm.weight"]
    torch.save(missing, tmp_path / "missing.pth")
    with pytest.raises(CheckpointError, match=r"missing 1 \(decoder.1.attn.q_norm.weight\)"):
        load_pretrained(tmp_path / "missing.pth", size="tiny")

    extra = dict(sd, **{"decoder.99.bogus": torch.zeros(1)})
    torch.save(extra, tmp_path / "extra.pth")
    with pytest.raises(CheckpointError, match=r"unexpected 1 \(decoder.99.bogus\)"):
        load_pretrained(tmp_path / "extra.pth", size="tiny")

    torch.save(sd, tmp_path / "tiny.pth")
    with pytest.raises(CheckpointError, match="holds a 'tiny' SLAM-Former, not 'small'"):
        load_pretrained(tmp_path / "tiny.pth", size="small")  # wrong size: named, no partial load
    # one tensor of a wrong shape is no named size: the mismatch is listed
    odd = dict(sd, **{"camera_head.fc_t.bias": torch.zeros(4)})
    torch.save(odd, tmp_path / "odd.pth")
    with pytest.raises(CheckpointError, match=r"shape mismatch 1 \(camera_head.fc_t.bias"):
        load_pretrained(tmp_path / "odd.pth", size="tiny")


@pytest.mark.parametrize("size", ["tiny", "small"])
@pytest.mark.parametrize("conv", [False, True])
def test_size_comes_from_the_file(tmp_path, size, conv):
    """Our own save_model files (config in the metadata) and plain state dicts (recognised by
    their shapes) load with no argument but the path."""
    from slamformer.checkpoint import save_model

    torch.manual_seed(0)
    src = SLAMFormer(size, conv_point_head=conv)
    save_model(src, tmp_path / "model.safetensors")
    torch.save(src.state_dict(), tmp_path / "plain.pth")
    for name in ("model.safetensors", "plain.pth"):
        loaded, report = load_pretrained(tmp_path / name)
        assert loaded.config == src.config and report.size == size
        assert_same_weights(src, loaded)


def test_custom_config_round_trips_through_the_metadata(tmp_path):
    from slamformer.checkpoint import save_model
    from slamformer.model import SLAMFormerConfig

    cfg = SLAMFormerConfig.named("tiny", depth=2, head_depth=2)  # no named size
    src = SLAMFormer(cfg)
    save_model(src, tmp_path / "custom.safetensors")
    loaded, report = load_pretrained(tmp_path / "custom.safetensors")
    assert loaded.config == cfg and report.size == ""
    assert_same_weights(src, loaded)
    torch.save(src.state_dict(), tmp_path / "custom.pth")
    with pytest.raises(CheckpointError, match="match no named SLAM-Former size"):
        load_pretrained(tmp_path / "custom.pth")


def test_directories_and_trainer_checkpoint_folders(tmp_path):
    with pytest.raises(CheckpointError, match="is a directory"):
        load_pretrained(tmp_path)
    src = tiny()
    # an accelerate save_state folder of the trainer's wrapper: keys prefixed `model.`
    folder = tmp_path / "step-00000010"
    folder.mkdir()
    save_file({"model." + k: v.contiguous() for k, v in src.state_dict().items()}, str(folder / "model.safetensors"))
    loaded, report = load_pretrained(folder)
    assert_same_weights(src, loaded)
    assert len(report.renamed) == len(src.state_dict())


def test_failed_load_leaves_given_model_untouched(tmp_path):
    sd = tiny(seed=0).state_dict()
    del sd["camera_head.fc_rot.bias"]
    torch.save(sd, tmp_path / "partial.pth")
    dst = tiny(seed=1)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    with pytest.raises(CheckpointError):
        load_pretrained(tmp_path / "partial.pth", model=dst)
    assert all(torch.equal(before[k], v) for k, v in dst.state_dict().items())


@pytest.mark.parametrize("fmt", ["pth", "safetensors"])
def test_truncated_file_is_a_clear_error(tmp_path, fmt):
    sd = tiny().state_dict()
    path = tmp_path / f"model.{fmt}"
    if fmt == "pth":
        torch.save(sd, path)
    else:
        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=str(path)):
        load_pretrained(path, size="tiny")


def test_wrong_files(tmp_path):
    text = tmp_path / "notes.pth"
    text.write_text("this is not a checkpoint")
    with pytest.raises(CheckpointError, match="not a torch"):
        load_pretrained(text, size="tiny")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_pretrained(tmp_path / "absent.pth", size="tiny")
    torch.save({"model": {"weights": [1, 2, 3]}}, tmp_path / "odd.pth")
    with pytest.raises(CheckpointError, match="non-tensor"):
        load_pretrained(tmp_path / "odd.pth", size="tiny")
    torch.save({"encoder.cls_token": torch.zeros(1)}, tmp_path / "nohead.pth")
    with pytest.raises(CheckpointError, match="no point head"):
        load_pretrained(tmp_path / "nohead.pth", size="tiny")


class _Payload:
    """Unpickling this object would create a file: proof of code execution."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickle_carrying_an_object_is_refused_and_not_executed(tmp_path):
    marker = tmp_path / "pwned"
    sd = tiny().state_dict()
    path = tmp_path / "evil.pth"
    torch.save({"model": sd, "payload": _Payload(str(marker))}, path)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="refused"):
        load_pretrained(path, size="tiny")
    assert not marker.exists()
    # Plain pickle (legacy, non-zip) with the same payload: refused too.
    legacy = tmp_path / "evil_legacy.pth"
    with open(legacy, "wb") as f:
        pickle.dump({"model": sd, "payload": _Payload(str(marker))}, f)
    with pytest.raises(CheckpointError, match="refused|unreadable"):
        load_pretrained(legacy, size="tiny")
    assert not marker.exists()
    # Positive control: an unrestricted unpickler does run the payload.
    with open(legacy, "rb") as f:
        pickle.load(f)
    assert marker.exists()


def test_filter_fn_and_variant_detection():
    sd = {"module.module.point_head.proj.weight": torch.zeros(1), "encoder.mask_token": torch.zeros(1),
          "_orig_mod.decoder.0.ls1.gamma": torch.zeros(1)}
    out = checkpoint_filter_fn(sd)
    assert set(out) == {"point_head.proj.weight", "decoder.0.ls1.gamma"}
    assert detect_head_variant(out) == "linear"
    assert detect_head_variant({"point_head.upsample_blocks.0.0.0.weight": torch.zeros(1)}) == "conv"
    with pytest.raises(CheckpointError, match="twice"):
        checkpoint_filter_fn({"module.a": torch.zeros(1), "a": torch.zeros(1)})
