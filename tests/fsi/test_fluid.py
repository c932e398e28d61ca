"""Projection-method flow solver: analytic solution, exact projection, free stream."""

import numpy as np
import pytest

from aptrl.solvers.fsi.fluid import FlowBoundaries, FluidSolver
from aptrl.solvers.fsi.grid import Grid

PERIODIC = FlowBoundaries(("periodic", "periodic"), ("periodic", "periodic"), (0.0, 0.0))
CHANNEL = FlowBoundaries(velocity=(0.1, 0.0))


def taylor_green_error(n: int, nu: float = 0.01, T: float = 1.0, cfl: float = 0.2,
                       stretch: float = 0.0, variable: bool = False) -> float:
    """Max error of ``u`` for the decaying Taylor-Green vortex on a periodic 2 pi box.

    Exact: ``u = cos x sin y F``, ``v = -sin x cos y F``, ``F = exp(-2 nu t)``; the
    nonlinear term is balanced by pressure, so advection errors are exercised.
    Time step proportional to h (fixed CFL), so the error measures space and time.
    ``stretch > 0`` maps the faces smoothly, ``x = xi + stretch sin xi``: spacing varying
    by a factor ``(1 + stretch) / (1 - stretch)`` across the box. ``variable``
    alternates steps of 1.5 and 0.5 times the nominal one (variable-step AB2).
    """
    xi = np.linspace(0, 2 * np.pi, n + 1)
    faces = xi + stretch * np.sin(xi)
    grid = Grid(faces, faces.copy())
    steps = int(np.ceil(T / (cfl * grid.dx.min())))
    steps += steps % 2  # whole pairs of variable steps
    X, Y = grid.u_points()
    u0 = np.cos(X) * np.sin(Y)
    Xv, Yv = grid.v_points()
    fluid = FluidSolver(grid, nu, T / steps, PERIODIC)
    fluid.state = fluid.initial_state(u0, -np.sin(Xv) * np.cos(Yv))
    for k in range(steps):
        dt = fluid.dt * ((1.5 if k % 2 == 0 else 0.5) if variable else 1.0)
        fluid.finish_step(*fluid.project(*fluid.predict(dt)), dt)
    assert fluid.state.t == pytest.approx(T)
    return float(np.max(np.abs(fluid.u - u0 * np.exp(-2 * nu * T))))


def test_taylor_green_second_order_in_space_and_time():
    errors = [taylor_green_error(n) for n in (32, 64, 128)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    # design order 2 (AB2, second-order fluxes, third-order limited reconstruction);
    # measured here: 2.4 and 3.4 (the reconstruction error dominates on coarse grids)
    assert np.all(orders >= 1.9), (errors, orders)
    assert errors[-1] < 1e-4


def test_taylor_green_second_order_on_a_stretched_grid():
    errors = [taylor_green_error(n, stretch=0.25) for n in (32, 64, 128)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders >= 1.9), (errors, orders)  # measured 2.5 and 2.2


def test_taylor_green_second_order_with_variable_steps():
    """AB2 with the step-ratio weights stays second order when dt alternates 1.5 / 0.5."""
    errors = [taylor_green_error(n, variable=True) for n in (32, 64, 128)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders >= 1.9), (errors, orders)


CHANNEL_GRIDS = {
    "uniform": Grid.uniform(40, 24, (-0.05, 0.15), (-0.06, 0.06)),
    "stretched": Grid.stretched(0.004, (-0.05, 0.15), (-0.06, 0.06), (-0.01, 0.04),
                                (-0.01, 0.01), 1.1),
}


def _random_channel_fluid(seed: int = 0, grid_name: str = "uniform") -> FluidSolver:
    grid = CHANNEL_GRIDS[grid_name]
    fluid = FluidSolver(grid, 1.084e-6, 5e-4, CHANNEL)
    rng = np.random.default_rng(seed)
    s = fluid.state
    s.u[2:-2, 2:-2] += 0.05 * rng.standard_normal(fluid.u.shape)
    s.v[2:-2, 2:-2] += 0.05 * rng.standard_normal(fluid.v.shape)
    fluid._set_boundary_faces(s.u, s.v)
    return fluid


@pytest.mark.parametrize("grid_name", CHANNEL_GRIDS)
def test_projection_is_exact_and_idempotent(grid_name):
    fluid = _random_channel_fluid(0, grid_name)
    u, v, phi = fluid.project(fluid.state.u, fluid.state.v)
    assert np.max(np.abs(fluid.divergence(u, v))) < 1e-12 * np.max(np.abs(u)) / fluid.grid.dx.min()
    u2, v2, phi2 = fluid.project(u, v)
    assert np.max(np.abs(u2 - u)) < 1e-13 and np.max(np.abs(phi2)) < 1e-15
    # boundary data untouched: inlet and walls
    assert np.all(u[2, 2:-2] == 0.1) and np.all(v[2:-2, 2] == 0.0) and np.all(v[2:-2, -3] == 0.0)


def test_subtract_gradient_refuses_a_potential_of_another_shape():
    """The gradient is subtracted in place by a compiled kernel that reads the grid's size
    from ``phi``: a potential of the wrong shape is refused, not read past the fields."""
    fluid = _random_channel_fluid(0, "uniform")
    u, v = fluid.state.u.copy(), fluid.state.v.copy()
    nx, ny = fluid.grid.shape
    for shape in ((nx + 1, ny), (nx, ny - 1), (2, nx, ny)):
        with pytest.raises(ValueError, match="phi must be"):
            fluid.subtract_gradient(u, v, np.zeros(shape))
    assert np.array_equal(u, fluid.state.u) and np.array_equal(v, fluid.state.v)


@pytest.mark.parametrize("grid_name", CHANNEL_GRIDS)
def test_steps_stay_divergence_free_and_conserve_mass(grid_name):
    fluid = _random_channel_fluid(1, grid_name)
    fluid.state = fluid.initial_state(fluid.u, fluid.v)
    for _ in range(20):
        fluid.step()
        assert np.max(np.abs(fluid.divergence(fluid.state.u, fluid.state.v))) < 1e-11
    dy = fluid.grid.dy
    assert np.sum(fluid.u[-1] * dy) == pytest.approx(np.sum(fluid.u[0] * dy), rel=1e-12)


@pytest.mark.parametrize("grid_name", CHANNEL_GRIDS)
def test_free_stream_preserved_exactly(grid_name):
    fluid = FluidSolver(CHANNEL_GRIDS[grid_name], 1.084e-6, 5e-4, CHANNEL)
    for _ in range(10):
        fluid.step()
    assert np.all(fluid.u == 0.1) and np.all(fluid.v == 0.0)
    assert np.all(fluid.pressure == 0.0)


@pytest.mark.parametrize("x_sides", [("velocity", "outlet"), ("velocity", "velocity")])
def test_compiled_ghost_fill_equals_the_slice_assignments(x_sides):
    """The compiled ghost fill (inflow, outlet and wall sides) writes what the slice
    assignments write, corners included, bit for bit."""
    grid = Grid.stretched(0.1, (-2.0, 3.0), (-1.5, 1.5), (-0.5, 1.0), (-0.5, 0.5), 1.3)
    fluid = FluidSolver(grid, 1e-3, 1e-3, FlowBoundaries(x=x_sides, velocity=(0.3, -0.2)), check=False)
    rng = np.random.default_rng(3)
    u, v = rng.standard_normal(fluid.state.u.shape), rng.standard_normal(fluid.state.v.shape)
    u1, v1, u2, v2 = u.copy(), v.copy(), u.copy(), v.copy()
    fluid.fill_ghosts(u1, v1)
    fluid._fill_ghosts_by_slices(u2, v2)
    assert np.array_equal(u1, u2) and np.array_equal(v1, v2)
    assert not np.array_equal(u1, u)  # the ghosts were written


# -- stability envelope ----------------------------------------------------------------------------
def _ab2_growth(cfl: float, d: float) -> float:
    """Largest amplification factor of AB2 with the third-order upwind-biased fluxes and the
    5-point Laplacian on square cells (von Neumann), over wave numbers and flow directions."""
    theta = np.linspace(0, np.pi, 61)
    tx, ty = np.meshgrid(theta, theta, indexing="ij")
    face = lambda t: (5 + 2 * np.exp(1j * t) - np.exp(-1j * t)) / 6  # noqa: E731
    worst = 0.0
    for angle in np.linspace(0, np.pi / 4, 6):
        w = np.cos(angle) / (np.cos(angle) + np.sin(angle))
        z = (-cfl * w * face(tx) * (1 - np.exp(-1j * tx)) - cfl * (1 - w) * face(ty) * (1 - np.exp(-1j * ty))
             - 2 * d * (2 - np.cos(tx) - np.cos(ty)))
        b, c = -(1 + 1.5 * z), 0.5 * z
        root = np.sqrt(b * b - 4 * c)
        worst = max(worst, float(np.max(np.maximum(np.abs(-b + root), np.abs(-b - root)) / 2)))
    return worst


@pytest.mark.parametrize("d", [0.0, 0.05, 0.1])
def test_stable_cfl_table_is_the_von_neumann_bound(d):
    from aptrl.solvers.fsi.fluid import stable_cfl

    limit = stable_cfl(d)
    assert _ab2_growth(0.97 * limit, d) <= 1 + 1e-9 < _ab2_growth(1.03 * limit + 1e-3, d)


def test_a_step_outside_the_envelope_is_refused_with_the_limit_and_value():
    from aptrl.solvers.fsi.fluid import stable_cfl

    grid = Grid.uniform(32, 32, (0.0, 1.0), (0.0, 1.0))
    h = 1.0 / 32
    with pytest.raises(ValueError, match=r"viscous number .* = 0\.13 .* limit 0\.125"):
        FluidSolver(grid, 1.0, 0.13 * h**2, CHANNEL)
    # nu dt / h^2 = 0.1 allows CFL 0.15; a free stream of 0.1 at dt = 2 h has CFL 0.2
    nu = 0.1 * h**2 / (2 * h)
    with pytest.raises(ValueError, match=r"advective CFL 0\.2 of the initial flow exceeds 0\.15"):
        FluidSolver(grid, nu, 2 * h, CHANNEL)
    fluid = FluidSolver(grid, nu, 2 * h, CHANNEL, check=False)
    dt = fluid.largest_stable_dt()
    assert fluid.cfl(dt) == pytest.approx(stable_cfl(fluid.viscous_number(dt)), rel=1e-6)
    FluidSolver(grid, nu * dt / (2 * h), dt, CHANNEL)  # inside: accepted
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        FluidSolver(grid, nu, 0.0, CHANNEL)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_cfl_is_nan_for_a_non_finite_face_anywhere(bad):
    """The CFL number carries the blow-up check (one compiled pass): any non-finite physical
    face, the last ones included, makes it NaN; a finite flow gives the plain rate."""
    from aptrl.solvers.fsi.fluid import G, _courant_rate

    fluid = _random_channel_fluid(grid_name="stretched")
    s = fluid.state
    assert fluid.cfl() == fluid.dt * _courant_rate(s.u, s.v, fluid._inv_dx, fluid._inv_dy)
    nx, ny = fluid.grid.shape
    for array, index in ((s.u, (G + 3, G + 5)), (s.u, (G + nx, G + ny - 1)), (s.v, (G + 2, G + ny)),
                         (s.v, (G, G))):
        kept = array[index]
        array[index] = bad
        assert np.isnan(fluid.cfl()), index
        array[index] = kept
    assert np.isfinite(fluid.cfl())


def test_courant_rate_is_the_largest_cell_rate():
    """The compiled CFL rate (a column-wise maximum, for SIMD) is numpy's cell-by-cell maximum of
    max|u faces|/dx + max|v faces|/dy (to round-off: the kernel multiplies by 1/dx)."""
    from aptrl.solvers.fsi.fluid import G, _courant_rate

    fluid = _random_channel_fluid(3, grid_name="stretched")
    u, v = fluid.u, fluid.v  # physical faces
    dx, dy = fluid.grid.dx, fluid.grid.dy
    cells = (np.maximum(np.abs(u[:-1]), np.abs(u[1:])) / dx[:, None]
             + np.maximum(np.abs(v[:, :-1]), np.abs(v[:, 1:])) / dy[None, :])
    s = fluid.state
    assert _courant_rate(s.u, s.v, fluid._inv_dx, fluid._inv_dy) == pytest.approx(cells.max(), rel=1e-15)
    assert s.u.shape[0] == u.shape[0] + 2 * G  # the kernel reads the ghosted arrays


def test_outlet_face_is_convected_upwind():
    """The outlet face of the prediction obeys d u/d t + U_c d u/d x = 0, first-order upwind over
    the last face spacing (one compiled pass)."""
    from aptrl.solvers.fsi.fluid import G

    fluid = _random_channel_fluid(4, grid_name="stretched")
    s = fluid.state
    u0 = s.u.copy()
    dt = fluid.dt
    us, _ = fluid.predict(dt)
    i = us.shape[0] - G - 1
    speed = fluid.bc.velocity[0] if fluid.bc.outflow_speed is None else fluid.bc.outflow_speed
    expected = u0[i, G:-G] - dt * speed * (u0[i, G:-G] - u0[i - 1, G:-G]) / (fluid.xu[i] - fluid.xu[i - 1])
    assert fluid.bc.x[1] == "outlet"
    np.testing.assert_allclose(us[i, G:-G], expected, rtol=0, atol=1e-15)
