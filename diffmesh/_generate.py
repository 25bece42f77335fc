"""Coarse-to-fine mesh generation: optimise a coarse mesh, split every triangle into four
(a few times), optimise again, until the requested vertex count.

Why it works: the 1:4 split of a near-equilateral triangulation is near-equilateral at
half the spacing, so each level starts close to its optimum and needs few iterations,
while the coarse level, where random starts need hundreds of iterations, is cheap. This
is the two-grid / multilevel idea of Hateley, Wei & Chen (J Sci Comput 63, 2015) and Du &
Emelianenko's multilevel Lloyd, with nested uniform refinement as the prolongation.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ._angles import improve_angles
from ._density import Uniform, as_density, check_density
from ._domain import Polygon
from ._functions import SquaredNorm
from ._geometry import is_padding
from ._host_lloyd import host_delaunay, host_lloyd, retriangulated
from ._initial import initial_mesh
from ._mesh import Mesh, VertexKind
from ._metrics import host_angles
from ._options import SolverOptions
from ._rebalance import vertex_weight
from ._solution import Result, Solution
from ._solve import IMPROVE_ANGLES_SWEEPS, default_method, optimize


__all__ = ["coarse_start", "generate_mesh", "split_uniform"]


def _split_arrays(points: np.ndarray, tri: np.ndarray, boundary: np.ndarray | None = None):
    """`split_uniform` on host arrays: `(points, triangles, boundary edges)` after one
    1:4 split, the `boundary` edges (directed, interior on the left) halved in place
    (`None` when not given)."""
    n = points.shape[0]
    # edge opposite corner k: (k+1, k+2), as one int64 key
    e = np.stack([tri[:, [1, 2]], tri[:, [2, 0]], tri[:, [0, 1]]], axis=1).reshape(-1, 2)
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    uniq, inv = np.unique(key, return_inverse=True)
    mid = n + inv.reshape(-1, 3)
    new = np.concatenate([points, 0.5 * (points[uniq // n] + points[uniq % n])])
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
    if boundary is None:
        return new, children, None
    bk = np.minimum(boundary[:, 0], boundary[:, 1]) * n + np.maximum(boundary[:, 0], boundary[:, 1])
    bm = n + np.searchsorted(uniq, bk)
    halves = np.stack([np.stack([boundary[:, 0], bm], 1), np.stack([bm, boundary[:, 1]], 1)], 1)
    return new, children, halves.reshape(-1, 2)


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
    points, children, _ = _split_arrays(p, tri)
    fixed = None
    if domain is None:
        fixed = np.flatnonzero(np.asarray(mesh.vertex_kind) == VertexKind.FIXED)
    return Mesh.from_arrays(
        points.astype(np.asarray(mesh.points).dtype), children, domain=domain, fixed=fixed
    )


def refine(mesh: Mesh, domain: Polygon, splits: int) -> Mesh:
    """`splits` 1:4 splits of `mesh`, then its constrained Delaunay triangulation
    (`host_delaunay`), all on the host: after a split only the children of obtuse
    triangles can be illegal, and Triangle fixes them in about 0.1 s at 1e5 vertices
    where `flip_to_delaunay` compiled for about 2 s. Tagged once, at the end."""
    p = np.asarray(mesh.points, dtype=np.float64)
    tri = np.asarray(mesh.triangles, dtype=np.int64)
    bnd = mesh.boundary_edges()
    for _ in range(splits):
        p, tri, bnd = _split_arrays(p, tri, bnd)
    tri, _ = host_delaunay(domain, p, bnd)
    return Mesh.from_arrays(p.astype(np.asarray(mesh.points).dtype), tri, domain=domain)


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


def _coarse_start(domain, n, levels, seed, rho=None):
    """The level-0 start whose `levels` splits give about `n` vertices (a few secant
    steps on its size; the count after splitting is exact, so only the start's boundary
    spacing makes it inexact); interior points distributed as $\\rho^{1/2}$ when a
    density is given (`vertex_weight`)."""
    weight = vertex_weight(rho)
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
    level_steps: int = 50,
    max_splits: int = 3,
    coarse_solver: str | None = None,
    polish_steps: int | None = None,
    stop=None,
    **options,
) -> Solution:
    """A near-optimal mesh of `domain` with about `n` vertices, coarse to fine.

    Optimise a random start of about $n / 4^S$ vertices (at least `coarse`), then split
    every triangle into four (`split_uniform`) $S$ times in all, optimising after every
    `max_splits` splits at most (each compiled level costs about 9 s of XLA compilation
    on the 2-core machine, most of the run at n = 1e5; hence the host coarse level,
    `coarse_solver`) and at the end, each time after re-triangulating to Delaunay on
    the host (`refine`). The final count is within 1% of `n` (exactly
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
      finer level. `level_steps` was 60 before the host coarse level; with it and the
      polish, 50 measured at n = 1e5, seeds 0-3: N E 0.16241-0.16264, min angle
      35.8-37.5 degrees (60: 0.16237-0.16260, 36.1-38.5), 0.6 s less; on seeds 4-7, 60
      steps and 3 polish steps ended seed 5 at 34.1 degrees (the L-BFGS's min angle went
      36.0 at step 50 to 33.8 at 60), 50 and 4 at 35.8-36.9.
    - `max_splits`: most 1:4 splits between two optimised levels (1 optimises after
      every split). Measured at n = 1e5 (seed 0, 60 steps per level): 3 splits from
      1,631 vertices give N E 0.16290 / 36.1 degrees in 28.5 s, 2 from 6,364 give
      0.16280 / 36.9 degrees in 31.8 s, against 0.16284 / 38.4 degrees in 58 s with a
      level after every split (30 steps each).
    - `coarse_solver`: how the coarse level is optimised. `"host"`: Lloyd's iteration in
      NumPy with Triangle's re-triangulation (`host_lloyd`, boundary held), which
      compiles nothing, so only the finest level is compiled (measured at n = 1e5 on
      the 2-core machine: the compiled coarse level took 11.8 s cold, 9 s of it XLA
      compilation, where 300 host iterations take about 1.2 s). `"loop"`: `optimize`
      with `method`, as the finer levels (a density's sliding boundary, `SolverOptions`
      on the coarse level). Default: `"host"` for a uniform density with the boundary
      held (`fix_boundary` not given or true) when finer levels follow (`n` at least
      4 `coarse`), else `"loop"` (a single level is the result, and gets `method`).
    - `polish_steps`: host Lloyd iterations (`host_lloyd`) after the finest level, for
      CVT with the host coarse level (default 3; 0 for ODT, where a Lloyd step is not a
      descent step). The L-BFGS's min angle wanders from step to step (at n = 1e5,
      seed 0: 36.5, 34.7, 29.8, 37.0, 37.5, 37.3, 34.8 degrees every 10 steps) while its
      N E settles; a Lloyd step is a smoothing descent step of the same energy. Measured
      at 1e5 after 60 L-BFGS steps, seed 0: min angle 34.8 -> 35.7 (2 steps), 36.5
      (5); seed 2: 36.0 -> 36.3, 36.6; N E unchanged to 1e-5; about 0.4 s a step. It is
      slow where one defect holds the minimum (seed 5: 33.8 -> 34.1 in 3 steps, 35.0 in
      10), so it does not guarantee an angle.
    - `stop`: optional callable asked before each level after the first; when it returns
      true the run ends with the last optimised level (fewer vertices than `n`; its
      `levels` records say how many levels ran).
    - `options`: `SolverOptions` fields passed to every level's `optimize`, but for
      `improve_angles`, which runs once on the final mesh, after the polish (its
      record goes into the last `levels` entry). Unless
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
    `n_points`, `n_steps`, `result` and `wall_time_s` (`solver` "host-lloyd" for a host
    coarse level; the finest level's `polish`: its host Lloyd `n_steps` and
    `wall_time_s`); `quality` says whether every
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
    uniform = rho is None or isinstance(as_density(rho), Uniform)
    held = options.get("fix_boundary", True) is not False
    splits = _levels(int(n), coarse)
    if coarse_solver is None:
        coarse_solver = "host" if uniform and held and splits > 0 else "loop"
    if coarse_solver not in ("host", "loop"):
        raise ValueError(f"`coarse_solver` must be 'host' or 'loop', got {coarse_solver!r}.")
    if coarse_solver == "host" and not (uniform and held):
        raise ValueError(
            "`coarse_solver`='host' holds the boundary and has no density: it needs a "
            "uniform `rho` and `fix_boundary` not false; use 'loop'."
        )
    if polish_steps is not None and (
        isinstance(polish_steps, bool) or not isinstance(polish_steps, int) or polish_steps < 0
    ):
        raise ValueError(f"`polish_steps` must be a non-negative integer, got {polish_steps!r}.")
    if polish_steps and coarse_solver != "host":
        raise ValueError("`polish_steps` needs the host solver's case (`coarse_solver`='host').")
    if isinstance(level_steps, bool) or not isinstance(level_steps, int) or level_steps < 0:
        raise ValueError(f"`level_steps` must be a non-negative integer, got {level_steps!r}.")
    if rho is not None:
        # on the domain itself, before any work (the energies check it again per mesh)
        probe = initial_mesh(domain, min(int(n), 2000), seed=seed)
        check_density(as_density(rho), np.asarray(probe.points), "rho")
    groups = _split_groups(splits, max_splits)
    mesh, _ = _coarse_start(domain, int(n), splits, seed, rho)
    if method is None:
        # for CVT the L-BFGS: Lloyd stops short of its energy and angles on the fine
        # levels (measured: see `method` above)
        method = default_method(energy)
    # the angle step runs once, on the final mesh (after the polish), not per level
    improve = options.pop("improve_angles", None)
    if improve is not None:
        SolverOptions(improve_angles=improve)  # the option's own check and message
    kw = dict(rho=rho, domain=domain, improve_angles=0, **options)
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
            mesh = refine(mesh, domain, groups[level - 1])
        steps = coarse_steps if level == 0 else level_steps
        if steps == 0:
            continue
        t = time.perf_counter()
        if level == 0 and coarse_solver == "host":
            sol = _host_level(mesh, domain, steps)
            records.append(dict(sol.levels[0], wall_time_s=time.perf_counter() - t))
            continue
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
    if polish_steps is None:
        polish_steps = 3 if energy == "cvt" and coarse_solver == "host" else 0
    if polish_steps and sol is not None and sol.mesh.n_points == mesh.n_points:
        t = time.perf_counter()
        polished = _host_level(sol.mesh, domain, polish_steps, delaunay=True)
        sol = Solution(
            mesh=polished.mesh,
            result=sol.result,
            n_steps=sol.n_steps,
            history=sol.history,
            levels=sol.levels,
        )
        # a stage of the finest level, not a level of its own
        polish = dict(n_steps=polished.n_steps, wall_time_s=time.perf_counter() - t)
        records[-1] = dict(records[-1], polish=polish)
    isotropic = energy == "cvt" or u is None or isinstance(u, SquaredNorm)
    final = sol is not None and sol.mesh.n_points == mesh.n_points
    final = final and not is_padding(np.asarray(sol.mesh.triangles)).any()
    if improve != 0 and isotropic and final:
        t = time.perf_counter()
        slide = options.get("boundary") == "slide" or options.get("fix_boundary") is False
        better, record = improve_angles(
            sol.mesh,
            domain,
            target=options.get("angle_target", 35.0),
            sweeps=IMPROVE_ANGLES_SWEEPS if improve is None else improve,
            hold_sliding=not slide,
        )
        if record["sweeps"]:  # some triangle was below the target (as `optimize` records)
            sol = dataclasses.replace(sol, mesh=better)
            records[-1] = dict(
                records[-1], improve_angles=dict(record, wall_time_s=time.perf_counter() - t)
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


def _host_level(mesh: Mesh, domain: Polygon, steps: int, delaunay: bool = False) -> Solution:
    """`host_lloyd` on `mesh` (boundary held; `delaunay`: `mesh` is Delaunay already), as
    a `Solution` whose `levels` holds its record."""
    held = np.asarray(mesh.vertex_kind) != VertexKind.INTERIOR
    given = (np.asarray(mesh.triangles), np.asarray(mesh.neighbors)) if delaunay else None
    p, tri, nbr, converged, history = host_lloyd(
        domain,
        np.asarray(mesh.points),
        held,
        mesh.boundary_edges(),
        steps=steps,
        triangulation=given,
    )
    if delaunay:
        # the same vertices, the boundary held: only the connectivity is new, and
        # re-tagging it (`Mesh.from_arrays`, 0.5 s at 1e5) would find the same tags
        out = retriangulated(mesh, p, tri, nbr)
    else:
        out = Mesh.from_arrays(p.astype(np.asarray(mesh.points).dtype), tri, domain=domain)
    k = len(history["energy"]) - 1
    result = Result.SUCCESSFUL if converged else Result.MAX_STEPS_REACHED
    record = dict(n_points=out.n_points, n_steps=k, result=result.name.lower(), solver="host-lloyd")
    return Solution(mesh=out, result=int(result), n_steps=k, history=history, levels=(record,))


MIN_ANGLE, MAX_ANGLE = 30.0, 120.0
"""The angle target `generate_mesh` reports on (degrees; issue 12's)."""


def angle_report(mesh: Mesh, domain: Polygon) -> dict:
    """`{min_angle_deg, max_angle_deg, met, reason}` of `mesh` against the target
    [`MIN_ANGLE`, `MAX_ANGLE`]; `reason` (None when met) names a domain corner sharper
    than `MIN_ANGLE`, which no mesh can meet, before anything else."""
    tri = np.asarray(mesh.triangles)
    ang = host_angles(np.asarray(mesh.points), tri[~is_padding(tri)])  # nothing compiled
    lo, hi = float(ang.min()), float(ang.max())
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
