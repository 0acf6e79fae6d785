"""The config system: YAML + key=value overrides validated into dataclasses."""
from dataclasses import dataclass, field
from typing import List, Optional

import pytest
import yaml

from slamformer.core.config import MISSING, ConfigError, config_hash, load_config, save_config


@dataclass
class Render:
    width: int = 224
    height: int = 224
    fov_deg: float = 90.0


@dataclass
class Schema:
    out: str = MISSING
    seed: int = 0
    name: str = "run"
    scenes: List[str] = field(default_factory=list)
    render: Render = field(default_factory=Render)
    note: Optional[str] = None


def write(tmp_path, text, name="cfg.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_file_then_overrides(tmp_path):
    p = write(tmp_path, "out: /data\nseed: 3\nrender:\n  width: 518\n")
    cfg = load_config(Schema, p, ["render.height=392", "seed=7", "scenes=[a,b]"])
    assert isinstance(cfg, Schema) and isinstance(cfg.render, Render)
    assert (cfg.out, cfg.seed, cfg.render.width, cfg.render.height, cfg.scenes) == ("/data", 7, 518, 392, ["a", "b"])
    assert cfg.render.fov_deg == 90.0


def test_unknown_key_in_file_names_key_and_file(tmp_path):
    p = write(tmp_path, "out: x\nrender:\n  widht: 5\n")
    with pytest.raises(ConfigError) as e:
        load_config(Schema, p)
    assert str(p) in str(e.value) and "render.widht" in str(e.value)


def test_bad_type_in_file(tmp_path):
    p = write(tmp_path, "out: x\nseed: many\n")
    with pytest.raises(ConfigError) as e:
        load_config(Schema, p)
    assert str(p) in str(e.value) and "seed" in str(e.value)


def test_unknown_and_bad_overrides_name_the_command_line(tmp_path):
    p = write(tmp_path, "out: x\n")
    with pytest.raises(ConfigError, match=r"command line.*render\.depth"):
        load_config(Schema, p, ["render.depth=3"])
    with pytest.raises(ConfigError, match=r"command line.*render\.width"):
        load_config(Schema, p, ["render.width=wide"])
    with pytest.raises(ConfigError, match="not an override"):
        load_config(Schema, p, ["--seed"])


def test_missing_required_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="out"):
        load_config(Schema, None, ["seed=1"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(Schema, tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(Schema, write(tmp_path, "out: [unclosed\n"))


def test_saved_config_reloads_identically(tmp_path):
    cfg = load_config(Schema, None, ["out=/o", "render.width=64", "note=hi"])
    saved = save_config(cfg, tmp_path / "run" / "config.yaml")
    assert yaml.safe_load(saved.read_text())["render"]["width"] == 64
    again = load_config(Schema, saved)
    assert again == cfg
    assert config_hash(again) == config_hash(cfg)
    assert config_hash(load_config(Schema, None, ["out=/o"])) != config_hash(cfg)


@dataclass
class Source:
    name: str = "s"
    weight: float = 1.0


@dataclass
class WithList:
    sources: List[Source] = field(default_factory=lambda: [Source("a"), Source("b")])


def test_list_index_overrides():
    cfg = load_config(WithList, None, ["sources.1.weight=2.5"])
    assert [s.weight for s in cfg.sources] == [1.0, 2.5] and isinstance(cfg.sources[1], Source)
    with pytest.raises(ConfigError, match=r"sources\.0\.wieght"):
        load_config(WithList, None, ["sources.0.wieght=1"])


@dataclass
class WithParams:
    render: Render = field(default_factory=Render)
    params: dict = field(default_factory=dict)  # free-form: the keys are the user's


def test_free_form_dict_takes_new_keys_but_dataclasses_stay_strict(tmp_path):
    """A Dict field (generator params) takes keys from the file and the command line
    (`scenes.params.lighting=false`); a dataclass next to it still refuses unknown keys."""
    p = write(tmp_path, "params: {texture_size: 128}\n")
    cfg = load_config(WithParams, p, ["params.lighting=false", "params.rooms=[3,5]"])
    assert cfg.params == {"texture_size": 128, "lighting": False, "rooms": [3, 5]}
    with pytest.raises(ConfigError, match="bogus"):
        load_config(WithParams, p, ["render.bogus=1"])
    with pytest.raises(ConfigError, match="bogus"):
        load_config(WithParams, write(tmp_path, "render: {bogus: 1}\n", "bad.yaml"))


@dataclass
class Viewer:
    SHORTHAND = "kind"  # class attribute, not a field: `viewer=x` sets viewer.kind
    kind: str = "none"
    save: str = ""


@dataclass
class WithShorthand:
    viewer: Viewer = field(default_factory=Viewer)
    render: Render = field(default_factory=Render)


def test_shorthand_override_sets_the_named_field():
    cfg = load_config(WithShorthand, None, ["viewer=rerun", "viewer.save=a.rrd"])
    assert (cfg.viewer.kind, cfg.viewer.save) == ("rerun", "a.rrd")
    assert load_config(WithShorthand, None, ["viewer.save=b.rrd", "viewer=rerun"]).viewer.save == "b.rrd"  # order free
    # a section without a SHORTHAND still refuses a scalar, naming the key
    with pytest.raises(ConfigError, match="command line: 'render=3'.*render"):
        load_config(WithShorthand, None, ["render=3"])
