"""Drivers: all device, file and network I/O (installed as ``capsule_actors.drivers``)."""
