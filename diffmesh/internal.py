"""Kernels, reference oracles and the pieces of the optimisation loop.

For tests, benchmarks and people extending diffmesh; no stability promise (the public API
is `diffmesh`). Each name is documented where it is defined.
"""

from typing import TYPE_CHECKING

from ._boundary import local_spacing as local_spacing
from ._delaunay import lower_hull_triangles as lower_hull_triangles
from ._density import check_density as check_density
from ._descent import diagonal_newton_direction as diagonal_newton_direction
from ._energy._base import (
    CVT_ALGORITHMS as CVT_ALGORITHMS,
    autodiff_value_grad_update as autodiff_value_grad_update,
)
from ._energy._cvt import cvt_gradient as cvt_gradient
from ._energy._odt import (
    odt_energy_closed_form as odt_energy_closed_form,
    odt_energy_of_triangles as odt_energy_of_triangles,
    odt_energy_quadrature as odt_energy_quadrature,
    odt_gradient as odt_gradient,
)
from ._fast import (
    compact_indices as compact_indices,
    loop_metrics as loop_metrics,
    odt_closed_form_fused as odt_closed_form_fused,
)
from ._flip import (
    DEFAULT_RTOL as DEFAULT_RTOL,
    flip_to_delaunay_reference as flip_to_delaunay_reference,
)
from ._free import (
    check_free_sites as check_free_sites,
    confine as confine,
    ghost_points as ghost_points,
    has_ghosts as has_ghosts,
    restricted_triangles as restricted_triangles,
)
from ._mesh import host_array as host_array, is_padding as is_padding
from ._methods import (
    AbstractMethod as AbstractMethod,
    FixedPoint as FixedPoint,
    Minimiser as Minimiser,
    Step as Step,
    make_minimiser as make_minimiser,
)
from ._options import (
    FIXED_POINT_METHODS as FIXED_POINT_METHODS,
    FLIP_SCHEDULES as FLIP_SCHEDULES,
    MEMORY as MEMORY,
    SOLVER_METHODS as SOLVER_METHODS,
    OptionError as OptionError,
)
from ._problem import Problem as Problem
from ._safeguarded import Safeguarded as Safeguarded, diagonal_inverse as diagonal_inverse
from ._search import FeasibleBacktracking as FeasibleBacktracking, StepResult as StepResult
from ._shard import sharded_devices as sharded_devices
from ._solve import LoopState as LoopState
from ._voronoi import (
    cell_moments as cell_moments,
    default_clip_capacity as default_clip_capacity,
    fan_moments as fan_moments,
    halfplanes as halfplanes,
    vertex_rings as vertex_rings,
)


if TYPE_CHECKING:
    from ._implicit import jaxopt_minimize as jaxopt_minimize


def __getattr__(name):
    # loaded on first use, with optimistix and lineax (`diffmesh.__init__`, `_LAZY`)
    if name == "jaxopt_minimize":
        from ._implicit import jaxopt_minimize

        return jaxopt_minimize
    raise AttributeError(f"module 'diffmesh.internal' has no attribute {name!r}")
