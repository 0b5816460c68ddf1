"""Sort-last parallel rendering over MPI: slab decomposition and image compositing.

Each rank renders the z slab it owns (:mod:`lscem.cluster.decompose`) into a full-size
partial image; :func:`composite` merges the partial images by binary swap
(:mod:`lscem.cluster.compositing`); :mod:`lscem.cluster.render` drives both for the ray
caster (:class:`MPIRenderer`, the only part that uses OpenCL). Importing this package does
not import mpi4py (so it does not initialise MPI).
"""

from .compositing import (
    ALIASES,
    OPERATORS,
    ClusterError,
    CompositeStats,
    Operator,
    abort_on_error,
    combine,
    composite,
    composite_reference,
    empty_image,
    finish_average,
    get_operator,
    plan_binary_swap,
    simulate_composite,
)
from .decompose import slab_bounds, visibility_order
from .render import (
    ALPHA_CHANNEL_PATH,
    CHANNEL_PATH,
    OPERATOR_FOR_MODE,
    DistributedVolume,
    MPIChannelFrame,
    MPIFrame,
    MPIRenderer,
    SlabSource,
    render_mpi,
    stack_partials,
    unstack_partials,
)

__all__ = [
    "ALIASES",
    "ALPHA_CHANNEL_PATH",
    "CHANNEL_PATH",
    "OPERATORS",
    "OPERATOR_FOR_MODE",
    "DistributedVolume",
    "MPIChannelFrame",
    "MPIFrame",
    "MPIRenderer",
    "SlabSource",
    "render_mpi",
    "ClusterError",
    "CompositeStats",
    "Operator",
    "abort_on_error",
    "combine",
    "composite",
    "composite_reference",
    "empty_image",
    "finish_average",
    "get_operator",
    "plan_binary_swap",
    "simulate_composite",
    "slab_bounds",
    "stack_partials",
    "unstack_partials",
    "visibility_order",
]
