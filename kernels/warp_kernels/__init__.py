"""Warp kernels of the billiard scenes, a module a phase: random numbers, physics, render, native copies.

`scene_structs` holds the bundles every kernel takes (scene constants, scene state, render targets, the profile
table), so a launch names its arguments instead of listing them in an order that must match the kernel's.
Every constant (canvas size, radius, dt, seed ...) is a typed field, so the same compiled modules serve every
preset, on "cpu" and on "cuda". Positions and velocities are float64 so that a scene reproduces the published
generators' float64 trajectories (shared/golden) to ~1e-9 px; outputs are float32 / uint8.
"""

import warp as wp

# No start-up banner. (Each module sets its own module options: Warp applies them per module.)
wp.config.log_level = wp.LOG_WARNING
