"""The simulated row's study knobs for bad cases (bench/mapping_bench.py --gyro-bias-step-dps,
--depth-noise-scale): the gyro's yaw offset steps only once the vehicle pulls away, the depth noise scales,
the scene itself stays the seed's, and bad values are refused with one clear line."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.greenhouse import GreenhouseScene


def _gyro(scene: GreenhouseScene, t0: float, t1: float) -> np.ndarray:
    return np.array([s["gyro_rps"] for s in scene.imu.samples(t0, t1)])


def test_the_gyro_offset_steps_after_the_standstill_only():
    plain = GreenhouseScene(7, row_length_m=1.0)
    stepped = GreenhouseScene(7, row_length_m=1.0, gyro_bias_step_dps=0.3)
    still = plain.motion.standstill_s
    before = _gyro(stepped, 0.0, still - 0.1) - _gyro(plain, 0.0, still - 0.1)
    after = _gyro(stepped, still + 0.5, still + 1.5) - _gyro(plain, still + 0.5, still + 1.5)
    assert np.allclose(before, 0.0, atol=2e-6)  # the standstill the tracker learns its bias from is clean
    assert np.allclose(after, [0.0, np.radians(0.3), 0.0], atol=2e-6)
    assert stepped.params["gyro_bias_step_dps"] == 0.3


def test_the_depth_noise_scales_and_the_scene_stays_the_seeds():
    plain = GreenhouseScene(7, row_length_m=1.0)
    noisy = GreenhouseScene(7, row_length_m=1.0, depth_noise_scale=2.5)
    assert noisy.noise["subpixel_rms"] == pytest.approx(2.5 * plain.noise["subpixel_rms"])
    assert noisy.colours == plain.colours
    assert [f["centre_m"] for f in noisy.truth()["fruits"]] == [
        f["centre_m"] for f in plain.truth()["fruits"]
    ]


@pytest.mark.parametrize(
    "kwargs",
    [{"depth_noise_scale": float("nan")}, {"depth_noise_scale": 0.1}, {"depth_noise_scale": True},
     {"gyro_bias_step_dps": 2.0}, {"gyro_bias_step_dps": "0.1"}, {"gyro_bias_step_dps": float("inf")}],
)  # fmt: skip
def test_bad_knob_values_are_refused(kwargs):
    with pytest.raises(ValueError, match="greenhouse: .* must be a number in"):
        GreenhouseScene(7, row_length_m=1.0, **kwargs)
