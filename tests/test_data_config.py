"""The data config: YAML through the project's load_config, paper defaults, clear rejections."""
import pytest

from slamformer.core.config import ConfigError, load_config
from training.data.config import RESOLUTIONS_518, WEIGHTS_518, DataConfig, SourceConfig, check_data_config

YAML = """
samples_per_epoch: 100
sources:
  - name: arkit
    paths: [/data/arkit]
    samples_per_epoch: 4500
    metric: true
    max_interval: 5
  - name: hm3d
    urls: ["pipe:aws s3 cp s3://bucket/hm3d-{000000..000009}.tar -"]
    weight: 2.0
    unordered_prob: 0.2
buckets:
  resolutions: [[224, 224], [224, 168]]
  weights: [1, 1]
"""


def test_yaml_loads_into_typed_sources(tmp_path):
    path = tmp_path / "data.yaml"
    path.write_text(YAML)
    cfg = load_config(DataConfig, path, ["jitter.hue=0.05"])
    assert isinstance(cfg.sources[0], SourceConfig) and cfg.sources[0].metric is True and cfg.sources[1].metric is None
    assert cfg.sources[0].max_interval == 5 and cfg.sources[1].urls[0].startswith("pipe:")
    assert cfg.buckets.resolutions == [[224, 224], [224, 168]] and cfg.buckets.zoom_px == 16 and cfg.jitter.hue == 0.05
    check_data_config(cfg)
    with pytest.raises(ConfigError, match="bogus"):
        load_config(DataConfig, path, ["buckets.bogus=1"])


def test_defaults_are_the_papers_recipe():
    cfg = DataConfig()
    assert cfg.buckets.resolutions == RESOLUTIONS_518 == [[518, h] for h in (392, 336, 294, 266, 210, 154)]
    assert cfg.buckets.weights == WEIGHTS_518 == [2, 2, 2, 1, 1, 1] and cfg.buckets.zoom_px == 16
    assert (cfg.jitter.brightness, cfg.jitter.contrast, cfg.jitter.saturation, cfg.jitter.hue) == (0.5, 0.5, 0.5, 0.1)
    assert SourceConfig().num_views == 12


@pytest.mark.parametrize("change,match", [
    (lambda c: c.sources.clear(), "empty"),
    (lambda c: setattr(c.sources[0], "unordered_prob", 1.5), "unordered_prob"),
    (lambda c: setattr(c.sources[0], "samples_per_epoch", 0), "give samples_per_epoch"),
    (lambda c: setattr(c.sources[0], "paths", []), "set paths"),
    (lambda c: c.sources.append(SourceConfig(name="a", paths=["x"], weight=1.0)), "unique"),
    (lambda c: setattr(c.buckets, "weights", [1.0]), "resolutions but"),
    (lambda c: setattr(c.jitter, "prob", 2.0), "data.jitter"),
])
def test_bad_values_are_rejected_by_name(change, match):
    cfg = DataConfig(sources=[SourceConfig(name="a", paths=["x"], samples_per_epoch=3)])
    check_data_config(cfg)
    change(cfg)
    with pytest.raises(ValueError, match=match):
        check_data_config(cfg)
