"""Fakes of the drivers: emulators and replay sources that stand in for hardware at its lowest layer."""
