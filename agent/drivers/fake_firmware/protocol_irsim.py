"""pyserial URL handler ``irsim://<name>?...``: IR transmitter module + turntable (see ``fake_firmware.ir``)."""

from agent.drivers.fake_firmware.ir import Serial

__all__ = ["Serial"]
