"""diffmesh: differentiable Optimal Delaunay Triangulation and CVT in JAX.

Importing diffmesh turns on 64-bit floats in JAX (set ``jax.config.update(
"jax_enable_x64", False)`` afterwards to work in float32; every function follows the dtype
of the mesh points), and adds one XLA CPU compiler flag, the elemental fusion emitter, which
halves compile times (`diffmesh.xla_defaults()`; opt out with `DIFFMESH_XLA_DEFAULTS=0`).

This namespace lists what a user calls. Kernels, reference oracles and the loop's pieces
are in `diffmesh.internal` (no stability promise).
"""

from typing import TYPE_CHECKING

import jax as _jax


_jax.config.update("jax_enable_x64", True)

# before any module below creates an array (XLA reads XLA_FLAGS at the first backend)
from ._compiler import apply_xla_defaults as _apply_xla_defaults, xla_defaults as xla_defaults


_apply_xla_defaults()

from . import internal as internal, io as io
from ._angles import improve_angles as improve_angles
from ._boundary import (
    constrain_displacement as constrain_displacement,
    project_points as project_points,
    trace_targets as trace_targets,
)
from ._delaunay import delaunay as delaunay
from ._density import (
    AbstractDensity as AbstractDensity,
    DensityFunction as DensityFunction,
    GaussianBumps as GaussianBumps,
    GridDensity as GridDensity,
    LogGaussianBumps as LogGaussianBumps,
    TanhFront as TanhFront,
    Uniform as Uniform,
    as_density as as_density,
)
from ._domain import (
    Polygon as Polygon,
    disk as disk,
    l_shape as l_shape,
    rectangle as rectangle,
    square_with_hole as square_with_hole,
    unit_square as unit_square,
)
from ._energy._base import (
    AbstractEnergy as AbstractEnergy,
    CVTEnergy as CVTEnergy,
    ODTEnergy as ODTEnergy,
    cvt_energy as cvt_energy,
    odt_energy as odt_energy,
)
from ._energy._odt import odt_energy_simplices as odt_energy_simplices, odt_update as odt_update
from ._flip import (
    count_illegal as count_illegal,
    flip_pass as flip_pass,
    flip_to_delaunay as flip_to_delaunay,
    is_illegal as is_illegal,
)
from ._free import (
    free_site_mesh as free_site_mesh,
    strip_ghosts as strip_ghosts,
)
from ._functions import (
    AbstractConvexFunction as AbstractConvexFunction,
    ConvexFunction as ConvexFunction,
    ExpSquaredNorm as ExpSquaredNorm,
    QuadraticForm as QuadraticForm,
    SquaredNorm as SquaredNorm,
)
from ._generate import (
    coarse_start as coarse_start,
    generate_mesh as generate_mesh,
    split_uniform as split_uniform,
)
from ._geometry import (
    circumcenters as circumcenters,
    lifted_orient as lifted_orient,
    orient2d as orient2d,
    signed_areas as signed_areas,
)
from ._hull import convex_hull as convex_hull
from ._initial import boundary_points as boundary_points, initial_mesh as initial_mesh
from ._locate import (
    interpolate as interpolate,
    locate as locate,
    nearest_vertex as nearest_vertex,
)
from ._mesh import (
    Mesh as Mesh,
    VertexKind as VertexKind,
    check_mesh as check_mesh,
    pad_mesh as pad_mesh,
    restore_order as restore_order,
    spatial_order as spatial_order,
    strip_padding as strip_padding,
)
from ._metrics import (
    angles as angles,
    circumradii as circumradii,
    count_inverted as count_inverted,
    edge_lengths as edge_lengths,
    interpolation_error as interpolation_error,
    is_self_centered as is_self_centered,
    max_angle as max_angle,
    max_min_containment_radius as max_min_containment_radius,
    mesh_quality as mesh_quality,
    min_angle as min_angle,
    min_containment_radius as min_containment_radius,
    power_function as power_function,
    radius_ratio as radius_ratio,
    triangle_areas as triangle_areas,
    weighted_edge_sum as weighted_edge_sum,
)
from ._options import SolverOptions as SolverOptions
from ._plot import plot_mesh as plot_mesh, save_figure as save_figure
from ._quadrature import integrate as integrate, triangle_quadrature as triangle_quadrature
from ._recovery import recover_gradient as recover_gradient
from ._shard import (
    device_mesh as device_mesh,
    initialize_distributed as initialize_distributed,
    shard_mesh as shard_mesh,
)
from ._solution import HISTORY_KEYS as HISTORY_KEYS, Result as Result, Solution as Solution
from ._solve import (
    METHODS as METHODS,
    Optimizer as Optimizer,
    default_method as default_method,
    make_optimizer as make_optimizer,
    optimize as optimize,
)
from ._voronoi import VoronoiCells as VoronoiCells, voronoi_cells as voronoi_cells
from .io import read_mesh as read_mesh, write_mesh as write_mesh


__version__ = "0.2.0"

# Names that moved to `diffmesh.internal` in 0.2.0; `dm.<name>` keeps working, with a
# DeprecationWarning, until the next release.
_MOVED = (
    "DEFAULT_RTOL",
    "cell_moments",
    "check_density",
    "cvt_gradient",
    "default_clip_capacity",
    "fan_moments",
    "flip_to_delaunay_reference",
    "halfplanes",
    "jaxopt_minimize",
    "loop_metrics",
    "lower_hull_triangles",
    "odt_closed_form_fused",
    "odt_energy_closed_form",
    "odt_energy_quadrature",
    "odt_gradient",
    "vertex_rings",
)


# Loaded on first use: the implicit derivative brings optimistix's and lineax's imports
# (0.17 s measured, a twelfth of `import diffmesh`), which the loop's default methods
# never need.
_LAZY = {"optimized_points": "._implicit"}

if TYPE_CHECKING:
    from ._implicit import optimized_points as optimized_points


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    if name in _MOVED:
        import warnings

        warnings.warn(
            f"`diffmesh.{name}` moved to `diffmesh.internal.{name}`; the old name goes in "
            "the next release.",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(internal, name)
    raise AttributeError(f"module 'diffmesh' has no attribute {name!r}")
