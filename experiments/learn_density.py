"""A density learned end to end through the implicit derivative of the optimised mesh.

Goal (issue 15 item 5): the isotropic ODT mesh ($u = \\|x\\|^2$) optimised for a density
$\\rho_\\theta$ should minimise the interpolation error $Q(\\mathcal T, f, 1)$
(``002_37b963742fc69a97.txt`` Definition 2.2) of a given convex $f$ whose Hessian varies
strongly: here $f = \\exp(\\|x\\|^2/s)$ on $[-h, h]^2$ (``000_6d9cd82716772d5f.txt``
"Generalization", $s = 10$, $h = 5$), where $\\det\\nabla^2 f$ grows by a factor
$e^{10}\\cdot 11$ from the centre to the corners.

$\\log\\rho_\\theta = \\sum_k \\theta_k\\exp(-\\|x - m_k\\|^2/(2s^2))$, a
`LogGaussianBumps` with $g\\times g$ centres $m_k$ on a grid over $\\Omega$ and width $s$
the grid spacing: $g^2$ parameters (64 for $g = 8$), $\\theta = 0$ (uniform) to start.
Smooth on purpose: a `GridDensity` (bilinear, the first choice tried) has kinks on its
grid lines, so the quadrature energy's gradient jumps when a quadrature point crosses
one; after three outer steps (N = 500) the loop stalled at $|\\nabla E|_\\infty \\approx
10^{-3}$ with the frozen-connectivity Hessian indefinite (two negative eigenvalues,
$-3.9\\cdot10^{-3}$ against a largest $1.65$), where the implicit derivative does not
exist. One outer step: the loop (`dm.optimize`, flips included, its default boundary
trace) re-optimises the mesh for $\\rho_\\theta$ from the previous mesh;
`dm.optimized_points(..., boundary="trace")` polishes it at that connectivity, with the
sliding vertices where the loop's boundary model puts them for $\\rho_\\theta$;
$\\nabla_\\theta Q$ comes from the implicit function theorem through it (the
frozen-connectivity derivative: flips are measure-zero events) and through the boundary
model; a normalised gradient step updates $\\theta$ (see `learn`). The learned density
is resolution independent, so it is learned at one $N$ and then used, unchanged, at
every $N$ of the comparison.

The second version differs from the first (2026-12-17: $\\rho_\\theta = b + \\sum_k
e^{\\theta_k}\\phi_k$ with a floor $b$, Adam at a constant rate, the boundary held in
the derivative; `parametrization: amplitude`, `optimizer: adam`, `boundary: hold`,
`outer_steps: 16`, `lr: 0.5` in the config reproduce it) in all three;
experiments/README.md has both results and what is known of which change mattered.

Compared, from the same random starts (seeds not used for learning), with the same
loop and options:

- (a) uniform $\\rho$;
- (b) $\\rho_b = (\\det\\nabla^2 f)^{1/2}$. In 2D the ODT element density of a density
  $\\rho$ is $\\propto \\rho^{1/2}$ (the element area $a$ minimises
  $\\rho\\,c\\,a^2$ per element against the count, as for CVT), and (b)'s target element
  density is $(\\det\\nabla^2 f)^{p/(2p+n)} = (\\det\\nabla^2 f)^{1/4}$ for $p = 1$,
  $n = 2$: the mesh quasi-uniform in the metric $H_p = (\\det H)^{-1/(2p+n)}H$ of 002 §4;
- (c) the learned $\\rho_\\theta$;
- (d) ODT with $u = f$ itself (uniform $\\rho$): the function-dependent ODT, whose
  energy is exactly $Q(\\mathcal T, f, 1)$;
- the lower bound of 002 Theorem 4.2 for $n = 2$, $p = 1$:
  $N_T\\,Q \\gtrsim L C_{2,1}\\,\\|\\sqrt{\\det\\nabla^2 f}\\|_{L^{1/2}(\\Omega)}$ with
  $\\|g\\|_{L^{1/2}} = (\\int_\\Omega g^{1/2})^2$ and $L C_{2,1} = \\sqrt3/6$. The constant
  is derived here, not quoted (the seed states the bound without it; it is Chen, Sun
  and Xu's, ref. [3] of 002): for a quadratic $f$, $\\int_\\tau (f_I - f) =
  \\tfrac{|\\tau|}{24}\\sum_{e}e^T\\nabla^2 f\\,e$ (002 §3's
  $\\tfrac{1}{(n+1)(n+2)}|\\tau|\\sum|e|^2$ for $\\|x\\|^2$, mapped affinely), at least
  $\\tfrac{\\sqrt3}{6}\\sqrt{\\det\\nabla^2 f}\\,|\\tau|^2$ with equality for triangles
  equilateral in the metric of $\\nabla^2 f$; minimising $\\sum_\\tau c_\\tau|\\tau|^2$
  over the element areas at a fixed count $N_T$ gives $(\\int \\sqrt{c})^2/N_T$. It is
  asymptotic, and it ignores that the boundary cannot be tiled by equilateral
  triangles, so finite meshes sit above it. For $f = \\|x\\|^2$ on the unit square it
  gives $N_T Q \\ge 1/\\sqrt3$, the equilateral ODT limit.

Also measured, beyond the issue's list: (e) $\\rho_e = \\operatorname{tr}\\nabla^2 f$, and
its estimate $N_T Q \\approx \\tfrac{\\sqrt3}{12}(\\int_\\Omega
(\\operatorname{tr}\\nabla^2 f)^{1/2})^2$. The bound above needs triangles equilateral in
the metric of $\\nabla^2 f$; an isotropic ODT mesh ($u = \\|x\\|^2$) has triangles
equilateral in the Euclidean metric instead, for which $\\sum_e e e^T =
\\tfrac12\\sum_e|e|^2 I$, so $\\int_\\tau(f_I - f) \\approx
\\tfrac{\\sqrt3}{12}\\operatorname{tr}(\\nabla^2 f)|\\tau|^2$; the same count argument makes
the best element density $\\propto(\\operatorname{tr}\\nabla^2 f)^{1/2}$, i.e. $\\rho
\\propto \\operatorname{tr}\\nabla^2 f$. This is the best an isotropic mesh can do
asymptotically (an estimate, not a theorem: it assumes equilateral triangles), and it
differs from (b) where $\\nabla^2 f$ is anisotropic (here towards the corners, where its
eigenvalues differ by $1 + 2\\|x\\|^2/s$, up to 11).
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffmesh as dm


NAME = "learn_density"

#: $LC_{2,1}$ of 002 Theorem 4.2 (derived in the module docstring)
BOUND_CONSTANT = float(np.sqrt(3.0) / 6.0)
#: nodes per side of the log-density images saved for the figure
FIGURE_GRID = 32
#: the isotropic-mesh estimate's constant (module docstring)
ISOTROPIC_CONSTANT = float(np.sqrt(3.0) / 12.0)


def _det_hessian(f):
    return lambda x: jnp.linalg.det(jax.hessian(f)(x))


def _trace_hessian(f):
    return lambda x: jnp.trace(jax.hessian(f)(x))


def _square_integral(g, half: float, n_gauss: int) -> float:
    """$\\int_{[-h,h]^2} g$ by tensor Gauss-Legendre."""
    t, w = np.polynomial.legendre.leggauss(n_gauss)
    x = half * t
    xx, yy = np.meshgrid(x, x, indexing="ij")
    pts = jnp.asarray(np.stack([xx.ravel(), yy.ravel()], axis=1))
    vals = np.asarray(jax.vmap(g)(pts))
    return float(np.sum(np.outer(w, w).ravel() * vals) * half * half)


def _loop(mesh, energy, domain, max_steps: int):
    return dm.optimize(mesh, energy, domain=domain, max_steps=int(max_steps))


def _adam(theta, grad, state, lr, b1=0.9, b2=0.999, eps=1e-12):
    m, v, k = state
    k += 1
    m = b1 * m + (1 - b1) * grad
    v = b2 * v + (1 - b2) * grad * grad
    step = lr * (m / (1 - b1**k)) / (np.sqrt(v / (1 - b2**k)) + eps)
    return theta - step, (m, v, k)


def _bumps(amplitudes, bounds, g: int, floor: float):
    """$\\rho_\\theta$: `GaussianBumps` on a $g\\times g$ grid of centres over `bounds`."""
    centers, width = _lattice(bounds, g)
    return dm.GaussianBumps(centers, width, amplitudes, base=floor)


def _lattice(bounds, g: int):
    x0, y0, x1, y1 = bounds
    xs, ys = np.linspace(x0, x1, g), np.linspace(y0, y1, g)
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2), (x1 - x0) / (g - 1)


def _density(theta, p: dict, bounds):
    """$\\rho_\\theta$ of the configured `parametrization`: `"log"`, $\\log\\rho_\\theta =
    \\sum_k \\theta_k \\phi_k$ (`LogGaussianBumps`), or `"amplitude"`, $\\rho_\\theta = b +
    \\sum_k e^{\\theta_k}\\phi_k$ (`GaussianBumps`, the first version)."""
    g = int(p["grid"])
    if p.get("parametrization", "log") == "log":
        centers, width = _lattice(bounds, g)
        return dm.LogGaussianBumps(centers, width, theta)
    return _bumps(jnp.exp(theta), bounds, g, float(p["floor"]))


def learn(p: dict, domain, f, bounds) -> dict:
    """Descent on $\\theta$ with $\\nabla_\\theta Q$ through the implicit derivative.

    `optimizer`: `"gd"` (the default), normalised gradient steps $\\theta \\leftarrow
    \\theta - \\eta\\, g/\\|g\\|_\\infty$ kept only when $Q$ decreases (otherwise
    $\\eta$ halves and the step is retried from the best $\\theta$ and its mesh); or
    `"adam"` (the first version: Adam at a constant rate `lr`). Adam normalises each
    coordinate by its own gradient history, so coordinates with small, same-signed
    gradients all move at the full rate: measured with the amplitude parametrisation,
    25 of the 36 interior amplitudes ended within 0.3 of $e^{-3.65}$ after 16 steps,
    whatever their position (experiments/README.md)."""
    g = int(p["grid"])
    qd = int(p["quad_degree"])
    theta = np.zeros(g * g)
    state = (np.zeros_like(theta), np.zeros_like(theta), 0)
    mesh = dm.initial_mesh(domain, int(p["n_learn"]), kind=p["start"], seed=int(p["learn_seed"]))

    def loss(th, mesh):
        energy = dm.ODTEnergy(rho=_density(th, p, bounds))
        pts = dm.optimized_points(
            mesh,
            energy,
            rtol=float(p["polish_rtol"]),
            max_steps=int(p["polish_max_steps"]),
            boundary=p.get("boundary", "trace"),
        )
        return dm.interpolation_error(mesh.with_points(pts), f, 1, quad_degree=qd)

    value_and_grad = jax.value_and_grad(loss)
    history, best = [], (np.inf, theta)
    lr, best_grad, best_mesh = float(p["lr"]), None, mesh
    t0 = time.perf_counter()
    for k in range(int(p["outer_steps"])):
        rho = _density(jnp.asarray(theta), p, bounds)
        sol = _loop(mesh, dm.ODTEnergy(rho=rho), domain, p["learn_max_steps"])
        mesh = sol.mesh
        # the implicit derivative exists only where the frozen-connectivity Hessian is
        # positive definite; where the solve reports otherwise (NaN, or an error from the
        # linear solve) the step is skipped and recorded, and the next loop run moves on
        try:
            q, grad = value_and_grad(jnp.asarray(theta), mesh)
            q, grad = float(q), np.asarray(grad)
            skipped = None if np.all(np.isfinite(grad)) else "non-finite implicit derivative"
        except RuntimeError as err:
            q = float(dm.interpolation_error(mesh, f, 1, quad_degree=qd))
            grad, skipped = None, str(err).strip().splitlines()[0][:200]
        history.append(
            {
                "step": k,
                "Q": q,
                "NT_Q": q * mesh.n_triangles,
                "grad_norm": None if skipped else float(np.linalg.norm(grad)),
                "skipped": skipped,
                "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
                "loop_result": sol.result_name,
                "time_s": time.perf_counter() - t0,
            }
        )
        print(
            f"learn_density: step {k} Q {q:.6g} |grad| {history[-1]['grad_norm']}",
            f"{history[-1]['time_s']:.0f} s",
            f"skipped: {skipped}" if skipped else "",
            file=sys.stderr,
            flush=True,
        )
        if p.get("optimizer", "gd") == "adam":
            if skipped:
                continue
            if q < best[0]:
                best = (q, theta.copy())
            theta, state = _adam(theta, grad, state, float(p["lr"]))
            continue
        history[-1]["lr"] = lr
        if not skipped and q < best[0]:
            best, best_grad, best_mesh = (q, theta.copy()), grad, mesh
            history[-1]["accepted"] = True
        else:
            history[-1]["accepted"] = False
            lr *= 0.5
            mesh = best_mesh
        if best_grad is None:
            break  # the first step had no derivative: nothing to descend along
        theta = best[1] - lr * best_grad / max(float(np.max(np.abs(best_grad))), 1e-300)
    return {
        "theta": best[1],
        "best_Q": best[0],
        "history": history,
        "time_s": time.perf_counter() - t0,
        "n_learn": int(mesh.n_points),
        "n_skipped": sum(1 for h in history if h["skipped"]),
    }


def run(p: dict) -> dict:
    half = float(p["half_width"])
    domain = dm.rectangle(-half, -half, half, half)
    bounds = (-half, -half, half, half)
    f = dm.ExpSquaredNorm(float(p["scale"]))
    qd = int(p["quad_degree"])
    det, trace = _det_hessian(f), _trace_hessian(f)
    integral = _square_integral(lambda x: det(x) ** 0.25, half, int(p["n_gauss"]))
    integral_iso = _square_integral(lambda x: trace(x) ** 0.5, half, int(p["n_gauss"]))

    learned = learn(p, domain, f, bounds)
    variants = {
        "a_uniform": dm.ODTEnergy(),
        "b_metric": dm.ODTEnergy(rho=dm.DensityFunction(lambda x: jnp.sqrt(det(x)))),
        "c_learned": dm.ODTEnergy(rho=_density(jnp.asarray(learned["theta"]), p, bounds)),
        "d_odt_u_f": dm.ODTEnergy(u=f),
        "e_trace": dm.ODTEnergy(rho=dm.DensityFunction(trace)),
    }
    rows = []
    for n in p["n_eval"]:
        for seed in p["eval_seeds"]:
            start = dm.initial_mesh(domain, int(n), kind=p["start"], seed=int(seed))
            row = {"n": int(start.n_points), "seed": int(seed)}
            for key, energy in variants.items():
                t0 = time.perf_counter()
                sol = _loop(start, energy, domain, p["max_steps"])
                mesh = sol.mesh
                q = float(dm.interpolation_error(mesh, f, 1, quad_degree=qd))
                row[key] = {
                    "Q": q,
                    "n_triangles": int(mesh.n_triangles),
                    "NT_Q": q * mesh.n_triangles,
                    "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
                    "n_inverted": int(dm.count_inverted(mesh)),
                    "result": sol.result_name,
                    "iterations": sol.n_steps,
                    "time_s": time.perf_counter() - t0,
                }
            nt = row["a_uniform"]["n_triangles"]
            row["lower_bound_Q"] = BOUND_CONSTANT * integral**2 / nt
            row["isotropic_estimate_Q"] = ISOTROPIC_CONSTANT * integral_iso**2 / nt
            rows.append(row)
            print(
                f"learn_density: N = {row['n']} seed {seed}: "
                + ", ".join(f"{k} {row[k]['Q']:.4g}" for k in variants),
                file=sys.stderr,
                flush=True,
            )

    def mean_ratio(num, den):
        return float(np.mean([r[num]["Q"] / r[den]["Q"] for r in rows]))

    return {
        "function": f"exp(|x|^2 / {float(p['scale']):g}) on [-{half:g}, {half:g}]^2",
        "grid": int(p["grid"]),
        "n_parameters": int(p["grid"]) ** 2,
        "density": (
            "LogGaussianBumps: log rho = sum_k theta_k phi_k"
            if p.get("parametrization", "log") == "log"
            else "GaussianBumps: rho = floor + sum_k exp(theta_k) phi_k"
        )
        + " (phi_k Gaussians on a grid x grid lattice of centres, width = spacing)",
        "parametrization": p.get("parametrization", "log"),
        "optimizer": p.get("optimizer", "gd"),
        "boundary": p.get("boundary", "trace"),
        "bound_constant": BOUND_CONSTANT,
        "bound_integral_det_quarter": integral,
        "bound_NT_Q": BOUND_CONSTANT * integral**2,
        "isotropic_constant": ISOTROPIC_CONSTANT,
        "isotropic_integral_sqrt_trace": integral_iso,
        "isotropic_estimate_NT_Q": ISOTROPIC_CONSTANT * integral_iso**2,
        "learning": {k: v for k, v in learned.items() if k != "theta"},
        "learned_theta": learned["theta"],
        "learned_log_density": _log_density(variants["c_learned"].rho, bounds, FIGURE_GRID),
        "metric_log_density": _log_density(lambda x: jnp.sqrt(det(x)), bounds, FIGURE_GRID),
        "trace_log_density": _log_density(trace, bounds, FIGURE_GRID),
        "rows": rows,
        "mean_ratio_c_over_a": mean_ratio("c_learned", "a_uniform"),
        "mean_ratio_c_over_b": mean_ratio("c_learned", "b_metric"),
        "mean_ratio_d_over_b": mean_ratio("d_odt_u_f", "b_metric"),
        "mean_ratio_c_over_e": mean_ratio("c_learned", "e_trace"),
        "mean_ratio_e_over_b": mean_ratio("e_trace", "b_metric"),
        "c_beats_a_everywhere": all(r["c_learned"]["Q"] < r["a_uniform"]["Q"] for r in rows),
        "c_within_1pct_of_b_or_better": all(
            r["c_learned"]["Q"] <= 1.01 * r["b_metric"]["Q"] for r in rows
        ),
    }


def _log_density(rho, bounds, g: int) -> np.ndarray:
    """$\\log\\rho$ on a $g\\times g$ grid of nodes over `bounds`, mean zero (the figure)."""
    x0, y0, x1, y1 = bounds
    xs, ys = np.linspace(x0, x1, g), np.linspace(y0, y1, g)
    xx, yy = np.meshgrid(xs, ys)  # row = y, as GridDensity
    pts = jnp.asarray(np.stack([xx.ravel(), yy.ravel()], axis=1))
    val = np.log(np.asarray(jax.vmap(rho)(pts))).reshape(g, g)
    return val - val.mean()
