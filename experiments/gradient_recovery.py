"""Gradient recovery from nodal values on an ODT mesh for $u = f$ (seed 002, Theorem 3.5).

``002_37b963742fc69a97.txt`` §3, formula (3.1): at an interior vertex of a triangulation
that minimises $Q(\\mathcal T, f, 1)$ for a convex $f$, the right-hand side of (3.1),
`dm.recover_gradient(mesh, f(points))`, is $\\nabla f(x_i)$. Here
$f = \\exp(\\|x\\|^2/10)$ on $[-5, 5]^2$ (`ExpSquaredNorm`), the ODT energy for $u = f$
optimised by the loop and then to a tight tolerance at frozen connectivity
(`optimized_points`), and the recovered gradient compared with $\\nabla f$ on the random
start, along the loop's iterates and on the polished optimum.

On any mesh, differentiating Lemma 3.4 at an interior vertex gives the recovery error
exactly, $\\text{recovered}_i - \\nabla f(x_i) = -3\\nabla_{x_i}E/|\\Omega_i|$ (see
`recover_gradient`), so the error follows the energy's gradient: both are reported per
iterate, and per vertex for three meshes. The energy uses quadrature of `quad_degree`,
so the relation holds up to the quadrature error of $\\int_\\Omega f$ (the
`identity_gap` columns).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffmesh as dm

from ._common import slope


NAME = "gradient_recovery"


def _star_areas(mesh) -> np.ndarray:
    """$|\\Omega_i|$: the area of the triangles around each vertex."""
    area = np.zeros(mesh.n_points)
    tri = np.asarray(mesh.triangles)
    np.add.at(area, tri.ravel(), np.repeat(np.asarray(dm.triangle_areas(mesh)), 3))
    return area


def _measure(mesh, f, energy, grad_scale):
    """Recovery error and the energy's gradient at the interior vertices of `mesh`:
    `(row, per-vertex error, per-vertex 3|g_i|/|Omega_i|)`, all relative to
    `grad_scale` = max |grad f|."""
    interior = np.asarray(mesh.vertex_kind) == dm.VertexKind.INTERIOR
    recovered = np.asarray(dm.recover_gradient(mesh, f(mesh.points)))[interior]
    exact = np.asarray(jax.vmap(jax.grad(f))(mesh.points))[interior]
    err = np.linalg.norm(recovered - exact, axis=1) / grad_scale
    g = np.asarray(energy.gradient(mesh))[interior]
    g_norm = np.linalg.norm(g, axis=1)
    predicted = 3.0 * g_norm / _star_areas(mesh)[interior] / grad_scale
    row = {
        "max_error": float(err.max()),
        "rms_error": float(np.sqrt(np.mean(err * err))),
        "grad_norm_inf": float(np.abs(g).max()),
        "grad_norm_2": float(np.linalg.norm(g)),
        "predicted_max_error": float(predicted.max()),
        "identity_gap": float(np.abs(err - predicted).max()),
        "energy": float(energy.value(mesh)),
        "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
        "n_inverted": int(dm.count_inverted(mesh)),
    }
    return row, err, predicted


@eqx.filter_jit
def _run_to(opt, state, stop_at):
    return opt.run(state, stop_at)


def run(p: dict) -> dict:
    half = float(p["half_width"])
    domain = dm.rectangle(-half, -half, half, half)
    f = dm.ExpSquaredNorm(float(p["scale"]))
    energy = dm.ODTEnergy(u=f, quad_degree=int(p["quad_degree"]))
    start = dm.initial_mesh(domain, int(p["n"]), kind="random", seed=int(p["seed"]))
    corner = np.array([half, half])
    grad_scale = float(np.linalg.norm(jax.grad(f)(corner)))  # max |grad f| on the square

    # the loop, stopped at geometrically spaced iterations to measure its iterates
    max_steps = int(p["max_steps"])
    opt = dm.make_optimizer(
        start, energy, p["method"], domain=domain, max_steps=max_steps, rtol=float(p["rtol"])
    )
    t0 = time.perf_counter()
    state = eqx.filter_jit(opt.init)(start)
    stops = sorted({0, *np.unique(np.geomspace(1, max_steps, int(p["n_records"])).astype(int))})
    iterates, per_vertex = [], {}
    for k in stops:
        state = _run_to(opt, state, jnp.int32(k))  # traced: one compilation for all
        mesh = state.mesh
        row, err, pred = _measure(mesh, f, energy, grad_scale)
        iterates.append({"iteration": int(state.k), "stage": p["method"], **row})
        if k == 0:
            per_vertex["start"] = {"error": err, "predicted": pred}
        if bool(state.done):
            break
    loop_s = time.perf_counter() - t0
    per_vertex["loop_end"] = {"error": err, "predicted": pred}
    loop_end = mesh

    # polish: Newton-CG (`optimized_points`) to rtol 1e-12 at the loop's final
    # connectivity (interior vertices)
    t0 = time.perf_counter()
    polished = loop_end.with_points(
        dm.optimized_points(loop_end, energy, rtol=float(p["polish_rtol"]))
    )
    polish_s = time.perf_counter() - t0
    row, err, pred = _measure(polished, f, energy, grad_scale)
    iterates.append({"iteration": int(state.k), "stage": "polished (Newton-CG, frozen)", **row})
    per_vertex["polished"] = {"error": err, "predicted": pred}

    # a quality mesh that is not optimal for f: the recovery is not exact there either
    reference = None
    if p["quality_reference"]:
        quality = dm.initial_mesh(domain, int(p["n"]), kind="triangle", seed=int(p["seed"]))
        reference = _measure(quality, f, energy, grad_scale)[0]
    moving = [r for r in iterates if r["max_error"] > 0 and r["grad_norm_inf"] > 0]
    return {
        "n": int(start.n_points),
        "n_interior": int(np.sum(np.asarray(start.vertex_kind) == dm.VertexKind.INTERIOR)),
        "function": f"exp(|x|^2 / {float(p['scale']):g}) on [-{half:g}, {half:g}]^2",
        "grad_scale": grad_scale,
        "method": p["method"],
        "loop_result": dm.Result(int(state.result)).name.lower(),
        "loop_iterations": int(state.k),
        "loop_time_s": loop_s,
        "polish_time_s": polish_s,
        "illegal_edges_for_u_polished": int(dm.count_illegal(polished, f)),
        "start": iterates[0],
        "loop_end": iterates[-2],
        "polished": iterates[-1],
        "quality_mesh_unoptimised": reference,
        "iterates": iterates,
        "slope_max_error_vs_grad_norm": slope(
            [r["grad_norm_inf"] for r in moving], [r["max_error"] for r in moving]
        ),
        "per_vertex": per_vertex,
    }
