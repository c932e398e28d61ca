"""The fast pressure solver against a sparse direct solve of the same operator."""

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from aptrl.solvers.fsi.grid import Grid
from aptrl.solvers.fsi.poisson import PoissonSolver

SIDES = [
    (("neumann", "dirichlet"), ("neumann", "neumann")),  # the fin-ray domain
    (("dirichlet", "neumann"), ("dirichlet", "dirichlet")),
    (("periodic", "periodic"), ("neumann", "dirichlet")),
]

GRIDS = {
    "uniform": Grid.uniform(24, 17, (-1.0, 2.0), (-1.0, 1.0)),
    "stretched": Grid.stretched(0.1, (-2.0, 4.0), (-2.5, 2.5), (-0.5, 1.5), (-0.6, 0.6), 1.1),
}


@pytest.mark.parametrize("grid_name", GRIDS)
@pytest.mark.parametrize(("x_sides", "y_sides"), SIDES)
@pytest.mark.parametrize("method", ["auto", "dense", "lines"])
def test_equals_sparse_direct_solve(grid_name, x_sides, y_sides, method):
    grid = GRIDS[grid_name]
    solver = PoissonSolver(grid, x_sides, y_sides, method=method)
    rhs = np.random.default_rng(0).standard_normal(grid.shape)
    exact = spla.spsolve(solver.operator().tocsc(), rhs.ravel()).reshape(grid.shape)
    phi = solver.solve(rhs)
    assert np.max(np.abs(phi - exact)) <= 1e-10 * np.max(np.abs(exact))


@pytest.mark.parametrize("method", ["auto", "dense"])
def test_singular_all_neumann_returns_zero_mean_solution(method):
    grid = GRIDS["stretched"]
    solver = PoissonSolver(grid, ("neumann", "neumann"), ("periodic", "periodic"), method=method)
    assert solver.method == ("lines along x" if method == "auto" else "dense")
    rhs = np.random.default_rng(1).standard_normal(grid.shape)
    area = grid.dx[:, None] * grid.dy[None, :]
    rhs -= np.sum(rhs * area) / area.sum()  # compatibility: zero integral
    phi = solver.solve(rhs)
    residual = (solver.operator() @ phi.ravel()).reshape(grid.shape) - rhs
    assert np.max(np.abs(residual)) < 1e-9 * np.max(np.abs(rhs))
    assert abs(np.sum(phi * area)) < 1e-10 * np.sum(np.abs(phi) * area)


@pytest.mark.parametrize("grid_name", GRIDS)
def test_batched_right_hand_sides(grid_name):
    grid = GRIDS[grid_name]
    solver = PoissonSolver(grid)
    rhs = np.random.default_rng(2).standard_normal((3, *grid.shape))
    batched = solver.solve(rhs)
    for k in range(3):
        np.testing.assert_allclose(batched[k], solver.solve(rhs[k]), rtol=0, atol=1e-12)


def test_stretched_grid_is_uniform_in_its_core():
    grid = GRIDS["stretched"]
    core = (grid.xc > -0.5) & (grid.xc < 1.5)
    np.testing.assert_allclose(grid.dx[core], 0.1, rtol=1e-12)
    assert grid.xf[0] == -2.0 and grid.xf[-1] == 4.0
    assert np.max(grid.dx[1:] / grid.dx[:-1]) <= 1.1 + 1e-12


def test_stretched_grid_rejects_a_core_less_than_a_cell_from_the_end():
    with pytest.raises(ValueError, match="core box"):
        Grid.stretched(0.1, (-1.0, 1.0), (-1.0, 1.0), (-0.95, 0.5), (-0.5, 0.5))


def test_method_selection():
    """Transforms where the spacing is uniform; line solves along the larger stretched direction."""
    assert PoissonSolver(GRIDS["uniform"]).method == "transforms"
    stretched = GRIDS["stretched"]
    nx, ny = stretched.shape
    assert PoissonSolver(stretched).method == "lines along " + ("x" if nx >= ny else "y")
    assert PoissonSolver(stretched, ("periodic", "periodic"), ("neumann", "dirichlet")).method == "lines along y"
    with pytest.raises(ValueError, match="method"):
        PoissonSolver(stretched, method="cholesky")


@pytest.mark.parametrize("grid_name", GRIDS)
def test_local_right_hand_side(grid_name):
    """A source near the body only (the coupling's corrections) takes the sparse forward path."""
    grid = GRIDS[grid_name]
    solver = PoissonSolver(grid, method="lines")
    rhs = np.zeros(grid.shape)
    rhs[5:9, 3:6] = np.random.default_rng(3).standard_normal((4, 3))
    exact = spla.spsolve(solver.operator().tocsc(), rhs.ravel()).reshape(grid.shape)
    assert np.max(np.abs(solver.solve(rhs) - exact)) <= 1e-10 * np.max(np.abs(exact))


@pytest.mark.parametrize("grid_name", GRIDS)
@pytest.mark.parametrize(("x_sides", "y_sides"), SIDES)
@pytest.mark.parametrize("method", ["auto", "dense", "lines"])
def test_spectral_halves_add_and_synthesise_on_a_box(grid_name, x_sides, y_sides, method):
    """solve = synthesise(solve_spectral); coefficients of two right-hand sides add to those
    of their sum; a box synthesis equals the box of the whole field."""
    grid = GRIDS[grid_name]
    solver = PoissonSolver(grid, x_sides, y_sides, method=method)
    rng = np.random.default_rng(4)
    a = rng.standard_normal(grid.shape)
    b = np.zeros(grid.shape)
    b[6:9, 4:7] = rng.standard_normal((3, 3))  # a local source: the sparse forward path
    hat = solver.solve_spectral(a) + solver.solve_spectral(b)
    whole = solver.solve(a + b)
    assert np.max(np.abs(solver.synthesise(hat) - whole)) <= 1e-10 * np.max(np.abs(whole))
    xs, ys = slice(3, 11), slice(2, 9)
    box = solver.synthesise_box(hat, xs, ys)
    assert box.shape == (8, 7)
    assert np.max(np.abs(box - whole[xs, ys])) <= 1e-10 * np.max(np.abs(whole))


@pytest.mark.parametrize("grid_name", GRIDS)
@pytest.mark.parametrize("method", ["auto", "dense", "lines"])
def test_a_source_given_on_its_box(grid_name, method):
    grid = GRIDS[grid_name]
    solver = PoissonSolver(grid, method=method)
    xs, ys = slice(5, 9), slice(3, 7)
    block = np.random.default_rng(6).standard_normal((4, 4))
    rhs = np.zeros(grid.shape)
    rhs[xs, ys] = block
    whole = solver.solve(rhs)
    from_box = solver.synthesise(solver.solve_spectral(block, (xs, ys)))
    assert np.max(np.abs(from_box - whole)) <= 1e-10 * np.max(np.abs(whole))


@pytest.mark.parametrize("sides", [("neumann", "neumann"), ("dirichlet", "dirichlet")])
def test_mirror_symmetric_direction_is_folded_and_equals_its_dense_basis(sides):
    """Mirror-symmetric cells (the fin ray's cross-stream direction) apply the basis as two
    half-size products on folded data; the result is the dense basis's to round-off, for one
    field and for a batch, along either axis."""
    from aptrl.solvers.fsi.poisson import _apply, _Diagonalisation1D

    faces = GRIDS["stretched"].yf
    d = _Diagonalisation1D.build(faces, sides, "dense")
    assert d.fold is not None
    n = faces.size - 1
    np.testing.assert_allclose(d.B @ d.F, np.eye(n), atol=1e-12)
    # the eigenvalues are those of the unfolded operator (another order: even modes, then odd)
    unfolded = _Diagonalisation1D.build(faces * (1 + 1e-9 * np.linspace(0, 1, faces.size)), sides, "dense")
    assert unfolded.fold is None
    scale = np.abs(unfolded.eigenvalues).max()  # (the zero mode of the Neumann sides: round-off)
    np.testing.assert_allclose(np.sort(d.eigenvalues), np.sort(unfolded.eigenvalues), rtol=1e-6, atol=1e-12 * scale)
    rng = np.random.default_rng(3)
    for a, axis in ((rng.standard_normal((7, n)), -1), (rng.standard_normal((n, 5)), -2),
                    (rng.standard_normal((3, 4, n)), -1)):
        for folded, matrix in ((d.forward(a, axis), d.F), (d.backward(a, axis), d.B)):
            dense = _apply(matrix, a, axis)
            assert np.max(np.abs(folded - dense)) <= 1e-13 * np.max(np.abs(dense))


def test_fold_needs_an_even_count_equal_sides_and_mirrored_widths():
    from aptrl.solvers.fsi.poisson import _mirror_symmetric

    width = np.array([2.0, 1.0, 1.0, 2.0])
    assert _mirror_symmetric(width, ("neumann", "neumann"))
    assert not _mirror_symmetric(width, ("neumann", "dirichlet"))
    assert not _mirror_symmetric(width, ("periodic", "periodic"))
    assert not _mirror_symmetric(np.array([2.0, 1.0, 2.0]), ("neumann", "neumann"))
    assert not _mirror_symmetric(np.array([2.0, 1.0, 1.0, 2.1]), ("neumann", "neumann"))
