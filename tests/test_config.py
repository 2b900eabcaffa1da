"""Config dataclasses: overrides and JSON sections must name real fields."""

from __future__ import annotations

import pytest

from fastmvs_cli.config import EvalConfig, FuseConfig, SceneConfig, from_dict, replace_some, to_dict
from fastmvs_cli.errors import ConfigError


def test_replace_some_refuses_a_misspelt_field_and_skips_unset_ones():
    with pytest.raises(ConfigError, match="FuseConfig has no field 'etaa'.*eta"):
        replace_some(FuseConfig(), etaa=5)
    cfg = replace_some(FuseConfig(), eta=5.0, views=None)
    assert cfg.eta == 5.0 and cfg.views == FuseConfig.views


def test_from_dict_reads_back_what_to_dict_wrote_and_refuses_unknown_names():
    cfg = EvalConfig(rel_thresholds=(0.1, 0.2), thresholds=(1.0,))
    assert from_dict(EvalConfig, to_dict(cfg) | {"rel_thresholds": [0.1, 0.2]}, "x.json") == cfg
    assert from_dict(SceneConfig, {"max_size": 640}, "x.json") == SceneConfig(max_size=640)
    with pytest.raises(ConfigError, match="x.json: SceneConfig has no field 'maxsize'"):
        from_dict(SceneConfig, {"maxsize": 640}, "x.json")
    with pytest.raises(ConfigError, match="x.json: the SceneConfig section is not a JSON object"):
        from_dict(SceneConfig, [640], "x.json")
