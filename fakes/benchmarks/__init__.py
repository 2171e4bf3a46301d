"""Driver benchmarks that need the hardware stand-ins (the MTi emulator, the roypy fake).

They live beside the fakes so that nothing in `efrs_service` imports `fakes` except the sensor
factory, which is how `efrs bench` reaches them.
"""
