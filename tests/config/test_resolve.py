"""admap.config.resolve_config: the one rule every consumer resolves configs by."""
import json

import pytest

import admap
from admap import build_model
from admap.config import PRESETS, ConfigError, config_from_official, resolve_config
from admap.modeling.checkpoint import load_model, save_checkpoint
from tests.config.official_configs import config_text


def test_every_form_resolves_to_the_same_config(tmp_path):
    tiny = PRESETS["tiny_fusion"]
    assert resolve_config("tiny_fusion") is tiny
    assert resolve_config(tiny) is tiny
    assert resolve_config(tiny.to_dict()) == tiny
    path = tmp_path / "c.json"
    path.write_text(json.dumps(tiny.to_dict()))
    assert resolve_config(str(path)) == tiny
    assert resolve_config(path) == tiny
    text = config_text("nuscenes", "fusion")
    official = tmp_path / "ADMap_fusion_24e.py"
    official.write_text(text)
    assert resolve_config(official) == config_from_official(official)
    assert resolve_config(text) == config_from_official(text, name=None).replace(name="official")
    assert resolve_config(official).name == "ADMap_fusion_24e"


@pytest.mark.parametrize(("spec", "match"), [
    ("no_such_config", "no_such_config.*neither a preset"),
    (42, "expected a preset name"),
    ({"not_a_field": 1}, "config dict.*not_a_field"),
])
def test_bad_specs_name_what_was_given(spec, match):
    with pytest.raises(ConfigError, match=match):
        resolve_config(spec)


def test_bad_json_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match=r"bad\.json: not valid JSON"):
        resolve_config(bad)


def test_checkpoint_loading_uses_the_same_rule(tmp_path):
    ckpt = tmp_path / "m.pth"
    save_checkpoint(build_model("tiny_camera", seed=0), ckpt)
    for spec in ("tiny_camera", PRESETS["tiny_camera"].to_dict(), None):
        model, report = load_model(ckpt, spec)
        assert model.cfg == PRESETS["tiny_camera"]
        assert not report.unused
    with pytest.raises(ConfigError, match="nope"):
        load_model(ckpt, "nope")


def test_build_model_resolves_by_the_same_rule(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(PRESETS["tiny_camera"].to_dict()))
    assert admap.build_model(str(path), seed=0).cfg == PRESETS["tiny_camera"]
    official = tmp_path / "ADMap_fusion_24e.py"
    official.write_text(config_text("nuscenes", "fusion"))
    assert admap.resolve_config(official) == config_from_official(official)
    with pytest.raises(admap.ConfigError, match=r"x\.py.*neither a preset"):
        admap.build_model("x.py")
    # an official config that asks for something unsupported fails with the same error type
    assert issubclass(admap.UnsupportedConfigError, admap.ConfigError)
