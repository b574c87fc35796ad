"""ThermalConfig is a door (``thermal run --config FILE``): bad options are refused in one line."""

from __future__ import annotations

import json

import pytest

from host.__main__ import main
from host.thermal import ThermalConfig


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"sat_min": True}, "sat_min"),
        ({"ratio": float("nan")}, "ratio"),
        ({"dry_offset_c": float("inf")}, "dry_offset_c"),
        ({"dry_offset_c": "7"}, "dry_offset_c"),
        ({"max_features": 6000.5}, "max_features"),
        ({"hue": [100, 35]}, "hue"),
        ({"hue": [35, 400]}, "hue"),
        ({"depth_range_m": [3.0, 0.3]}, "depth_range_m"),
        ({"wet_region_thermal_px": [10, 10, 5, 20]}, "wet_region_thermal_px"),
        ({"detector": "akaze"}, "detector"),
        ({"kmeans": 1}, "kmeans"),
        ({"min_canopy_seen": 1.5}, "min_canopy_seen"),
        ({"no_such_option": 1}, "no_such_option"),
    ],
)
def test_bad_options_are_refused_naming_the_option(options, named):
    with pytest.raises(ValueError) as caught:
        ThermalConfig.from_dict(options)
    text = str(caught.value)
    assert "\n" not in text and named in text and text.startswith("thermal options")


def test_good_options_and_defaults():
    config = ThermalConfig.from_dict({"hue": [30, 90], "wet_region_thermal_px": [1, 2, 30, 40], "ratio": 1})
    assert config.hue == (30, 90) and config.wet_region_thermal_px == (1, 2, 30, 40) and config.ratio == 1.0
    assert ThermalConfig.from_dict(None) == ThermalConfig()
    with pytest.raises(ValueError, match="JSON object"):
        ThermalConfig.from_dict([1, 2])


def test_the_cli_refuses_a_bad_config_file_in_one_line(tmp_path, capsys):
    config = tmp_path / "thermal.json"
    config.write_text(json.dumps({"outlier_std_ratio": -1}))
    assert main(["thermal", "run", str(tmp_path), "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: thermal: thermal options: outlier_std_ratio")
