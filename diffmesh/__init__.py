"""diffmesh: differentiable Optimal Delaunay Triangulation and CVT in JAX.

Importing diffmesh turns on 64-bit floats in JAX (set ``jax.config.update(
"jax_enable_x64", False)`` afterwards to work in float32; every function follows the dtype
of the mesh points).
"""

import jax as _jax


_jax.config.update("jax_enable_x64", True)

from . import io as io
from ._boundary import (
    constrain_displacement as constrain_displacement,
    project_points as project_points,
)
from ._delaunay import delaunay as delaunay, lower_hull_triangles as lower_hull_triangles
from ._density import (
    AbstractDensity as AbstractDensity,
    DensityFunction as DensityFunction,
    GaussianBumps as GaussianBumps,
    GridDensity as GridDensity,
    TanhFront as TanhFront,
    Uniform as Uniform,
    as_density as as_density,
    check_density as check_density,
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
)
from ._energy._cvt import cvt_gradient as cvt_gradient
from ._energy._odt import (
    odt_energy as odt_energy,
    odt_energy_closed_form as odt_energy_closed_form,
    odt_energy_quadrature as odt_energy_quadrature,
    odt_energy_simplices as odt_energy_simplices,
    odt_gradient as odt_gradient,
    odt_update as odt_update,
)
from ._fast import (
    loop_metrics as loop_metrics,
    odt_closed_form_fused as odt_closed_form_fused,
)
from ._flip import (
    DEFAULT_RTOL as DEFAULT_RTOL,
    count_illegal as count_illegal,
    flip_pass as flip_pass,
    flip_to_delaunay as flip_to_delaunay,
    flip_to_delaunay_reference as flip_to_delaunay_reference,
    is_illegal as is_illegal,
)
from ._functions import (
    AbstractConvexFunction as AbstractConvexFunction,
    ConvexFunction as ConvexFunction,
    ExpSquaredNorm as ExpSquaredNorm,
    QuadraticForm as QuadraticForm,
    SquaredNorm as SquaredNorm,
)
from ._geometry import (
    circumcenters as circumcenters,
    lifted_orient as lifted_orient,
    orient2d as orient2d,
    signed_areas as signed_areas,
)
from ._hull import convex_hull as convex_hull
from ._implicit import jaxopt_minimize as jaxopt_minimize, optimized_points as optimized_points
from ._initial import boundary_points as boundary_points, initial_mesh as initial_mesh
from ._mesh import (
    Mesh as Mesh,
    VertexKind as VertexKind,
    check_mesh as check_mesh,
    restore_order as restore_order,
    spatial_order as spatial_order,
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
from ._quadrature import integrate as integrate, triangle_quadrature as triangle_quadrature
from ._shard import device_mesh as device_mesh, shard_mesh as shard_mesh
from ._solve import (
    Optimizer as Optimizer,
    Result as Result,
    Solution as Solution,
    make_optimizer as make_optimizer,
    optimize as optimize,
)
from ._voronoi import (
    VoronoiCells as VoronoiCells,
    cell_moments as cell_moments,
    default_clip_capacity as default_clip_capacity,
    fan_moments as fan_moments,
    halfplanes as halfplanes,
    vertex_rings as vertex_rings,
    voronoi_cells as voronoi_cells,
)
from .io import read_mesh as read_mesh, write_mesh as write_mesh


__version__ = "0.1.0"
