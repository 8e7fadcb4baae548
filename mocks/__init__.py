"""Emulated devices, protocol emulators and the simulated world."""
