"""Firmware emulators behind pyserial URL handlers (and pty pairs) for driver tests and the sim rig.

``serial_link`` registers this package in ``serial.protocol_handler_packages``, so
``serial.serial_for_url("grblsim://gantry1?time_scale=0.01")`` opens the emulated GRBL board ``gantry1``,
``mcusim://stage?board=gantry`` a PhenoRig MCU board and ``irsim://table`` a USB-TTL IR transmitter with
its turntable. ``board(url)`` returns the emulator so a test can inject faults (``.faults``), unplug and
replug it, and read its true state. ``pty.PtyBridge`` runs any emulator behind a real tty path.
"""

from agent.drivers.fake_firmware.base import Faults, board, forget_boards

__all__ = ["Faults", "board", "forget_boards"]
