"""Software-in-the-loop plant: vehicle presets, 6-DoF physics and simulated sensors."""
