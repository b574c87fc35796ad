"""What the engine adds to every frame set: sensor readings at capture time (the water-stress index
needs the air temperature), the strobe controller's pulse record, and a sensor fault that is recorded
instead of failing the capture or carrying a stale value."""

from __future__ import annotations

from agent.config import load_config
from agent.daemon import Agent
from tests.support import free_port, sim_rig_toml, wait_for

SENSOR = """
[devices.air]
driver = "sim.sensor"
air_temperature_c = 24.0
daily_swing_c = 0.0
{extra}
"""


def run_sweep(tmp_path, sensor_extra=""):
    config = load_config(
        sim_rig_toml(tmp_path, free_port(), views=4, extra=SENSOR.format(extra=sensor_extra))
    )
    agent = Agent(config)
    agent.start()
    try:
        run = agent.engine.start("sweep", config.plans["sweep"])
        wait_for(lambda: run.state.value in ("completed", "faulted"), 30, "the sweep to end")
        assert run.state.value == "completed", run.error
        return [meta for meta, _payload in agent.spool.pending(run.run_id)]
    finally:
        agent.shutdown()


def test_sensor_reading_and_strobe_pulse_in_every_frame(tmp_path):
    metas = run_sweep(tmp_path)
    assert len(metas) == 4
    for meta in metas:
        assert meta["environment"]["air"]["air_temperature_c"] == 24.0
        assert 0 <= meta["environment"]["air"]["relative_humidity_pct"] <= 100
        strobe = meta["strobe"]
        assert strobe["device"] == "strobe" and len(strobe["pulses"]) == 1
        pulse = strobe["pulses"][0]
        assert pulse["trigger_id"] == meta["trigger_id"]
        # the pulse covers the exposure
        assert pulse["pulse_us"] >= meta["exposure_us"]


def test_a_failing_sensor_is_recorded_not_fatal(tmp_path):
    metas = run_sweep(tmp_path, "fail_every = 2")
    errors = [m["environment"]["air"].get("error") for m in metas]
    assert sum(e is not None for e in errors) == 2
    assert all("[air]" in e for e in errors if e)
    assert all(
        "air_temperature_c" in m["environment"]["air"]
        for m, e in zip(metas, errors, strict=True)
        if e is None
    )
