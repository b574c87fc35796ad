"""pyserial URL handler ``grblsim://<name>?...``: the GRBL 1.1 emulator (see ``fake_firmware.grbl``)."""

from agent.drivers.fake_firmware.grbl import Serial

__all__ = ["Serial"]
