"""Seeded obstacle worlds (AvoidBench-like forest of trees, bushes and large blocks), exact signed
distances and swept-segment clearance, and AvoidBench's traversability metric TRAV.

Geometry (world ENU, metres; the ground is the plane z = 0 and is NOT an obstacle here, callers
test z themselves):
- cylinders_m   (N, 4) [x, y, radius, height]: vertical trees, base on the ground, top at `height`.
- boxes_m       (M, 7) [cx, cy, cz, hx, hy, hz, yaw_rad]: boxes yawed about +z (CCW from +x),
  half extents hx, hy, hz along the box's own axes.
- ellipsoids_m  (K, 6) [cx, cy, cz, rx, ry, rz]: axis-aligned bushes.

The layout follows AvoidBench's outdoor forest task (task_outdoor.yaml): obstacles placed by
Poisson-disc sampling with radius r (the benchmark draws r = 2.1 + 3.2u per map), start in a strip
y in [0, 6], goal in a strip ~28-34 m further along +y, both >= 1.3 m from any obstacle. TRAV is
computed as AvoidBench's Environment::getTraversability (after Nous et al. 2016), analytically on
these primitives instead of on a point cloud.

Files: `model` (World, WorldConfig, the JSON format), `generator` (seeded forests), `sdf` (signed distances,
swept clearance: numba kernels), `trav` (TRAV), `plot`, `cli`.

`python -m sim_bridge.world --seed 3 --plot map.png` draws a map with its TRAV.
"""
