"""Protocol-level emulators of the real devices on loopback, driven by the twins."""
