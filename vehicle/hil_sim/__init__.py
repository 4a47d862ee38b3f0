"""Hardware-in-the-loop emulator: a physics world that plays every car's serial devices on ptys."""
