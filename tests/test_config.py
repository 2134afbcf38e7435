"""Config files: every number finite, no key given twice, a folder is not a file, the shipped configs load."""

from pathlib import Path

import pytest

from graphloc.config import ConfigError, GraphlocConfig, load_config
from graphloc.config.online import load_daemon_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "data" / "configs").glob("*.yaml"))


@pytest.mark.parametrize("text, field", [
    ("sensors:\n  imu:\n    extrinsic:\n      rpy: [.nan, 0, 0]\n", "sensors.imu.extrinsic.rpy.0"),
    ("sensors:\n  gnss:\n    sigma_default_m: .inf\n", "sensors.gnss.sigma_default_m"),
    ("sensors:\n  buildings:\n    factor:\n      sigma: .nan\n", "sensors.buildings.factor.sigma"),
    ("online:\n  lag_s: .inf\n", "online.lag_s"),
])
def test_non_finite_numbers_are_refused_naming_the_field(tmp_path, text, field):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=f"{field}: Input should be a finite number"):
        load_daemon_config(p)


def test_a_key_given_twice_is_an_error(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("sensors:\n  gnss:\n    sigma_default_m: 2.0\n    sigma_default_m: 3.0\n")
    with pytest.raises(ConfigError, match="'sigma_default_m' given twice"):
        load_config(p)


def test_a_folder_is_not_a_config(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(tmp_path)


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_configs_load(path):
    cfg, online = load_daemon_config(path)
    assert isinstance(cfg, GraphlocConfig) and online.lag_s > 0


def test_every_default_is_a_valid_value_and_round_trips():
    """A default is validated like a user's value (a stray comma once made a Field a tuple default)."""
    from graphloc.config.online import OnlineConfig
    from graphloc.config.sim import TrackSimConfig, UrbanSimConfig

    for model in (GraphlocConfig, OnlineConfig, UrbanSimConfig, TrackSimConfig):
        a = model()
        assert model.model_validate(a.model_dump(mode="json")) == a
    assert GraphlocConfig().sensors.buildings.factor.mode == "aligned_pose"
