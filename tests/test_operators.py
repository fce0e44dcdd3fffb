"""The MPS models on a regular lattice, away from walls: eq 19 exact for linear fields,
eq 18 exact for quadratic fields (the lattice is isotropic to second order)."""
import numpy as np
import pytest

from mpsflow.mps import operators as op
from mpsflow.neighbors import NeighborList


def lattice(dim, m, l0):
    g = (np.arange(m) + 0.5) * l0
    return np.stack(np.meshgrid(*([g] * dim), indexing="ij"), -1).reshape(-1, dim).copy()


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_of_linear_field_is_exact(dim):
    l0 = 0.01
    m = 13 if dim == 2 else 9
    pos = lattice(dim, m, l0)
    re = 2.1 * l0
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, re, 0.0)
    nl.build(pos)
    n0, _ = op.lattice_constants(dim, re, l0)
    a = np.array([3.0, -2.0, 0.5][:dim])
    phi = pos @ a + 7.0
    inner = np.all(np.abs(pos - pos.mean(0)) < (m / 2 - 3) * l0, axis=1)
    every = np.ones(len(pos), bool)
    g = op.gradient(pos, phi, *nl.full, re, dim / n0, every, inner, np.zeros(dim), False)
    err = np.abs(g[inner] - a).max() / np.abs(a).max()
    assert inner.sum() > 5
    assert err < 1e-10


@pytest.mark.parametrize("dim", [2, 3])
def test_laplacian_of_quadratic_field_is_exact(dim):
    l0 = 0.02
    m = 15 if dim == 2 else 11
    pos = lattice(dim, m, l0)
    re = 3.1 * l0
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, re, 0.0)
    nl.build(pos)
    n0, lam = op.lattice_constants(dim, re, l0)
    c = np.array([1.5, -0.7, 2.0][:dim])
    phi = ((pos**2) @ c + pos[:, 0] * 0.3 + 1.0).reshape(-1, 1)
    exact = 2 * c.sum()
    inner = np.all(np.abs(pos - pos.mean(0)) < (m / 2 - 4) * l0, axis=1)
    every = np.ones(len(pos), bool)
    lap = op.laplacian(pos, phi, *nl.full, re, 2 * dim / (lam * n0), every, inner, np.zeros(dim))
    assert inner.sum() > 1
    assert np.abs(lap[inner, 0] - exact).max() / abs(exact) < 1e-10


@pytest.mark.parametrize("dim", [2, 3])
def test_divergence_of_linear_field_is_exact_and_the_fused_pass_is_both_passes(dim):
    """Eq 19's inner-product divergence of u = A x is tr A on the lattice's interior (the lattice's
    second moment is isotropic), and the step's one pass (number density, count and divergence,
    ``number_density_count_and_divergence``) gives what the two kernels give (to rounding: each
    loop sums in its own vectorised order), also with the divergence at another radius than the
    number density's and on disordered particles."""
    l0 = 0.01
    m = 13 if dim == 2 else 9
    pos = lattice(dim, m, l0)
    re = 2.1 * l0
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, 2.6 * l0, 0.2 * l0)
    nl.build(pos)
    n0, _ = op.lattice_constants(dim, re, l0)
    A = np.array([[0.8, -0.3, 0.2], [0.5, -1.9, 0.4], [0.1, 0.7, 0.6]])[:dim, :dim]
    u = pos @ A.T + 1.0
    inner = np.all(np.abs(pos - pos.mean(0)) < (m / 2 - 3) * l0, axis=1)
    every = np.ones(len(pos), bool)
    zero = np.zeros(dim)
    div = op.divergence(pos, u, *nl.short, re, dim / n0, every, inner, zero)
    assert inner.sum() > 5
    assert np.abs(div[inner] - np.trace(A)).max() < 1e-10 * np.abs(A).max()
    assert not div[~inner].any()  # zero off dst
    rng = np.random.default_rng(3)
    for p in (pos, pos + rng.uniform(-0.2, 0.2, pos.shape) * l0):
        nl.build(p)
        src = rng.random(len(p)) < 0.8
        for re_div in (re, 2.4 * l0):
            n, cnt, d = op.number_density_count_and_divergence(p, *nl.short, re, u, re_div, dim / n0, src, inner, zero)
            n1, c1 = op.number_density_and_count(p, *nl.short, re, zero)
            # the same sums, each loop's own order (jit.FASTMATH lets LLVM reorder them): equal to rounding
            assert np.array_equal(cnt, c1)
            assert np.abs(n - n1).max() <= 1e-14 * n1.max()
            d1 = op.divergence(p, u, *nl.short, re_div, dim / n0, src, inner, zero)
            assert np.abs(d - d1).max() <= 1e-13 * np.abs(d1).max()
            assert np.array_equal(d != 0, d1 != 0)


def test_number_density_of_full_lattice_is_n0():
    l0 = 0.01
    pos = lattice(2, 15, l0)
    re = 2.1 * l0
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, re, 0.3 * l0)
    nl.build(pos)
    n = op.number_density(pos, *nl.full, re, np.zeros(2))
    n0, _ = op.lattice_constants(2, re, l0)
    inner = np.all(np.abs(pos - pos.mean(0)) < 4 * l0, axis=1)
    np.testing.assert_allclose(n[inner], n0, rtol=1e-12)
    # the reference values for re = 2.1 l0 in 2D: 4 (1.1) + 4 (2.1/sqrt 2 - 1) + 4 (0.05)
    assert n0 == pytest.approx(4 * 1.1 + 4 * (2.1 / np.sqrt(2) - 1) + 4 * 0.05, rel=1e-12)


def test_neighbor_list_matches_brute_force_and_periodic_images():
    rng = np.random.default_rng(1)
    pos = rng.random((400, 2))
    nl = NeighborList([0, 0], [1, 1], 0.1, 0.02, period=[1.0, 0.0])
    nl.build(pos)
    d = pos[None, :, :] - pos[:, None, :]
    d[..., 0] -= np.round(d[..., 0])
    r = np.sqrt((d**2).sum(-1))
    for i in range(0, 400, 37):
        want = set(np.flatnonzero((r[i] < 0.12) & (np.arange(400) != i)))
        got = set(nl.idx[nl.ptr[i]:nl.ptr[i + 1]].tolist())
        assert got == want


def _listed_holds_every_neighbour(nl, pos, cutoff, short_cutoff, period):
    """Every pair closer than the cutoff (short cutoff) is in the row (its short part): brute force."""
    d = pos[None, :, :] - pos[:, None, :]
    for a in range(pos.shape[1]):
        if period[a] > 0:
            d[..., a] -= period[a] * np.round(d[..., a] / period[a])
    r = np.sqrt((d ** 2).sum(-1))
    np.fill_diagonal(r, np.inf)
    ptr, end, idx = nl.full
    _, send, _ = nl.short
    for i in range(len(pos)):
        if not set(np.flatnonzero(r[i] < cutoff).tolist()) <= set(idx[ptr[i]:end[i]].tolist()):
            return False
        if not set(np.flatnonzero(r[i] < short_cutoff).tolist()) <= set(idx[ptr[i]:send[i]].tolist()):
            return False
    return True


@pytest.mark.parametrize("dim", [2, 3])
def test_verlet_list_kept_while_every_separation_changed_less_than_the_skin(dim):
    """The rebuild rule (``displacement_spread2``): a drift common to all particles, or to the moving
    ones beside fixed walls, keeps the list as long as no pair's separation can have changed by
    the skin, and the list always holds every neighbour (brute force after every update); particles
    moving head-on at random signs are rebuilt for at skin/2 as before."""
    rng = np.random.default_rng(11)
    cutoff, skin, short = 0.1, 0.02, 0.06
    n = 400 if dim == 2 else 1500
    period = np.array([1.0] + [0.0] * (dim - 1))
    x = np.eye(dim)[0]
    slant = np.array([0.6, 0.8]) if dim == 2 else np.array([0.48, 0.64, 0.6])  # a unit vector
    pos0 = 0.1 + 0.8 * rng.random((n, dim))
    # 1. a common drift along x: far beyond skin/2 (0.01) and no rebuild
    nl = NeighborList([0] * dim, [1] * dim, cutoff, skin, period=period, short_cutoff=short)
    nl.build(pos0)
    for k in range(1, 6):
        pos = pos0 + 0.009 * k * x
        assert not nl.update(pos)
        assert _listed_holds_every_neighbour(nl, pos, cutoff, short, period)
    # 2. half the particles fixed (walls), the others drifting: kept while the drift is under the skin
    nl.build(pos0)
    moving = rng.random(n) < 0.5
    for drift, rebuilt in ((0.006, False), (0.012, False), (0.0195, False), (0.0205, True)):
        pos = pos0.copy()
        pos[moving] += drift * slant
        assert nl.update(pos) == rebuilt
        assert _listed_holds_every_neighbour(nl, pos, cutoff, short, period)
    # 3. head-on (random signs along x): the spread is each one's displacement, rebuilt past skin/2
    nl.build(pos0)
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    for v, rebuilt in ((0.004, False), (0.0095, False), (0.0105, True)):
        pos = pos0.copy()
        pos[:, 0] += sign * v
        assert nl.update(pos) == rebuilt
        assert _listed_holds_every_neighbour(nl, pos, cutoff, short, period)
    # a list kept past skin/2 of head-on motion would miss pairs: the check above can fail
    nl.build(pos0)
    pos = pos0.copy()
    pos[:, 0] += sign * 0.0195
    assert not _listed_holds_every_neighbour(nl, pos, cutoff, short, period)


def test_inactive_particles_get_no_row_but_stay_neighbours():
    """MPS's dummy particles: no list of their own (the search skips them), yet every active row
    within reach still lists them, as a brute-force search does."""
    rng = np.random.default_rng(4)
    pos = rng.random((500, 3))
    active = rng.random(500) < 0.6
    nl = NeighborList([0, 0, 0], [1, 1, 1], 0.15, 0.03, short_cutoff=0.1)
    nl.build(pos, active)
    r = np.sqrt(((pos[None, :, :] - pos[:, None, :]) ** 2).sum(-1))
    ptr, end, idx = nl.full
    assert np.all(end[~active] == ptr[:-1][~active])  # empty rows
    for i in np.flatnonzero(active):
        want = set(np.flatnonzero((r[i] < 0.18) & (np.arange(500) != i)).tolist())
        assert set(idx[ptr[i]:end[i]].tolist()) == want
    assert (~active[idx]).sum() > 0.3 * len(idx)  # inactive neighbours are there


@pytest.mark.parametrize("dim", [2, 3])
def test_near_mask_from_the_marked_rows_is_the_brute_force_layer(dim):
    """The free-surface layer (marked particles and the dst particles within re of one), taken from
    the few marked rows and from every dst row, against a brute-force search: with inactive
    particles (no row: never in the layer unless marked) and a periodic axis."""
    from mpsflow.mps.operators import _near_mask_of_rows, near_mask

    rng = np.random.default_rng(7 + dim)
    n = 600 if dim == 2 else 900
    pos = rng.random((n, dim))
    period = np.array([1.0] + [0.0] * (dim - 1))
    active = rng.random(n) < 0.8
    nl = NeighborList([0] * dim, [1] * dim, 0.15, 0.03, period=period, short_cutoff=0.1)
    nl.build(pos, active)
    d = pos[None, :, :] - pos[:, None, :]
    d[..., 0] -= np.round(d[..., 0])
    r = np.sqrt((d ** 2).sum(-1))
    marked = active & (rng.random(n) < 0.1)
    dst = rng.random(n) < 0.7
    re = 0.09
    close = (r < re) & marked[None, :] & active[:, None]
    np.fill_diagonal(close, False)
    want = dst & (marked | close.any(1))
    for lst in (nl.full, nl.short):
        got = near_mask(pos, *lst, re, marked, dst, period, nl.active)
        assert np.array_equal(got, want)
        assert np.array_equal(_near_mask_of_rows(pos, *lst, re, marked, dst, period), want)
    assert want.sum() > 2 * (dst & marked).sum()  # the layer is more than the marked ones
    with_inactive = marked | ~active  # a marked particle without a row: the dst rows are scanned
    close = (r < re) & with_inactive[None, :] & active[:, None]
    np.fill_diagonal(close, False)
    assert np.array_equal(near_mask(pos, *nl.full, re, with_inactive, dst, period, nl.active),
                          dst & (with_inactive | close.any(1)))


def test_short_list_is_the_prefix_of_each_row_within_its_radius():
    rng = np.random.default_rng(2)
    pos = rng.random((400, 2))
    nl = NeighborList([0, 0], [1, 1], 0.1, 0.02, period=[1.0, 0.0], short_cutoff=0.06)
    nl.build(pos)
    d = pos[None, :, :] - pos[:, None, :]
    d[..., 0] -= np.round(d[..., 0])
    r = np.sqrt((d**2).sum(-1))
    ptr, send, idx = nl.short
    assert nl.full[1].shape == send.shape
    for i in range(400):
        near = set(np.flatnonzero((r[i] < 0.08) & (np.arange(400) != i)).tolist())  # short cutoff + skin
        ring = set(np.flatnonzero((r[i] >= 0.08) & (r[i] < 0.12)).tolist())  # the rest of cutoff + skin
        assert sorted(idx[ptr[i]:send[i]].tolist()) == sorted(near)
        assert sorted(idx[send[i]:ptr[i + 1]].tolist()) == sorted(ring)
    assert 0 < (send - ptr[:-1]).sum() < 0.6 * len(idx)


@pytest.mark.parametrize("dim", [2, 3])
def test_renormalised_gradient_is_exact_for_linear_fields_on_disordered_particles(dim):
    pos, nl, re, coef = _disordered(3, dim)
    a = np.array([3.0, -2.0, 1.5])[:dim]
    phi = pos @ a + 7.0
    every = np.ones(len(pos), bool)
    g = op.gradient_renormalised(pos, phi, *nl.full, re, coef, every, every, np.zeros(dim))
    assert np.abs(g - a).max() < 1e-9  # everywhere, edges and corners included


def _disordered(seed=3, dim=2):
    """A disordered block of particles (13 x 13 in 2D, 7 x 7 x 7 in 3D), its neighbour list within
    re = 2.1 l0, and eq 19's coefficient d / n0."""
    l0 = 0.01
    rng = np.random.default_rng(seed)
    side = 13 if dim == 2 else 7
    pos = lattice(dim, side, l0) + 0.15 * l0 * rng.standard_normal((side ** dim, dim))
    re = 2.1 * l0
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, re, 0.0)
    nl.build(pos)
    n0, _ = op.lattice_constants(dim, re, l0)
    return pos, nl, re, dim / n0


def test_renormalised_divergence_is_exact_for_linear_fields_on_disordered_particles():
    pos, nl, re, coef = _disordered()
    a = np.array([[3.0, -2.0], [0.5, 4.0]])
    u = pos @ a.T + 1.0  # u_c = a[c, :] . r, div u = trace a = 7
    every = np.ones(len(pos), bool)
    div = op.divergence_renormalised(pos, u, *nl.full, re, coef, every, every, np.zeros(2))
    assert np.abs(div - np.trace(a)).max() < 1e-9
    plain = op.divergence(pos, u, *nl.full, re, coef, every, every, np.zeros(2))
    assert np.abs(plain - np.trace(a)).max() > 0.1  # eq 19's form is not (the reason for the option)


@pytest.mark.parametrize("dim", [2, 3])
def test_renormalised_gradient_matrix_is_the_renormalised_gradient(dim):
    """The least-squares real pressure's matrix G P equals gradient_renormalised on its rows and the
    plain eq 19 on the others; the columns of P = 0 (free surface) particles are left out. (2D and
    3D: each has its own kernels, written out.)"""
    pos, nl, re, coef = _disordered(5, dim)
    n = len(pos)
    rng = np.random.default_rng(1)
    phi = rng.standard_normal(n)
    surface = np.zeros(n, bool)
    surface[:13] = True
    phi[surface] = 0.0
    unknown = np.full(n, -1, np.int64)
    unknown[~surface] = np.arange((~surface).sum())
    from mpsflow.mps.ppe import BlockRows

    rows = np.arange(n, dtype=np.int64)
    renorm = np.arange(n) % 2 == 0
    every = np.ones(n, bool)
    ptr, end, idx = nl.full
    start = np.concatenate([[0], np.cumsum(end - ptr[:n] + 1)]).astype(np.int64)
    m = int((~surface).sum())
    col, val = op.gradient_block_storage(int(start[-1]), dim)
    stop = op.gradient_matrix_blocks(pos, ptr, end, idx, re, coef, rows, start, unknown, every, renorm,
                                     np.zeros(dim), col, val)
    G = BlockRows(col, val, start, stop, m)
    x = phi[~surface]
    gp = G @ x
    want = op.gradient_renormalised(pos, phi, *nl.full, re, coef, every, renorm, np.zeros(dim))
    want += op.gradient(pos, phi, *nl.full, re, coef, every, ~renorm, np.zeros(dim), False)
    # the entries are stored in float32 (rounding 6e-8 of each, summed over a row's ~20 entries);
    # a wrong entry or a missed neighbour is an O(1) error
    assert np.abs(gp - want).max() < 1e-6 * np.abs(want).max()
    # the transpose, the column norms and the CSR form are the same matrix
    A = G.tocsr()
    assert np.abs(A @ x - gp.ravel()).max() < 1e-12 * np.abs(gp).max()
    y = rng.standard_normal((n, dim))
    assert np.abs(G.rmatvec(y) - A.T @ y.ravel()).max() < 1e-12 * np.abs(A.T @ y.ravel()).max()
    assert np.abs(G.column_norms2() - np.asarray(A.multiply(A).sum(0)).ravel()).max() < 1e-12 * A.multiply(A).max()
    want = A.T @ (A @ x) + 0.3 * x
    assert np.abs(G.normal_apply(x, 0.3) - want).max() < 1e-12 * np.abs(want).max()


def test_damped_least_squares_matches_the_dense_solution():
    """solve_damped_least_squares: min |G x - b|^2 + d^2 |x - x_ref|^2 against numpy's dense solve."""
    from mpsflow.mps.ppe import BlockRows, solve_damped_least_squares

    pos, nl, re, coef = _disordered(4)
    n = len(pos)
    rng = np.random.default_rng(2)
    ptr, end, idx = nl.full
    start = np.concatenate([[0], np.cumsum(end - ptr[:n] + 1)]).astype(np.int64)
    every = np.ones(n, bool)
    col, val = op.gradient_block_storage(int(start[-1]), 2)
    stop = op.gradient_matrix_blocks(pos, ptr, end, idx, re, coef, np.arange(n, dtype=np.int64), start,
                                     np.arange(n, dtype=np.int64), every, every, np.zeros(2), col, val)
    G = BlockRows(col, val, start, stop, n)
    b, x_ref = rng.standard_normal((n, 2)), rng.standard_normal(n)
    A = G.tocsr().toarray()
    for d2 in (1e-6, 0.1):
        d2 = d2 * (A ** 2).sum() / n
        want = np.linalg.solve(A.T @ A + d2 * np.eye(n), A.T @ b.ravel() + d2 * x_ref)
        x, it, res = solve_damped_least_squares(G, b, x_ref, d2, 1e-12 * np.linalg.norm(A.T @ b.ravel()), 10 * n)
        assert 0 < it < 10 * n
        assert np.linalg.norm(x - want) < 1e-8 * np.linalg.norm(want)


@pytest.mark.parametrize("dim", [2, 3])
def test_block_products_and_damped_cg_match_the_dense_matrix(dim):
    """The block products (written out for 2D and 3D) and the compiled damped CG, from zero and
    from a start, on a random block matrix with rows of uneven length, against numpy's dense
    algebra: (G^T G + d^2 I) x, G^T y, the column norms, and the damped least-squares solution."""
    from mpsflow.mps.ppe import BlockRows, solve_damped_least_squares

    rng = np.random.default_rng(dim)
    nr, m = 60, 45
    lens = rng.integers(0, 9, nr)
    start = np.concatenate([[0], np.cumsum(lens + 2)]).astype(np.int64)  # rows with room to spare
    stop = start[:-1] + lens
    col, val = op.gradient_block_storage(int(start[-1]), dim)
    for r in range(nr):  # distinct columns within a row, as in the gradient's rows
        col[start[r]:start[r + 1]] = rng.choice(m, start[r + 1] - start[r], replace=False)
    val[:] = rng.standard_normal(val.shape)
    G = BlockRows(col, val, start, stop, m)
    A = G.tocsr().toarray()
    x, y = rng.standard_normal(m), rng.standard_normal((nr, dim))
    assert np.abs(G @ x - (A @ x).reshape(nr, dim)).max() < 1e-12 * np.abs(A @ x).max()
    assert np.abs(G.rmatvec(y) - A.T @ y.ravel()).max() < 1e-12 * np.abs(A.T @ y.ravel()).max()
    assert np.abs(G.column_norms2() - (A ** 2).sum(0)).max() < 1e-12 * (A ** 2).sum(0).max()
    want = A.T @ (A @ x) + 0.3 * x
    assert np.abs(G.normal_apply(x, 0.3) - want).max() < 1e-12 * np.abs(want).max()
    b, x_ref = rng.standard_normal((nr, dim)), rng.standard_normal(m)
    d2 = 0.05 * (A ** 2).sum() / m
    want = np.linalg.solve(A.T @ A + d2 * np.eye(m), A.T @ b.ravel() + d2 * x_ref)
    for y0 in (None, rng.standard_normal(m)):
        x, it, res = solve_damped_least_squares(G, b, x_ref, d2, 1e-12 * np.linalg.norm(A.T @ b.ravel()), 10 * m,
                                                y0)
        assert 0 < it < 10 * m
        assert np.linalg.norm(x - want) < 1e-9 * np.linalg.norm(want)
    # moved together (compacted_block_rows): the same matrix, its rows back to back
    before = G.normal_apply(x, 0.3)
    col, val, start, stop = op.compacted_block_rows(col, val, start, stop)
    assert start[0] == 0 and np.array_equal(start[1:], stop) and stop[-1] == lens.sum()
    assert len(col) == len(val) == lens.sum()
    assert np.array_equal(BlockRows(col, val, start, stop, m).normal_apply(x, 0.3), before)
    assert np.array_equal(BlockRows(col, val, start, stop, m).tocsr().toarray(), A)


def test_dynamic_stabilization_restores_a_close_pair_and_conserves_momentum():
    """DS (Tsuruta, Khayyer & Gotoh 2013): a pair at 0.6 l0 is put at d_DS = 0.9 l0 in one step
    with equal and opposite velocity changes; a particle beyond d_DS is untouched."""
    l0 = 0.01
    pos = np.array([[0.0, 0.0], [0.6 * l0, 0.0], [3 * l0, 0.0]])
    vel = np.zeros((3, 2))
    nl = NeighborList(pos.min(0) - 2.1 * l0, pos.max(0) + 2.1 * l0, 2.1 * l0, 0.0)
    nl.build(pos)
    moving = np.ones(3, bool)
    n = op.dynamic_stabilization(pos, vel, *nl.full, 0.9 * l0, moving, ~moving, 1e-3, np.zeros(2), 1.0)
    assert n == 2
    assert abs(np.linalg.norm(pos[1] - pos[0]) - 0.9 * l0) < 1e-15
    assert np.abs(vel.sum(0)).max() < 1e-12
    assert np.all(vel[2] == 0.0)


@pytest.mark.parametrize("mode", ["none", "taylor"])
def test_shifting_velocity_taylor_gives_the_field_at_the_shifted_position(mode):
    """solver.shifting_velocity = "taylor": a shifted particle takes u(r + dr) = u + (dr . grad) u,
    exact for a linear u with the renormalised gradient on any arrangement; "none" keeps u."""
    from mpsflow import CaseError, load_case
    from mpsflow.runner import make_simulation

    case = load_case("taylor_green_2d", ["particles.spacing=0.05", f'solver.shifting_velocity="{mode}"',
                                         "solver.shifting=0.3", "output.progress=false"])
    sim = make_simulation(case)
    rng = np.random.default_rng(3)
    pos = sim.pos + rng.uniform(-0.15, 0.15, sim.pos.shape) * sim.l0  # disordered: shifting has work
    H = np.array([[0.3, -1.2], [0.7, 0.4]])

    def field(p):  # linear in the box interior; the test looks only at particles away from the seam
        return p @ H.T + np.array([0.2, -0.1])

    vel = field(pos)
    before = pos.copy()
    sim.shift(pos, vel)
    dr = pos - before
    inner = sim.fluid & np.all((before > 0.2) & (before < 0.8), axis=1)
    assert np.abs(dr[inner]).max() > 1e-3 * sim.l0
    want = field(pos) if mode == "taylor" else field(before)
    assert np.abs(vel[inner] - want[inner]).max() < 1e-12
    with pytest.raises(CaseError):
        load_case("taylor_green_2d", ['solver.shifting_velocity="second_order"'])


def test_corrected_laplacian_is_exact_for_linear_fields_and_is_eq18_on_the_lattice():
    """solver.viscous_laplacian = "corrected": zero for a linear field on disordered particles
    (where eq 18 answers with a particle-scale term of order disorder |grad| / l0), and eq 18
    itself on the regular lattice (exact there for a quadratic field)."""
    l0 = 0.01
    re = 3.1 * l0
    rng = np.random.default_rng(5)
    lat = lattice(2, 17, l0)
    n0, lam = op.lattice_constants(2, re, l0)
    every = np.ones(len(lat), bool)
    inner = np.all((lat > 4 * l0) & (lat < 13 * l0), axis=1)
    for pos, quad in [(lat, True), (lat + 0.15 * l0 * rng.standard_normal(lat.shape), False)]:
        nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, re, 0.0)
        nl.build(pos)
        phi = np.c_[pos @ np.array([3.0, -2.0]) + 1.0, pos @ np.array([-1.0, 0.5])]
        if quad:
            phi[:, 0] += 40.0 * (pos ** 2).sum(1)  # lap = 160
        grad = np.stack([op.gradient_renormalised(pos, np.ascontiguousarray(phi[:, m]), *nl.full, re,
                                                  2 / n0, every, every, np.zeros(2)) for m in range(2)], 1)
        lc = op.laplacian_corrected(pos, phi, grad, *nl.full, re, every, every, np.zeros(2))
        l18 = op.laplacian(pos, phi, *nl.full, re, 4 / (lam * n0), every, every, np.zeros(2))
        if quad:
            assert np.abs(lc[inner] - l18[inner]).max() < 1e-6 * 160
            assert np.abs(lc[inner, 0] - 160.0).max() < 1e-6 * 160
        else:
            assert np.abs(lc).max() < 1e-8  # everywhere: the renormalised gradient is exact for linear fields
            assert np.abs(l18[inner]).max() > 10.0  # eq 18 is not
    from mpsflow import CaseError, load_case

    with pytest.raises(CaseError):
        load_case("taylor_green_2d", ['solver.viscous_laplacian="renormalised"'])
    assert load_case("taylor_green_2d", ['solver.viscous_laplacian="corrected"']).solver.viscous_laplacian == "corrected"
