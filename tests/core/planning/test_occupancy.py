"""The occupancy / inflation grid: incremental updates, the inflation guarantee, queries."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

import core.planning.occupancy as occupancy_module
from core.planning.occupancy import Occupancy, native_error

points_in_box = arrays(
    np.float64, st.tuples(st.integers(1, 40), st.just(3)), elements=st.floats(-3.0, 3.0, allow_nan=False, width=64)
)


@settings(max_examples=30, deadline=None)
@given(points_in_box, st.lists(st.integers(0, 40), max_size=4))
def test_incremental_updates_equal_a_rebuild(build, points, cuts):
    cfg = build.config()
    shifted = points + np.array([0.0, 0.0, -5.0])
    inc = Occupancy(cfg)
    added = 0
    for chunk in np.split(shifted, sorted({min(c, len(points)) for c in cuts})):
        added += inc.add(chunk)
    ref = Occupancy(cfg)
    assert ref.rebuild(shifted) == added == inc.occupied_count
    assert np.array_equal(inc.blocked_flat(), ref.blocked_flat())
    assert np.array_equal(inc.cell_classes(), ref.cell_classes())
    assert inc.add(shifted) == 0  # nothing new the second time


@settings(max_examples=40, deadline=None)
@given(points_in_box, points_in_box, st.floats(-8.0, 8.0, allow_nan=False), st.booleans())
def test_sync_equals_a_rebuild_of_the_new_cloud(build, before, after, shift_x, keep_some):
    """sync() touches only the balls and shells of the cells that changed (their coverage
    counts), yet gives exactly what a rebuild from scratch gives, whether cells were removed,
    added or both."""
    cfg = build.config()
    old = before + np.array([0.0, 0.0, -5.0])
    new = after + np.array([shift_x, 0.0, -5.0])
    if keep_some:
        new = np.concatenate([new, old[::2]])
    grid = Occupancy(cfg)
    grid.rebuild(old)
    grid.sync(new)
    ref = Occupancy(cfg)
    ref.rebuild(new)
    assert grid.occupied_count == ref.occupied_count
    assert np.array_equal(grid.cell_classes(), ref.cell_classes())


def test_sync_counts_and_clears_a_removed_pillar(build):
    cfg = build.config()
    a, b = build.pillar(-3.0, 0.0, 0.5), build.pillar(3.0, 0.0, 0.5)
    grid = Occupancy(cfg)
    grid.rebuild(np.concatenate([a, b]))
    version = grid.version
    added, removed = grid.sync(b)
    assert added == 0 and removed > 0 and grid.version > version
    assert not grid.inflated(np.array([[-3.0, 0.0, -5.0]]))[0]
    assert grid.inflated(np.array([[3.0, 0.0, -5.0]]))[0]
    assert grid.sync(b) == (0, 0)


@settings(max_examples=25, deadline=None)
@given(
    arrays(np.float64, (6, 3), elements=st.floats(-2.0, 2.0, width=64)),
    arrays(np.float64, (300, 3), elements=st.floats(-4.0, 4.0, width=64)),
)
def test_free_space_is_at_least_the_inflation_from_every_point_and_nothing_nearer_is_free(build, cloud, queries):
    cfg = build.config()
    occ = Occupancy(cfg)
    offset = np.array([0.0, 0.0, -5.0])
    occ.add(cloud + offset)
    dist, _ = cKDTree(cloud).query(queries)
    inflated = occ.inflated(queries + offset)
    assert np.all(dist[~inflated] >= cfg.inflation_m - 1e-9)  # free => clear by the inflation
    assert np.all(inflated[dist < cfg.inflation_m])  # nearer than the inflation => inflated
    # and the over-inflation is bounded: by the diagonals of the two cells
    single = Occupancy(cfg)
    single.add(cloud[:1] + offset)
    far = cKDTree(cloud[:1]).query(queries)[0] >= cfg.inflation_m + 2 * np.sqrt(3) * cfg.resolution_m
    assert not np.any(single.inflated(queries + offset)[far])


def test_floor_ceiling_and_outside_of_the_map(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    assert np.allclose(occ.origin_m, [-10.0, -10.0, -10.0]) and np.allclose(occ.upper_m, [10.0, 10.0, 0.0])
    z = np.array([-9.95, -9.45, -9.35, -5.0, -0.65, -0.5, -0.05])
    pts = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    # inflation 0.6 from the floor at -10 and from the ceiling (surface) at 0
    assert occ.inflated(pts).tolist() == [True, True, False, False, False, True, True]
    outside = np.array([[10.5, 0.0, -5.0], [0.0, -10.01, -5.0], [0.0, 0.0, 0.5], [0.0, 0.0, -10.5]])
    assert occ.inflated(outside).all() and occ.occupied(outside).all()
    assert not occ.contains(outside).any()
    occ.add(outside)  # ignored, counted
    assert occ.occupied_count == 0 and occ.dropped_points == 4


def test_queries_are_vectorised_and_first_hit_finds_the_pillar_surface(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.0, 0.5))
    starts = np.array([[-5.0, 0.0, -5.0], [-5.0, 3.0, -5.0], [-5.0, -0.3, -5.0]])
    ends = starts + np.array([10.0, 0.0, 0.0])
    hit, dist = occ.first_hit(starts, ends)
    assert hit.tolist() == [True, False, True]
    surface = 5.0 - 0.5 - cfg.inflation_m  # where the inflation begins along y = 0
    assert surface - 2 * cfg.resolution_m - 1e-9 <= dist[0] <= surface + 1e-9
    assert np.isinf(dist[1])
    assert occ.segment_free(starts, ends).tolist() == [False, True, False]
    many = np.random.default_rng(0).uniform([-9, -9, -9], [9, 9, -1], size=(10000, 3))
    assert occ.inflated(many).shape == (10000,) and occ.occupied(many).sum() <= occ.inflated(many).sum()


def test_nearest_free_cell(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.0, 0.5))
    inside = np.array([0.9, 0.0, -5.0])  # inside the inflation, 0.4 m from the surface
    assert occ.inflated(inside[None])[0]
    free = occ.nearest_free(inside, max_radius_m=1.0)
    assert free is not None and not occ.inflated(free[None])[0]
    assert np.linalg.norm(free - inside) <= 0.6
    assert free[0] > inside[0]  # outwards
    assert occ.nearest_free(np.array([0.0, 0.0, -5.0]), max_radius_m=0.5) is None


def test_bad_input_names_the_argument(build):
    occ = Occupancy(build.config())
    with pytest.raises(ValueError, match=r"points_m.*shape"):
        occ.add(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"points_m.*non-finite"):
        occ.inflated([[0.0, np.nan, -5.0]])
    with pytest.raises(ValueError, match="ends_m"):
        occ.first_hit(np.zeros((2, 3)), np.zeros((3, 3)))


def test_the_inflated_layer_at_a_depth_grows_with_the_inflation(build):
    pillar = build.pillar(0.0, 0.0, 0.5)
    layers = {}
    for inflation in (1.0, 1.5):
        occ = Occupancy(build.config(inflation_m=inflation))
        occ.add(pillar)
        layer = occ.inflated_layer(-5.0)
        assert np.all(np.abs(layer[:, 2] - (-5.0)) <= occ.resolution_m / 2 + 1e-9)
        assert occ.inflated(layer).all()  # every cell given is inflated ...
        ring = np.linalg.norm(layer[:, 0:2], axis=1)
        layers[inflation] = {tuple(c) for c in np.round(layer, 6)}
        # ... and together they reach out to the inflation from the pillar's surface, not much further
        assert inflation + 0.5 - occ.resolution_m <= ring.max() <= inflation + 0.5 + 2 * occ.resolution_m
    assert layers[1.0] < layers[1.5]  # a wider inflation: strictly more cells at that depth
    assert len(Occupancy(build.config()).inflated_layer(3.0)) == 0  # above the map
    assert len(Occupancy(build.config()).inflated_layer(-9.95)) > 0  # the floor band


def test_the_surface_below_a_point_is_the_highest_mapped_cell_under_it(build):
    occ = Occupancy(build.config())
    point = [1.0, 1.0, -3.0]
    assert occ.surface_below(point, radius_m=1.0) is None  # nothing mapped yet
    xs, ys = np.meshgrid(np.arange(-2.0, 4.0, 0.1), np.arange(-2.0, 4.0, 0.1))
    floor = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, -8.05)])
    occ.add(floor)
    assert occ.surface_below(point, radius_m=1.0) == pytest.approx(-8.05, abs=occ.resolution_m / 2)
    # a box top under part of the radius: the median follows what most of the columns see
    occ.add(build.box_shell([0.9, 0.9, -6.0], [1.1, 1.1, -5.0]))
    assert occ.surface_below(point, radius_m=1.0) == pytest.approx(-8.05, abs=occ.resolution_m / 2)
    assert occ.surface_below(point, radius_m=0.15, min_columns=1) == pytest.approx(-5.0, abs=occ.resolution_m)
    assert occ.surface_below([1.0, 1.0, -9.0], radius_m=1.0) is None  # the floor is above, not below
    assert occ.surface_below([50.0, 1.0, -3.0], radius_m=1.0) is None  # off the map
    for bad, name in (({"radius_m": 0.0}, "radius_m"), ({"radius_m": math.nan}, "radius_m")):
        with pytest.raises(ValueError, match=name):
            occ.surface_below(point, **bad)
    with pytest.raises(ValueError, match="min_columns"):
        occ.surface_below(point, radius_m=1.0, min_columns=0)


@settings(max_examples=100, deadline=None)
@given(arrays(np.int64, st.tuples(st.integers(0, 60), st.just(3)), elements=st.integers(-40, 260)))
def test_the_inside_mask_and_padded_indices_are_the_reference_formulas(build, idx):
    occ = Occupancy(build.config())
    want = np.all((idx >= 0) & (idx < np.asarray(occ.shape)), axis=1)
    assert np.array_equal(occ._inside(idx), want)
    inside = idx[want]
    assert np.array_equal(occ._padded_flat(inside), (inside + occ.pad) @ np.asarray(occ.strides))


@settings(max_examples=100, deadline=None)
@given(
    arrays(
        np.float64,
        st.tuples(st.integers(0, 80), st.just(3)),
        elements=st.one_of(st.floats(-12.0, 12.0), st.floats(-1e30, 1e30)),
    ),
    st.booleans(),
)
def test_the_cells_of_points_are_the_reference_formula_axis_by_axis(build, points, unique):
    occ = Occupancy(build.config())
    idx = np.floor((points - occ.origin_m) / occ.resolution_m)
    inside = np.all((idx >= 0) & (idx < np.asarray(occ.shape)), axis=1)
    want = np.ravel_multi_index(idx[inside].astype(np.int64).T, occ.shape)
    got = occ._cells(points, unique=unique)
    assert np.array_equal(got, np.unique(want) if unique else want)
    assert occ.dropped_points == points.shape[0] - np.count_nonzero(inside)


@settings(max_examples=30, deadline=None)
@given(st.lists(points_in_box, min_size=1, max_size=4))
def test_the_numpy_coverage_is_the_compiled_one(build, clouds):
    """The numpy fallback (np.add.at counts) and cover.c give the same counts and classes through
    a sequence of syncs that add and remove cells."""
    cfg = build.config()
    compiled, fallback = Occupancy(cfg), Occupancy(cfg)
    for cloud in clouds:
        compiled.sync(cloud + np.array([0.0, 0.0, -5.0]))
    assert native_error() is None, native_error()
    with pytest.MonkeyPatch.context() as m:
        m.setattr(occupancy_module, "_native_cover", lambda: None)
        for cloud in clouds:
            fallback.sync(cloud + np.array([0.0, 0.0, -5.0]))
    assert np.array_equal(compiled._ball_count, fallback._ball_count)
    assert np.array_equal(compiled._near_count, fallback._near_count)
    assert np.array_equal(compiled.cell_classes(), fallback.cell_classes())
    ref = Occupancy(cfg)
    ref.rebuild(clouds[-1] + np.array([0.0, 0.0, -5.0]))
    assert np.array_equal(compiled.cell_classes(), ref.cell_classes())
    assert np.array_equal(compiled._ball_count, ref._ball_count)  # the counts too: nothing left over
