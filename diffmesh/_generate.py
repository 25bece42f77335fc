"""Coarse-to-fine mesh generation: optimise a coarse mesh, split every triangle into four
(a few times), optimise again, until the requested vertex count.

Why it works: the 1:4 split of a near-equilateral triangulation is near-equilateral at
half the spacing, so each level starts close to its optimum and needs few iterations,
while the coarse level, where random starts need hundreds of iterations, is cheap. This
is the two-grid / multilevel idea of Hateley, Wei & Chen (J Sci Comput 63, 2015) and Du &
Emelianenko's multilevel Lloyd, with nested uniform refinement as the prolongation.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from ._density import Uniform, as_density, check_density
from ._domain import Polygon
from ._flip import flip_to_delaunay
from ._initial import initial_mesh
from ._mesh import Mesh, VertexKind
from ._metrics import mesh_quality
from ._solution import Solution
from ._solve import default_method, optimize


__all__ = ["coarse_start", "generate_mesh", "split_uniform"]


def split_uniform(mesh: Mesh, domain: Polygon | None = None) -> Mesh:
    """Split every triangle into four at its edge midpoints (red refinement).

    Vertices: the old ones, then one per edge (in the order of the sorted unique edges).
    Children of $(a, b, c)$: $(a, m_{ab}, m_{ca})$, $(b, m_{bc}, m_{ab})$,
    $(c, m_{ca}, m_{bc})$ and $(m_{bc}, m_{ca}, m_{ab})$, all counter-clockwise. A boundary
    edge's midpoint lies on its domain segment, so the boundary stays on $\\partial\\Omega$.

    **Arguments:** `mesh`; `domain`: tag the new mesh against it (default: infer).

    **Returns:** the refined `Mesh` ($N + E$ vertices, $4T$ triangles); not flipped.
    """
    p = np.asarray(mesh.points, dtype=np.float64)
    tri = np.asarray(mesh.triangles, dtype=np.int64)
    # edge opposite corner k: (k+1, k+2)
    edges = np.stack([tri[:, [1, 2]], tri[:, [2, 0]], tri[:, [0, 1]]], axis=1)
    key = np.sort(edges, axis=-1).reshape(-1, 2)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mid = p.shape[0] + inv.reshape(-1, 3)
    points = np.concatenate([p, 0.5 * (p[uniq[:, 0]] + p[uniq[:, 1]])])
    a, b, c = tri.T
    ma, mb, mc = mid.T  # midpoints of bc, ca, ab
    children = np.concatenate(
        [
            np.stack([a, mc, mb], axis=1),
            np.stack([b, ma, mc], axis=1),
            np.stack([c, mb, ma], axis=1),
            np.stack([ma, mb, mc], axis=1),
        ]
    )
    fixed = None
    if domain is None:
        fixed = np.flatnonzero(np.asarray(mesh.vertex_kind) == VertexKind.FIXED)
    return Mesh.from_arrays(
        points.astype(np.asarray(mesh.points).dtype), children, domain=domain, fixed=fixed
    )


_SPLIT_FLIP_CAPACITY = 1024
"""Flip buffer after a split (`flip_to_delaunay(capacity=...)`)."""


def _counts_after(n: int, t: int, b: int, levels: int) -> int:
    """Vertex count after `levels` uniform splits of a mesh with `n` vertices, `t`
    triangles and `b` boundary edges: each split adds one vertex per edge,
    $E = (3T + B)/2$, and gives $4T$ triangles and $2B$ boundary edges."""
    for _ in range(levels):
        e = (3 * t + b) // 2
        n, t, b = n + e, 4 * t, 2 * b
    return n


def _levels(n: int, coarse: int) -> int:
    """Number of 1:4 splits from a start of at least `coarse` vertices to about `n`."""
    levels = 0
    while n / 4 ** (levels + 1) >= coarse:
        levels += 1
    return levels


def _split_groups(splits: int, max_splits: int) -> list[int]:
    """The 1:4 splits between consecutive optimised levels: as few levels as
    `max_splits` allows, the larger groups first (on the cheaper, coarser levels)."""
    if splits == 0:
        return []
    n_groups = -(-splits // max_splits)
    base, extra = divmod(splits, n_groups)
    return [base + 1] * extra + [base] * (n_groups - extra)


def coarse_start(domain, n: int, *, seed: int = 0, coarse: int = 1500, rho=None) -> Mesh:
    """The random level-0 start `generate_mesh(domain, n, seed=seed, coarse=coarse,
    rho=rho)` optimises first (what `diffmesh run` writes as `initial.vtu` for
    `mesh.kind=multilevel`)."""
    return _coarse_start(domain, int(n), _levels(int(n), coarse), seed, rho)[0]


def _cvt_weight(rho):
    """$\\rho^{1/2}$ on the host: the vertex density of a CVT for $\\rho$ in 2-D
    (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi tessellation"; Gersho's
    conjecture, $\\rho^{d/(d+2)}$), the coarse start's interior distribution. Lloyd
    moves vertices locally, so a uniform start reaches the graded optimum slowly:
    measured at n = 1e4 with $\\rho = 1 + 15x$ (seed 1), the vertices left of x = 0.5
    over those right of it came out 0.928 from a uniform start, 0.622 from this one,
    against 0.606 for $\\rho^{1/2}$. The start's boundary points are graded too
    (`initial_mesh(weight=...)`): with the interior alone graded, the sides kept the
    mean spacing and the sparse side's boundary triangles ended at 27.5 degrees (37.8
    with both)."""
    density = as_density(rho)
    return lambda x: np.sqrt(np.maximum(np.asarray(density(jnp.asarray(x))), 0.0))


def _coarse_start(domain, n, levels, seed, rho=None):
    """The level-0 start whose `levels` splits give about `n` vertices (a few secant
    steps on its size; the count after splitting is exact, so only the start's boundary
    spacing makes it inexact); interior points distributed as $\\rho^{1/2}$ when a
    density is given (`_cvt_weight`)."""
    uniform = rho is None or isinstance(as_density(rho), Uniform)
    weight = None if uniform else _cvt_weight(rho)
    n0 = max(8, round(n / 4**levels))
    best = None
    for _ in range(4):
        m0 = initial_mesh(domain, n0, seed=seed, weight=weight)
        b0 = len(m0.boundary_edges())
        final = _counts_after(m0.n_points, m0.n_triangles, b0, levels)
        if best is None or abs(final - n) < abs(best[1] - n):
            best = (m0, final)
        if abs(final - n) <= 0.002 * n:
            break
        n0 = max(8, round(n0 * n / final))
    return best


def generate_mesh(
    domain,
    n,
    energy="cvt",
    *,
    rho=None,
    u=None,
    seed: int = 0,
    coarse: int = 1500,
    method: str | None = None,
    coarse_steps: int = 300,
    level_steps: int = 60,
    max_splits: int = 3,
    stop=None,
    **options,
) -> Solution:
    """A near-optimal mesh of `domain` with about `n` vertices, coarse to fine.

    Optimise a random start of about $n / 4^S$ vertices (at least `coarse`), then split
    every triangle into four (`split_uniform`) $S$ times in all, optimising after every
    `max_splits` splits at most (each optimised level is one more compilation: at
    n = 1e5 the compile time, about 9 s per level, was most of the run) and at the end,
    each time after flipping to Delaunay. The final count is within 1% of `n` (exactly
    predictable from the start, whose size is chosen for it). ``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi
    tessellation" (Lloyd) and "Optimal Delaunay triangulation" for the energies.

    **Arguments:**

    - `domain`: a `Polygon`; `n`: target vertex count (integer >= 3).
    - `energy`: `"cvt"` or `"odt"`; `rho`, `u`: as `optimize`.
    - `seed`: of the random coarse start.
    - `coarse`: smallest size of the coarse level (fewer splits below it). Measured at
      n = 1e4 (seeds 0-3, 60 steps on the fine level): 150 (a start of 178 vertices,
      three splits) gives N E 0.16474-0.16543, mean 0.16508; 1500 (2,549 vertices, one
      split) 0.16493-0.16522, mean 0.16508.
    - `method`: as `optimize`. Default: `"lbfgs"` (the safeguarded one) for CVT, the
      fixed point for ODT. Measured for CVT on the unit square (seeds 4-8, none used
      before for tuning; cold, one core, the other busy): at n = 1e4, N E
      0.16429-0.16452 and min angle 36.2-38.9 degrees, against Lloyd's 0.16497-0.16512
      and 34.6-39.3; at n = 1e5 (seed 4) 0.16210 / 37.4 degrees in 71.9 s against
      Lloyd's 0.16272 / 31.2 in 77.1 s. It costs time: at n = 1e5, seed 0, both cores,
      one after the other: 46.6 s cold and 9.8 s warm (0.16223 / 37.8 degrees) against
      Lloyd's 38.9 and 6.7 s (0.16290 / 36.1 degrees).
    - `coarse_steps`, `level_steps`: most iterations on the coarse level and on each
      finer level.
    - `max_splits`: most 1:4 splits between two optimised levels (1 optimises after
      every split). Measured at n = 1e5 (seed 0, 60 steps per level): 3 splits from
      1,631 vertices give N E 0.16290 / 36.1 degrees in 28.5 s, 2 from 6,364 give
      0.16280 / 36.9 degrees in 31.8 s, against 0.16284 / 38.4 degrees in 58 s with a
      level after every split (30 steps each).
    - `stop`: optional callable asked before each level after the first; when it returns
      true the run ends with the last optimised level (fewer vertices than `n`; its
      `levels` records say how many levels ran).
    - `options`: `SolverOptions` fields passed to every level's `optimize`. Unless
      `fix_boundary` is given, boundary vertices stay where the start put them (evenly
      spaced at the hexagonal spacing, the 1-D CVT of the boundary trace for uniform
      $\\rho$) and where the splits put them (midpoints: half the spacing). With a
      density the coarse level lets them slide (the energy's default), so that the
      boundary spacing follows $\\rho$, and the finer levels keep them. Measured at
      N = 1e4 with uniform $\\rho$: a sliding coarse level leaves triangles of 23 degrees
      between two boundary vertices, which the splits copy (min angle 25.8 degrees);
      fixed, 37.5 degrees.

    **Returns:** the finest level's `Solution` (its `history` is that level's; its
    `wall_time_s` and `compile_time_s` cover all levels; `levels` lists each level's
    `n_points`, `n_steps`, `result` and `wall_time_s`; `quality` says whether every
    angle is within [`MIN_ANGLE`, `MAX_ANGLE`] degrees: `min_angle_deg`,
    `max_angle_deg`, `met`, and `reason` when not met: a domain corner sharper than
    `MIN_ANGLE` (no mesh can meet it), or the iterations given did not reach it).
    """
    if not isinstance(domain, Polygon):
        raise ValueError(f"`domain` must be a diffmesh.Polygon, got {type(domain).__name__}.")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 3:
        raise ValueError(f"`n` must be an integer >= 3, got {n!r}.")
    if energy not in ("cvt", "odt"):
        raise ValueError(f"`energy` must be 'cvt' or 'odt', got {energy!r}.")
    for name, value in (
        ("coarse", coarse),
        ("coarse_steps", coarse_steps),
        ("max_splits", max_splits),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
    if isinstance(level_steps, bool) or not isinstance(level_steps, int) or level_steps < 0:
        raise ValueError(f"`level_steps` must be a non-negative integer, got {level_steps!r}.")
    if rho is not None:
        # on the domain itself, before any work (the energies check it again per mesh)
        probe = initial_mesh(domain, min(int(n), 2000), seed=seed)
        check_density(as_density(rho), np.asarray(probe.points), "rho")
    splits = _levels(int(n), coarse)
    groups = _split_groups(splits, max_splits)
    mesh, _ = _coarse_start(domain, int(n), splits, seed, rho)
    if method is None:
        # for CVT the L-BFGS: Lloyd stops short of its energy and angles on the fine
        # levels (measured: see `method` above)
        method = default_method(energy)
    kw = dict(rho=rho, domain=domain, **options)
    if energy == "odt":
        kw["u"] = u
    elif u is not None:
        raise ValueError("`u` is an ODT parameter; the CVT energy takes no `u`.")
    t0 = time.perf_counter()
    compile_s = 0.0
    records = []
    sol = None
    for level in range(len(groups) + 1):
        if level > 0 and sol is not None and stop is not None and stop():
            break
        if level > 0:
            # from the last optimised mesh, or the last split one if that level ran no
            # steps (level_steps=0)
            if sol is not None and sol.mesh.n_points == mesh.n_points:
                mesh = sol.mesh
            for _ in range(groups[level - 1]):
                mesh = split_uniform(mesh, domain)
            # only the children of obtuse triangles can be illegal: the small buffer
            # alone (one compiled pass, not two; measured at 1e5 on 60,253 illegal
            # edges it also ran faster, 197 vs 262 ms)
            mesh, _ = flip_to_delaunay(mesh, capacity=_SPLIT_FLIP_CAPACITY)
        steps = coarse_steps if level == 0 else level_steps
        if steps == 0:
            continue
        t = time.perf_counter()
        fix = options.get("fix_boundary", None if (level == 0 and rho is not None) else True)
        extra = {"fix_boundary": fix}
        if energy == "odt" and level == 0 and "warm_start" not in options:
            # from a random start the ODT fixed point stalls in poor minima; Lloyd first
            # (SolverOptions.warm_start), the ODT method for the last fifth
            extra["warm_start"] = steps - max(1, steps // 5)
            steps = max(1, steps // 5)
        if level > 0 and "warm_start" not in options:
            extra["warm_start"] = 0  # a refined optimised mesh needs no CVT warm start
        sol = optimize(mesh, energy, method, max_steps=steps, **{**kw, **extra})
        compile_s += sol.compile_time_s or 0.0
        records.append(
            dict(
                n_points=sol.mesh.n_points,
                n_steps=sol.n_steps,
                result=sol.result_name,
                wall_time_s=time.perf_counter() - t,
            )
        )
    if sol is None or sol.mesh.n_points != mesh.n_points:
        # level_steps=0: return the refined, unoptimised mesh
        sol = Solution(mesh=mesh, result=0, n_steps=0, history={})
    return Solution(
        mesh=sol.mesh,
        result=sol.result,
        n_steps=sol.n_steps,
        history=sol.history,
        wall_time_s=time.perf_counter() - t0,
        compile_time_s=compile_s,
        levels=tuple(records),
        quality=angle_report(sol.mesh, domain),
    )


MIN_ANGLE, MAX_ANGLE = 30.0, 120.0
"""The angle target `generate_mesh` reports on (degrees; issue 12's)."""


def angle_report(mesh: Mesh, domain: Polygon) -> dict:
    """`{min_angle_deg, max_angle_deg, met, reason}` of `mesh` against the target
    [`MIN_ANGLE`, `MAX_ANGLE`]; `reason` (None when met) names a domain corner sharper
    than `MIN_ANGLE`, which no mesh can meet, before anything else."""
    quality = mesh_quality(mesh)
    lo, hi = quality["min_angle_deg"], quality["max_angle_deg"]
    met = lo >= MIN_ANGLE and hi <= MAX_ANGLE
    reason = None
    corners = domain.corner_angles()
    k = int(np.argmin(corners))
    if corners[k] < MIN_ANGLE:
        at = np.concatenate(domain.loops)[k].tolist()
        reason = (
            f"the domain's corner at {at} measures {corners[k]:.1f} degrees: a triangle "
            f"there has an angle of at most that, so a min angle >= {MIN_ANGLE:.0f} "
            "cannot be met"
        )
    elif not met:
        reason = (
            f"not reached with the iterations given (min {lo:.1f}, max {hi:.1f} degrees): "
            "raise coarse_steps / level_steps"
        )
    return dict(min_angle_deg=lo, max_angle_deg=hi, met=met, reason=reason)
