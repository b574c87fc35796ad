"""pyserial URL handler ``mcusim://<name>?board=...``: PhenoRig MCU boards (see ``fake_firmware.mcu``)."""

from agent.drivers.fake_firmware.mcu import Serial

__all__ = ["Serial"]
