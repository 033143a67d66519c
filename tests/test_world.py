"""sim_bridge.world: seeded maps and their JSON, exact signed distances, swept clearance, and TRAV on
hand-built maps whose value is worked out on paper."""

import json
import math

import numpy as np
import pytest

from mavrl_deploy.config import ConfigError, from_dict
from sim_bridge.world.cli import main
from sim_bridge.world.generator import enclose_in_hall, generate_world, poisson_disc_xy
from sim_bridge.world.model import World, WorldConfig, WorldFormatError
from sim_bridge.world.sdf import distance_to_obstacles, segment_min_distance
from sim_bridge.world.trav import traversability

SQRT2 = math.sqrt(2.0)
Z4, Z7, Z6 = np.zeros((0, 4)), np.zeros((0, 7)), np.zeros((0, 6))


def small_world(cyl=Z4, box=Z7, ell=Z6, bounds=(0.0, 3.0, 0.0, 3.0), height=2.0):
    return World(np.array(cyl, float).reshape(-1, 4), np.array(box, float).reshape(-1, 7),
                 np.array(ell, float).reshape(-1, 6), bounds, height, np.zeros(3), np.ones(3))


# --- maps ----------------------------------------------------------------------------------


def test_a_hall_walls_the_start_goal_corridor_in_and_drops_what_lies_outside():
    world = generate_world(5, poisson_radius_m=4.0)
    hall = enclose_in_hall(world, half_width_m=5.0, back_gap_m=2.0, front_gap_m=3.0)
    s, g = world.start_enu_m, world.goal_enu_m
    along = (g[:2] - s[:2]) / np.linalg.norm(g[:2] - s[:2])
    across = np.array([-along[1], along[0]])
    assert len(hall.boxes_m) >= 4 and hall.n_obstacles < world.n_obstacles
    walls = small_world(box=hall.boxes_m[-4:])
    # The walls stand where asked: half_width either side, back_gap behind the goal, front_gap behind the start.
    at = lambda p: float(distance_to_obstacles(walls, np.r_[p, 1.0][None])[0])   # noqa: E731
    assert at(s[:2]) == pytest.approx(3.0, abs=1e-9)
    assert at(g[:2]) == pytest.approx(2.0, abs=1e-9)
    mid = (s[:2] + g[:2]) / 2.0
    assert at(mid) == pytest.approx(5.0, abs=1e-9)
    assert at(mid + across * 5.15) < 0.0 and at(mid - across * 5.15) < 0.0      # inside the 0.3 m thick side walls
    # Nothing kept outside; everything inside kept; the mission itself unchanged.
    for arr, old in ((hall.cylinders_m, world.cylinders_m), (hall.ellipsoids_m, world.ellipsoids_m)):
        rel = old[:, :2] - s[:2]
        inside = (np.abs(rel @ across) < 5.0) & (rel @ along > -3.0) & (rel @ along < np.linalg.norm(g[:2] - s[:2]) + 2.0)
        assert np.array_equal(arr, old[inside])
    assert np.array_equal(hall.start_enu_m, s) and np.array_equal(hall.goal_enu_m, g)
    assert World.from_json(hall.to_json()) == hall
    with pytest.raises(ValueError, match="half_width_m"):
        enclose_in_hall(world, half_width_m=0.0)
    # Without side walls: only the back and front walls, and the obstacles beside the corridor stay.
    back = enclose_in_hall(world, back_gap_m=2.0, side_walls=False)
    assert len(back.cylinders_m) > len(hall.cylinders_m)
    assert float(distance_to_obstacles(small_world(box=back.boxes_m[-2:]), np.r_[g[:2], 1.0][None])[0]) == \
        pytest.approx(2.0, abs=1e-9)


def test_maps_are_reproducible_from_the_seed_and_differ_between_seeds():
    a, b, c = generate_world(7, 3.0), generate_world(7, 3.0), generate_world(8, 3.0)
    assert a == b
    assert a != c
    assert a.n_obstacles > 50
    assert traversability(a) == traversability(b)


def test_radius_is_drawn_as_avoidbench_when_not_given():
    radii = [generate_world(s).poisson_radius_m for s in range(12)]
    assert all(2.1 <= r <= 5.3 for r in radii)
    assert max(radii) - min(radii) > 0.5


def test_poisson_samples_keep_their_distance_and_fill_the_area():
    pts = poisson_disc_xy(np.random.default_rng(0), (0.0, 30.0, 0.0, 20.0), 2.0)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 2.0
    # Bridson fills to roughly 0.6-0.7 of the hexagonal packing density 2/(sqrt(3) r^2)
    assert 0.5 < len(pts) / (600 * 2 / (math.sqrt(3) * 4.0)) < 0.9
    assert pts[:, 0].min() >= 0 and pts[:, 0].max() < 30 and pts[:, 1].min() >= 0 and pts[:, 1].max() < 20


@pytest.mark.parametrize("seed", range(6))
def test_start_and_goal_follow_the_avoidbench_forest_task(seed):
    cfg = WorldConfig()
    w = generate_world(seed, 2.2)
    s, g = w.start_enu_m, w.goal_enu_m
    assert -14 <= s[0] <= 14 and 0 <= s[1] <= 6 and 2 <= s[2] <= 3
    assert -14 <= g[0] <= 14 and 28 <= g[1] - s[1] <= 34 and 2 <= g[2] <= 3
    assert np.all(distance_to_obstacles(w, np.stack([s, g])) >= cfg.clearance_m)


def test_obstacle_free_map_for_training_stage_one():
    w = generate_world(4, obstacle_free=True)
    assert w.n_obstacles == 0 and math.isinf(w.poisson_radius_m)
    assert np.isinf(distance_to_obstacles(w, np.zeros((3, 3)))).all()
    assert generate_world(4, math.inf) == w
    assert World.from_json(w.to_json()) == w


def test_world_config_loads_from_a_table_with_range_checks():
    cfg = from_dict(WorldConfig, {"tree_radius_m": [0.2, 0.3], "height_limit_m": 8.0}, "forest.toml [world]")
    assert cfg.tree_radius_m == (0.2, 0.3) and cfg.height_limit_m == 8.0
    with pytest.raises(ConfigError, match=r"forest.toml.*clearance_m"):
        from_dict(WorldConfig, {"clearance_m": -1.0}, "forest.toml")
    with pytest.raises(ValueError, match="tree_radius_m"):
        WorldConfig(tree_radius_m=(0.5, 0.2))


def test_json_round_trip_and_file_round_trip(tmp_path):
    w = generate_world(2, 3.5)
    assert World.from_json(w.to_json()) == w
    path = tmp_path / "map.json"
    w.save(path)
    back = World.load(path)
    assert back == w and back.seed == 2 and back.poisson_radius_m == w.poisson_radius_m
    assert not back.cylinders_m.flags.writeable


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("boxes_m"), "boxes_m"),
    (lambda d: d.update(cylinders_m=[[1.0, 2.0, 3.0]]), "cylinders_m"),
    (lambda d: d.update(ellipsoids_m="bush"), "ellipsoids_m"),
    (lambda d: d.update(seed=1.5), "seed"),
    (lambda d: d.update(height_limit_m=-2), "height_limit_m"),
    (lambda d: d.update(start_enu_m=[0, 1]), "start_enu_m"),
    (lambda d: d.update(bounds_xy_m=[1, 0, 0, 1]), "bounds_xy_m"),
    (lambda d: d.update(trees=[]), "trees"),
    (lambda d: d.update(format="other"), "format"),
])
def test_bad_map_files_name_the_file_and_the_field(tmp_path, mutate, field):
    d = generate_world(1, 4.0).to_dict()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(WorldFormatError, match=rf"bad\.json.*{field}"):
        World.load(path)


def test_unreadable_and_non_json_map_files(tmp_path):
    with pytest.raises(WorldFormatError, match="missing.json: cannot read"):
        World.load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(WorldFormatError, match="junk.json: not valid JSON"):
        World.load(tmp_path / "junk.json")


# --- signed distance -------------------------------------------------------------------------


def test_signed_distance_to_each_primitive_by_hand():
    w = small_world(cyl=[[0.0, 0.0, 0.5, 4.0]], box=[[10.0, 0.0, 1.0, 1.0, 0.5, 1.0, math.pi / 2]],
                    ell=[[0.0, 10.0, 2.0, 2.0, 1.0, 0.5]], bounds=(-20, 20, -20, 20), height=6.0)
    pts = np.array([
        [2.0, 0.0, 1.0],     # cylinder side: 2 - 0.5
        [0.0, 0.0, 5.0],     # above the cylinder top: 1
        [0.0, 0.3, 2.0],     # inside the cylinder: nearest surface is the side, 0.2 away
        [1.5, 0.0, 6.0],     # beside the top rim: hypot(1.0, 2.0)
        [10.0, 2.0, 1.0],    # box yawed 90 deg: its local x (half 1.0) runs along world y
        [11.0, 0.0, 1.0],    # ... and its local y (half 0.5) along world x
        [10.0, 0.0, 1.5],    # inside the box: 0.5 to the top and to the +-x faces
        [5.0, 10.0, 2.0],    # ellipsoid along its x semi-axis (2)
        [0.0, 10.0, 4.0],    # along z (0.5)
        [0.0, 10.0, 2.0],    # at the centre: the nearest surface is the smallest semi-axis
    ])
    want = [1.5, 1.0, -0.2, math.hypot(1.0, 2.0), 1.0, 0.5, -0.5, 3.0, 1.5, -0.5]
    np.testing.assert_allclose(distance_to_obstacles(w, pts), want, atol=1e-9)


def test_ellipsoid_distance_along_surface_normals_is_exact():
    # For a convex solid the nearest surface point of s + t * n(s) is s itself for every t >= 0, and
    # for small inward t too (within the smallest radius of curvature, here rz^2 / rx = 0.245 m).
    rng = np.random.default_rng(3)
    c, r = np.array([1.0, -2.0, 1.5]), np.array([2.0, 0.7, 1.2])
    w = small_world(ell=[[*c, *r]], bounds=(-10, 10, -10, 10))
    u = rng.normal(size=(200, 3))
    s = c + r * u / np.linalg.norm(u, axis=1, keepdims=True)          # points on the surface
    n = (s - c) / r ** 2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = np.concatenate([rng.uniform(0.0, 3.0, 150), rng.uniform(-0.12, 0.0, 50)])
    np.testing.assert_allclose(distance_to_obstacles(w, s + t[:, None] * n), t, atol=1e-9)


def test_segment_min_distance_is_exact_for_a_pass_by_and_bounds_the_sampled_minimum():
    w = small_world(cyl=[[0.0, 0.0, 0.5, 4.0]], bounds=(-10, 10, -10, 10))
    # a horizontal pass at 1.2 m from the axis: clearance 0.7 at the closest point
    got = segment_min_distance(w, np.array([[-3.0, 1.2, 2.0]]), np.array([[3.0, 1.2, 2.0]]))
    np.testing.assert_allclose(got, [0.7], atol=1e-4)
    world = generate_world(5, 2.5)
    rng = np.random.default_rng(1)
    p0 = np.column_stack([rng.uniform(-15, 15, 200), rng.uniform(0, 40, 200), rng.uniform(0.5, 5, 200)])
    p1 = p0 + rng.normal(scale=0.5, size=p0.shape)
    got = segment_min_distance(world, p0, p1)
    t = np.linspace(0.0, 1.0, 401)
    sampled = np.array([distance_to_obstacles(world, a + t[:, None] * (b - a)).min() for a, b in zip(p0, p1, strict=True)])
    assert np.all(got <= sampled + 1e-9)
    np.testing.assert_allclose(got, sampled, atol=0.5 * np.linalg.norm(p1 - p0, axis=1).max() / 400 + 1e-4)


def test_segment_of_zero_length_is_the_point_distance_and_shapes_are_checked():
    w = generate_world(6, 3.0)
    p = np.array([[1.0, 5.0, 2.0], [-3.0, 20.0, 1.0]])
    np.testing.assert_allclose(segment_min_distance(w, p, p), distance_to_obstacles(w, p), atol=1e-12)
    with pytest.raises(ValueError, match="p0 shape"):
        segment_min_distance(w, p, p[:1])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        distance_to_obstacles(w, np.zeros((4, 2)))


# --- traversability on hand-built maps ------------------------------------------------------
# Bounds 3 x 3 m, height 2 m: AvoidBench's grid puts floor(3/1) - 1 = 2 points per horizontal axis
# at 0.5 and 1.5 m, and one level at z = 0.5 m. From (0.5, 0.5) the 8 rays run 2.5, 2.5, 0.5, 0.5
# along the axes and sqrt(2) * (2.5, 0.5, 0.5, 0.5) diagonally, and so on for the other points.


def test_trav_of_an_empty_box():
    tr = traversability(small_world(), res_m=0.15)
    corner_like = (6 + 4 * SQRT2) / 8          # (0.5, 0.5), (0.5, 1.5), (1.5, 0.5)
    centre_like = (6 + 6 * SQRT2) / 8          # (1.5, 1.5)
    assert tr.n_points == 4 and tr.occupied_fraction == 0.0
    assert tr.trav_m == pytest.approx((3 * corner_like + centre_like) / 4, abs=1e-12)
    assert tr.trav_per_drone == pytest.approx(tr.trav_m / 0.707)


@pytest.mark.parametrize("res", [0.0, 0.15])
def test_trav_with_one_tree_in_the_middle(res):
    # a tree on (1.5, 1.5) of radius 0.3: that point scores 0; the diagonal ray from (0.5, 0.5) stops at
    # sqrt(2) - R and the axis rays from (0.5, 1.5) and (1.5, 0.5) at 1 - R, with R = 0.3 + res.
    r_eff = 0.3 + res
    want = (15 - 3 * r_eff + 10.5 * SQRT2) / 32
    tr = traversability(small_world(cyl=[[1.5, 1.5, 0.3, 5.0]]), res_m=res)
    assert tr.trav_m == pytest.approx(want, abs=1e-9)
    assert tr.occupied_fraction == 0.25
    # the same cross-section from a ball (res 0: exact for ellipsoids too)
    if res == 0.0:
        ball = traversability(small_world(ell=[[1.5, 1.5, 0.5, 0.3, 0.3, 0.3]]), res_m=0.0)
        assert ball.trav_m == pytest.approx(want, abs=1e-9)


def test_trav_counts_an_obstacle_only_at_the_heights_it_reaches_plus_res():
    # a 0.4 m stump: below the z = 0.5 m query level, so invisible at res 0; at res 0.15 the level is
    # 0.1 m above its top, so the stump counts with radius 0.3 + sqrt(0.15^2 - 0.1^2).
    empty = traversability(small_world(), res_m=0.0).trav_m
    assert traversability(small_world(cyl=[[1.5, 1.5, 0.3, 0.4]]), res_m=0.0).trav_m == pytest.approx(empty, abs=1e-12)
    r_eff = 0.3 + math.sqrt(0.15 ** 2 - 0.1 ** 2)
    tr = traversability(small_world(cyl=[[1.5, 1.5, 0.3, 0.4]]), res_m=0.15)
    assert tr.trav_m == pytest.approx((15 - 3 * r_eff + 10.5 * SQRT2) / 32, abs=1e-9)


def test_trav_with_a_wall_across_the_box():
    # a wall y in [1.9, 2.1] across the whole width: rays heading north stop at y = 1.9
    wall = [[1.5, 2.0, 1.0, 5.0, 0.1, 1.0, 0.0]]
    tr = traversability(small_world(box=wall), res_m=0.0)
    assert tr.trav_m == pytest.approx((19.6 + 13.3 * SQRT2) / 32, abs=1e-9)
    # the same wall yawed by 90 deg with swapped half extents is the same solid
    turned = traversability(small_world(box=[[1.5, 2.0, 1.0, 0.1, 5.0, 1.0, math.pi / 2]]), res_m=0.0)
    assert turned.trav_m == pytest.approx(tr.trav_m, abs=1e-9)


def test_trav_does_not_depend_on_the_acceleration_grid():
    w = generate_world(9, 2.6)
    vals = [traversability(w, cell_m=c) for c in (0.7, 2.0, 9.0)]
    assert vals[0].trav_m > 1.0
    for v in vals[1:]:
        assert v.trav_m == pytest.approx(vals[0].trav_m, abs=1e-9)
        assert v.occupied_fraction == vals[0].occupied_fraction


def test_trav_falls_as_the_poisson_radius_falls():
    means = [np.mean([traversability(generate_world(seed, r)).trav_m for seed in range(3)]) for r in (8.0, 4.0, 2.5)]
    assert means[0] > means[1] > means[2]
    assert means[2] > 1.0    # dense, but not solid


def test_the_command_line_draws_a_map_with_its_trav(tmp_path, capsys):
    png, js = tmp_path / "map.png", tmp_path / "map.json"
    assert main(["--seed", "3", "--plot", str(png), "--save", str(js)]) == 0
    out = capsys.readouterr().out
    assert "trav_m=" in out and "trav_per_drone=" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert World.load(js) == generate_world(3)
    assert main(["--load", str(tmp_path / "nope.json")]) == 1
    assert main(["--load", str(js), "--hall", "6", "--save", str(js)]) == 0
    assert World.load(js) == enclose_in_hall(generate_world(3), half_width_m=6.0)
