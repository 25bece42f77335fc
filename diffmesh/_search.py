"""The line search of the fixed-point methods: cut to validity, flip, backtrack.

A step never leaves an inverted triangle, nor one on the boundary thinner than
`collapse_floor` allows: it is limited by `max_feasible_step` (times a safety factor),
and vertices whose triangles would block half a step are slowed, or wait
(`hold_blocking`); then it is halved until the energy of the flipped mesh does not
increase.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._boundary import collapse_floor, feasible_steps
from ._dtype import like, rounding_floor, traced_float


PLACE_SAFETY = 0.9
"""The fraction of the largest non-inverting move a boundary placement takes."""
PLACE_REACH = 1.0 / 3.0
"""The longest boundary placement move per iteration, over the longest incident edge."""


def hold_blocking(
    p, tri, d, safety, fraction, max_rounds: int = 16, scale_rounds: int = 8, floor=None
):
    """`(d with the blocking vertices slowed or held, largest feasible step of it)`.

    A triangle blocks when it would invert (or, with `floor`, become thinner than it
    allows: `collapse_floor`) before `fraction` of the step (times `safety`). For
    `scale_rounds` rounds the vertices of every blocking triangle are slowed, each by the
    smallest factor among its blocking triangles, so that the triangle alone would block
    only at twice `fraction`; after that, the vertices of triangles still blocking are
    held (zero step). Repeated, because changing a vertex's
    step changes the relative motion of its neighbours' triangles (measured: a graded
    start with a vertex 1e-8 from the boundary stalled the ODT fixed point after one
    round); the factors only shrink, and a triangle with all its vertices held cannot
    block.

    Why slow before holding: held vertices can stay held. Measured at N = 1e6 from a
    uniform random start (CVT Lloyd and L-BFGS, 300 iterations): two interior vertices
    1e-5 and 1e-4 below a side, whose steps into the mesh cross each other, were held
    at every iteration and left a triangle of 0.64 degrees; slowed, they approach the
    crossing and the flips after the step resolve it.
    """
    n = p.shape[0]

    # Each round tests the current step first, so `feasible_steps` appears once in the
    # compiled program (it was three times: before the loop, in it, and for the returned
    # limit, the minimum of the last round's test); the rounds and their arithmetic are
    # unchanged, and so are the results, bit for bit.
    def cond(c):
        return c[-1]

    def body(c):
        it, scale, dw, _, _ = c
        steps = feasible_steps(p, tri, dw, floor)
        a = safety * steps
        blocks = a < fraction
        go = (it < max_rounds) & jnp.any(blocks)
        # a triangle slowed by c alone blocks at a / c: c = a / (2 fraction); zero
        # (held) once the rounds of slowing are spent. Rows of triangles that do not
        # block point at index n and are dropped.
        factor = jnp.where(it < scale_rounds, jnp.clip(a / (2.0 * fraction), 0.0, 1.0), 0.0)
        hit = jnp.where(blocks[:, None], tri, n)
        per_vertex = (
            jnp.ones(n, dtype=p.dtype).at[hit.reshape(-1)].min(jnp.repeat(factor, 3), mode="drop")
        )
        slowed = scale * per_vertex
        scale = jnp.where(go, slowed, scale)
        dw = jnp.where(go, slowed[:, None] * d, dw)
        return it + go.astype(jnp.int32), scale, dw, steps, go

    init = (
        jnp.int32(0),
        jnp.ones(n, dtype=p.dtype),
        d,
        jnp.zeros(tri.shape[0], dtype=p.dtype),
        jnp.asarray(True),
    )
    _, _, d, steps, _ = jax.lax.while_loop(cond, body, init)
    return d, jnp.min(steps)  # `max_feasible_step` of the returned step


class Placement(eqx.Module):
    """An iteration's boundary placement (`Problem.trace`): the sliding vertices' moves
    towards their trace targets (`trace_targets`), each at most `PLACE_REACH` of its
    longest incident edge, zero for every other vertex.

    `FeasibleBacktracking.search` takes it in its placing mode: the move is cut to
    validity like any step (`PLACE_SAFETY`, a block at the full move), flipped and
    evaluated, and kept without an energy test (the placement changes the boundary's
    discretisation, so the energies before and after do not compare). A full move
    lands exactly on the target (on the segment's line), when the target was within
    reach and no triangle slowed the vertex.
    """

    move: jax.Array
    targets: jax.Array
    reach: jax.Array
    tol: jax.Array


class StepResult(eqx.Module):
    """One accepted (or rejected) step: the new mesh and what the loop records."""

    mesh: object
    n_flips: jax.Array
    energy: jax.Array
    gradient: jax.Array
    direction: jax.Array
    alpha: jax.Array
    accepted: jax.Array

    def as_start(self, where) -> StepResult:
        """Where `where`: this result as the start of a method's tries (the placement's,
        `Placement`): the same mesh, energy and vectors, no step taken (what
        `FeasibleBacktracking.rejected` gives for them)."""
        return eqx.tree_at(
            lambda r: (r.n_flips, r.alpha, r.accepted),
            self,
            (
                jnp.where(where, 0, self.n_flips).astype(self.n_flips.dtype),
                jnp.where(where, 0.0, self.alpha).astype(self.alpha.dtype),
                self.accepted & ~where,
            ),
        )


class FeasibleBacktracking(eqx.Module):
    """Step along a direction, cut to keep every triangle valid, flipped to $DT_u$, and
    backtracked (halving, at most 40 times) until the energy of the flipped mesh does not
    increase.

    `relaxation` $\\omega \\ge 1$ is the first trial's length (over-relaxation of a
    fixed-point map, $p \\leftarrow p + \\omega (T(p) - p)$); when that raises the
    energy the next trial is the plain step, 1, and the halvings follow, so a rejected
    over-relaxed step costs one evaluation and falls back to the unrelaxed method.

    The acceptance test is on the energy after the flips, the same function of the
    points (the energy at the $DT_u$ connectivity) that the solver methods minimise;
    flipping to $DT_u$ only lowers it (``002_37b963742fc69a97.txt`` §2), so a step that
    lowers the energy at the old connectivity is accepted too.
    """

    # traced, not static (`traced_float`): a new value reuses the compiled loop
    safety: float = eqx.field(converter=traced_float)
    min_alpha: float = eqx.field(converter=traced_float, default=1e-6)
    max_halvings: int = eqx.field(static=True, default=40)
    relaxation: float = eqx.field(converter=traced_float, default=1.0)

    def rejected(self, mesh, energy, gradient, direction) -> StepResult:
        """The result of no step: the input mesh, energy and carried vectors."""
        zero = jnp.zeros_like(energy)
        return StepResult(mesh, jnp.int32(0), energy, gradient, direction, zero, jnp.asarray(False))

    def search(
        self,
        problem,
        mesh,
        d,
        e0,
        k,
        keep: StepResult,
        placement: Placement | None = None,
        placing=False,
        with_update: bool = True,
    ) -> StepResult:
        """Search along `d` from `mesh` (energy `e0`) at iteration `k`; `keep` is
        returned when no step is accepted.

        With a `placement` and a true (traced) `placing`, `d` is `placement.move` and
        the search is the boundary placement (`Placement`): one trial, no energy test,
        accepted when some vertex moves. One search serves both, so the flips, the
        feasibility limit and the evaluation are in a method's compiled program once
        (`FixedPoint.step`). `with_update=False`: the evaluation without the fixed point's
        update (its direction is then zero), for a method that has no use for it.
        """
        p, tri = mesh.points, mesh.triangles
        if placement is None:
            placing = False

            def pick(placed, searched):
                return searched
        else:
            placing = jnp.asarray(placing)

            def pick(placed, searched):
                return jnp.where(placing, placed, searched)

        safety = pick(jnp.asarray(PLACE_SAFETY, p.dtype), like(self.safety, p))
        # One vertex heading into a degenerate triangle must not stall all the others:
        # vertices of triangles that would block a step of 1/2 (a placement: of all of
        # it) are slowed, or wait.
        wanted = d
        fraction = pick(jnp.asarray(1.0, p.dtype), 0.5)
        d, amax = hold_blocking(p, tri, d, safety, fraction, floor=collapse_floor(mesh))
        cap = safety * amax
        alpha = jnp.minimum(pick(jnp.asarray(1.0, p.dtype), like(self.relaxation, p)), cap)
        go = True
        if placement is not None:
            # slowed vertices (`hold_blocking`) take their slowed step, not the target
            whole = jnp.all(d == wanted, axis=-1, keepdims=True)
            snap = placing & placement.reach[:, None] & whole & (jnp.abs(d) > 0)
            go = ~placing | (alpha * jnp.max(jnp.abs(d)) > placement.tol)
        # rounding: equal energies are not an increase (1e-14 in float64; 32 ulps in
        # float32, whose sums of 1e5 terms round at that level)
        slack = max(1e-14, rounding_floor(e0.dtype, 32.0)) * jnp.abs(e0)

        def attempt(a):
            y = p + a * d
            q = problem.project(mesh, y, p)
            if placement is not None:
                # a full placement lands exactly on the target, unprojected
                q = jnp.where(placing, jnp.where(snap & (a >= 1.0), placement.targets, y), q)
            m, n_flips = problem.flip_if_due(mesh.with_points(q), k)
            e, g, dn = problem.evaluate(m, with_update=with_update)
            if dn is None:  # no update asked for
                dn = jnp.zeros_like(g)
            return m, n_flips, e, g, dn

        def cond(c):
            a, it, (_, _, e1, _, _) = c
            # a trial below min_alpha is never accepted (`ok` below): no more halvings
            # then (measured: a Lloyd direction that raised the energy at every length
            # cost 40 evaluations per try, 20 of them past min_alpha)
            more = (it == 0) | (a >= like(self.min_alpha, a))
            worse = ((e1 > e0 + slack) | ~jnp.isfinite(e1)) & (it <= self.max_halvings) & more
            # a placement has one trial
            return go & pick(it == 0, worse)

        def body(c):
            a, it, _ = c
            # the first pass tries alpha itself, then halves: one `attempt` in the
            # program, not two
            # after an over-relaxed trial, the plain step; then halvings
            a = jnp.where(it == 0, a, jnp.where(a > 1.0, jnp.minimum(1.0, cap), 0.5 * a))
            return a, it + 1, attempt(a)

        never = (mesh, jnp.int32(0), jnp.asarray(jnp.inf, e0.dtype), keep.gradient, keep.direction)
        alpha, _, out = jax.lax.while_loop(cond, body, (alpha, 0, never))
        m, n_flips, e1, g1, d1 = out
        # a step that moves no point (every moving vertex held, or a direction below
        # rounding) is not a step: the method's next direction is tried (measured: CVT
        # L-BFGS from 300 points in a disk of radius 0.02 "accepted" such steps and
        # stalled at 0.6 degrees)
        moved = jnp.any(m.points != p)
        ok = (e1 <= e0 + slack) & jnp.isfinite(e1) & (alpha >= like(self.min_alpha, alpha)) & moved
        ok = pick(go, ok)
        new = StepResult(m, n_flips, e1, g1, d1, alpha, ok)
        old = eqx.tree_at(lambda r: (r.energy, r.accepted), keep, (e0, ok))
        return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
