"""The occupancy grid for planners: walls in the height band occupied, the floor and the
ceiling not, the space the cameras saw through free, what lies behind the walls unknown."""
import numpy as np
import pytest

from gs_core.occupancy import FREE, OCCUPIED, UNKNOWN, GridSpec, occupancy_grid


def _room(rng, half_x=2.0, half_y=1.5, floor_z=-1.2, ceiling_z=1.3, per_m2=400):
    """Gaussians on the walls, floor and ceiling of a box room around the origin."""
    pieces = []
    for x in (-half_x, half_x):
        n = int(per_m2 * 2 * half_y * (ceiling_z - floor_z))
        pieces.append(np.c_[np.full(n, x), rng.uniform(-half_y, half_y, n), rng.uniform(floor_z, ceiling_z, n)])
    for y in (-half_y, half_y):
        n = int(per_m2 * 2 * half_x * (ceiling_z - floor_z))
        pieces.append(np.c_[rng.uniform(-half_x, half_x, n), np.full(n, y), rng.uniform(floor_z, ceiling_z, n)])
    for z in (floor_z, ceiling_z):
        n = int(per_m2 * 4 * half_x * half_y)
        pieces.append(np.c_[rng.uniform(-half_x, half_x, n), rng.uniform(-half_y, half_y, n), np.full(n, z)])
    return np.concatenate(pieces)


def test_walls_are_occupied_the_room_free_and_beyond_the_walls_unknown():
    rng = np.random.default_rng(0)
    means = _room(rng)
    outside = np.array([[3.5, 0.0, 0.0], [3.5, 0.01, 0.0], [3.5, 0.02, 0.0]])      # seen through no ray
    means = np.concatenate([means, outside])
    grid = occupancy_grid(means, np.full(len(means), 0.9), np.zeros((1, 3)), GridSpec(resolution_m=0.1))
    assert grid.cells.dtype == np.int8 and grid.resolution_m == 0.1
    at = lambda x, y: grid.cells[grid.cell_of((x, y))]          # noqa: E731
    assert at(2.0, 0.3) == at(-2.0, -1.0) == at(0.5, 1.5) == at(-1.2, -1.5) == OCCUPIED
    assert at(0.0, 0.0) == at(1.5, 1.0) == at(-1.7, -1.2) == FREE         # floor and ceiling block nothing
    assert at(3.5, 0.0) == OCCUPIED and at(3.0, 0.0) == UNKNOWN           # behind the wall: not seen through
    assert at(2.5, 1.0) == UNKNOWN
    inside = grid.cells[grid.cell_of((-1.8, -1.3))[0]:grid.cell_of((1.8, 1.3))[0] + 1,
                        grid.cell_of((-1.8, -1.3))[1]:grid.cell_of((1.8, 1.3))[1] + 1]
    assert (inside == FREE).mean() > 0.99


def test_transparent_and_out_of_band_gaussians_and_lone_floaters_occupy_nothing():
    means = np.array([[1.0, 0.0, 0.0], [1.0, 0.01, 0.0],        # transparent pair
                      [0.0, 1.0, 2.0], [0.0, 1.01, 2.0],        # above the band
                      [-1.0, 0.0, 0.0]])                        # a lone floater
    opacities = np.array([0.1, 0.1, 0.9, 0.9, 0.9])
    grid = occupancy_grid(means, opacities, np.zeros((1, 3)), GridSpec(resolution_m=0.1))
    assert not (grid.cells == OCCUPIED).any()


def test_an_empty_map_is_one_unknown_cell_and_a_bad_spec_is_refused():
    grid = occupancy_grid(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
    assert grid.cells.shape == (1, 1) and grid.cells[0, 0] == UNKNOWN
    with pytest.raises(ValueError, match="band"):
        GridSpec(min_z_m=1.0, max_z_m=0.0)
