"""Many processes through JAX's own multi-controller runtime: a thin layer, no transport.

One program runs in every process (one per machine, or several on one machine). Each calls
:func:`initialize` first, which starts JAX's distributed runtime (``jax.distributed``); after
it ``jax.devices()`` lists the devices of *all* processes, a :class:`~jax.sharding.Mesh`
over them is global, and a ``jax.jit`` over arrays sharded on that mesh runs as one SPMD
program in which XLA inserts the collectives (all-reduce, all-gather) where the shardings
call for them. Nothing here sends a byte itself: the pieces are ``jax.distributed``,
``jax.make_array_from_process_local_data`` and ``multihost_utils.process_allgather``.

Usage (the same script in every process)::

    from jmbrl.utils import distributed as dist

    dist.initialize("10.0.0.1:1234", num_processes=2, process_id=i)   # or initialize() on SLURM
    mesh = dist.global_mesh()                                         # every device, axis "batch"
    rows = dist.local_rows(64, mesh)                                  # this process's rows
    x0 = dist.shard_batch(x0_all[rows], mesh)                         # global [64, n], sharded
    result = jax.jit(make_i2c(problem, config))(x0)                   # one SPMD program
    iterations = dist.gather(result.iterations)                       # numpy [64] everywhere

On CPU the cross-process collectives need ``jax_cpu_collectives_implementation = "gloo"``
(XLA's CPU client has no other transport between processes); :func:`initialize` sets it. On
GPUs XLA uses NCCL by itself.

The same code runs in one process without :func:`initialize`: the mesh then holds the local
devices (one CPU, or several with ``--xla_force_host_platform_device_count``) and the
helpers reduce to ``device_put``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = [
    "ProcessInfo",
    "batch_sharding",
    "fit_sharded",
    "gather",
    "global_mesh",
    "initialize",
    "local_rows",
    "make_sharded_epoch_fn",
    "process_info",
    "replicate",
    "replicated",
    "shard_batch",
    "shutdown",
]

BATCH = "batch"


class ProcessInfo(NamedTuple):
    """Where this process stands: ``process_id`` of ``num_processes``, its local devices
    and all devices of the run."""

    process_id: int
    num_processes: int
    local_device_count: int
    device_count: int
    backend: str


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: int | list[int] | None = None,
    timeout_s: int = 300,
) -> ProcessInfo:
    """Start JAX's distributed runtime in this process (call before any other JAX work).

    Args:
        coordinator: ``host:port`` of process 0's coordination service (process 0 binds it;
            the others connect). ``None`` together with ``num_processes`` and ``process_id``
            ``None`` lets JAX read them from the cluster's environment (SLURM, Open MPI,
            Kubernetes, Cloud TPU: ``jax.distributed.initialize()``'s own detection).
        num_processes: how many processes take part.
        process_id: this process's index in ``[0, num_processes)``.
        local_device_ids: the local devices this process drives (e.g. one GPU each when
            several processes share a machine); ``None``: all it sees.
        timeout_s: seconds to wait for every process to connect.

    Returns:
        :func:`process_info` after the start. Calling it again in a process whose runtime
        already runs returns the same without restarting it.
    """
    if jax.distributed.is_initialized():
        return process_info()
    # Read by XLA's CPU client when it is created, i.e. at the first JAX computation: set
    # it first. It concerns only the CPU client, so GPU runs are unaffected.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        initialization_timeout=int(timeout_s),
    )
    return process_info()


def shutdown() -> None:
    """Stop the distributed runtime (if started): every process should call it at the end,
    so that process 0's coordination service outlives the others' last collective."""
    if jax.distributed.is_initialized():
        jax.distributed.shutdown()


def process_info() -> ProcessInfo:
    """The :class:`ProcessInfo` of this process (one process: ``0`` of ``1``)."""
    return ProcessInfo(
        jax.process_index(),
        jax.process_count(),
        jax.local_device_count(),
        jax.device_count(),
        jax.default_backend(),
    )


def global_mesh(axis: str = BATCH, devices=None) -> Mesh:
    """A one-axis mesh over every device of every process (``jax.devices()``, which lists
    each process's devices together, so a process's shards are contiguous rows)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (axis,))


def batch_sharding(mesh: Mesh, axis: str = BATCH) -> NamedSharding:
    """Leading axis split over ``axis``, the rest whole: ``P(axis)``."""
    return NamedSharding(mesh, P(axis))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device: ``P()``."""
    return NamedSharding(mesh, P())


def _check_divisible(num_rows: int, mesh: Mesh, axis: str) -> None:
    size = mesh.shape[axis]
    if num_rows % size:
        raise ValueError(
            f"{num_rows} rows do not split evenly over the {size} devices of mesh axis "
            f"{axis!r}; use a multiple of {size}"
        )


def local_rows(num_rows: int, mesh: Mesh, axis: str = BATCH) -> slice:
    """The rows of a ``[num_rows, ...]`` batch sharded by :func:`batch_sharding` that this
    process's devices hold, as one slice (the mesh of :func:`global_mesh` keeps them
    contiguous)."""
    _check_divisible(num_rows, mesh, axis)
    index_map = batch_sharding(mesh, axis).addressable_devices_indices_map((num_rows,))
    starts = sorted({idx[0].indices(num_rows)[:2] for idx in index_map.values()})
    lo, hi = starts[0][0], starts[-1][1]
    if sum(b - a for a, b in starts) != hi - lo:
        raise ValueError(f"this process's rows are not contiguous in the mesh: {starts}")
    return slice(lo, hi)


def shard_batch(local: Any, mesh: Mesh, axis: str = BATCH) -> Any:
    """Global arrays, sharded over their leading axis, from each process's own rows.

    Args:
        local: a pytree of host arrays ``[n_local, ...]`` (the rows :func:`local_rows`
            names, or simply this process's part of the data: each process passes its
            own, and no process ever holds the rest). Every process passes the same
            ``n_local``; the global array stacks the processes' rows in process order.
        mesh: the mesh (:func:`global_mesh`).

    Returns:
        The same pytree of ``jax.Array`` ``[n_local * num_processes, ...]`` with
        :func:`batch_sharding` (``jax.make_array_from_process_local_data``).
    """
    sharding = batch_sharding(mesh, axis)

    def one(a):
        a = np.asarray(a)
        rows = a.shape[0] * jax.process_count()
        _check_divisible(rows, mesh, axis)
        return jax.make_array_from_process_local_data(sharding, a, (rows, *a.shape[1:]))

    return jax.tree.map(one, local)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Global fully replicated arrays from host values that every process holds alike
    (parameters, keys, constants). Keys become their raw ``key_data`` and back."""
    sharding = replicated(mesh)

    def one(a):
        if isinstance(a, jax.Array) and jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(a)
            data = one(np.asarray(jax.random.key_data(a)))
            return jax.jit(lambda d: jax.random.wrap_key_data(d, impl=impl))(data)
        a = np.asarray(a)
        return jax.make_array_from_process_local_data(sharding, a, a.shape)

    return jax.tree.map(one, tree)


def gather(tree: Any) -> Any:
    """Every leaf as a whole numpy array on every process (JAX's ``process_allgather``;
    a fully replicated or single-process array is simply fetched)."""
    from jax.experimental import multihost_utils

    def one(a):
        if not isinstance(a, jax.Array) or a.is_fully_addressable or a.is_fully_replicated:
            return np.asarray(a)
        return np.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(one, tree)


# ------------------------------------------------------------------------ sharded training
def make_sharded_epoch_fn(
    model,
    optimizer,
    num_data: int,
    batch_size: int,
    num_batches: int,
    mesh: Mesh,
    axis: str = BATCH,
) -> Callable:
    """The data-parallel epoch: ``epoch(params, stats, opt_state, consts, x, y, key) ->
    (params, stats, opt_state, loss [])``, jitted, with the outputs replicated.

    :func:`jmbrl.models.train.make_epoch_fn`'s epoch (one shuffle of all ``n`` rows of
    ``x [n, d_in]``, ``y [n, d_y]``, then a ``lax.scan`` of ``num_batches`` Adam steps on
    ``model``'s per-point loss) with each minibatch ``[batch_size, d]`` constrained to be
    split over ``axis``: every device computes the loss of its rows, and since the
    parameters are replicated XLA all-reduces the gradients (no collective is written
    here). ``batch_size`` must divide over the axis's devices.
    """
    from jmbrl.models.train import make_epoch_fn, model_loss

    _check_divisible(batch_size, mesh, axis)
    # fit's own epoch; only its minibatches [num_batches, batch_size, d] carry a sharding
    epoch = make_epoch_fn(
        model_loss(model, num_data),
        optimizer,
        batch_size,
        num_batches,
        minibatch_sharding=NamedSharding(mesh, P(None, axis)),
    )
    return jax.jit(epoch, out_shardings=replicated(mesh))


def fit_sharded(
    model,
    x: jax.Array,
    y: jax.Array,
    config=None,
    key: jax.Array | None = None,
    mesh: Mesh | None = None,
    axis: str = BATCH,
    log: Callable[[str], None] | None = print,
):
    """:func:`jmbrl.models.train.fit` with the data sharded over ``mesh`` (data parallel).

    The same procedure as ``fit`` step for step: the keys (init, split, epochs), the train /
    evaluation split, the per-epoch shuffle and minibatches, the model's loss
    (``method="loss"``), the optimiser (:func:`jmbrl.models.train.make_optimizer`) and the
    epoch loop with its stopping rule (:func:`jmbrl.models.train.run_epochs`). What differs
    is where the work runs: the data stay sharded over the devices of all processes, every
    minibatch is split over ``axis`` (:func:`make_sharded_epoch_fn`), and the parameters
    and optimiser state are replicated, so XLA computes each device's share of the loss
    and all-reduces the gradients itself. The loss curves equal ``fit``'s up to float32
    rounding (the sums run in another order).

    Why not ``fit`` itself: it converts the data to numpy (a global array is not whole in
    any one process) and puts them on one device. It would need a ``mesh`` argument that
    places the data with :func:`batch_sharding` and the variables and optimiser state with
    :func:`replicated`, a finiteness check inside ``jit``, and a sharding constraint
    ``P(None, axis)`` on each epoch's minibatches.

    Args:
        model: an :class:`~jmbrl.models.SNGP` (or ablation) module.
        x, y: ``[n, d_in]``, ``[n, d_y]``: global arrays (:func:`shard_batch`) or host
            arrays that every process holds whole (placed with :func:`batch_sharding`).
            The split's two parts and the minibatch must divide over the mesh's devices.
        config: :class:`jmbrl.models.train.TrainConfig`.
        key: PRNG key (default ``key(0)``), the same in every process.
        mesh: the mesh (default :func:`global_mesh`).
        axis: the mesh axis the data split over.
        log: progress lines, as ``fit``'s (``None``: silent).

    Returns:
        :class:`jmbrl.models.train.FitResult`; its variables are replicated global arrays.
    """
    from jmbrl.models.train import TrainConfig, check_target_width, split_draws, train_model

    config = TrainConfig() if config is None else config  # checked at construction
    mesh = global_mesh(axis) if mesh is None else mesh
    key = jax.random.key(0) if key is None else key
    rows, rep = batch_sharding(mesh, axis), replicated(mesh)
    dtype = jnp.result_type(float)
    x, y = (_as_global(a, rows, dtype) for a in (x, y))
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] == 0:
        raise ValueError(f"fit_sharded: need x [n, d_in] and y [n, d_y], got {x.shape}, {y.shape}")
    check_target_width(model, y.shape[1])
    finite = jax.jit(lambda a, b: jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(b)))
    if not bool(finite(x, y)):
        raise ValueError("fit_sharded: the inputs or targets contain NaN/inf values")

    key_init, key_split, key_epochs = jax.random.split(replicate(key, mesh), 3)
    n = x.shape[0]
    n_eval = int(round(config.eval_fraction * n)) if n > 1 else 0
    n_train = n - n_eval
    if n_train == 0:
        raise ValueError(f"fit_sharded: {n} samples leave no training data after the split")
    for count in (n_train, n_eval):
        if count:
            _check_divisible(count, mesh, axis)
    batch_size = max(1, min(config.batch_size, n_train))  # train_loop's

    @jax.jit
    def split(key, x, y):  # fit's split (the same order of the same draws), where the data are
        perm = jnp.argsort(split_draws(key, n), stable=True)
        parts = (x[perm[:n_eval]], y[perm[:n_eval]], x[perm[n_eval:]], y[perm[n_eval:]])
        return tuple(jax.lax.with_sharding_constraint(p, rows) for p in parts)

    x_eval, y_eval, x_train, y_train = split(key_split, x, y)
    variables = jax.jit(model.init, out_shardings=rep)(key_init, x_train[:1])
    # fit's own loop; only the minibatches carry a sharding, the state stays replicated
    _check_divisible(batch_size, mesh, axis)
    return train_model(
        model,
        variables,
        (x_train, y_train),
        (x_eval, y_eval),
        config,
        key_epochs,
        log,
        shardings=(NamedSharding(mesh, P(None, axis)), rep),
    )


def _as_global(a, sharding: NamedSharding, dtype) -> jax.Array:
    """``a`` as a global array of ``dtype`` with ``sharding``: a global array is cast in
    place (inside jit), a host array every process holds whole is cut per device."""
    if isinstance(a, jax.Array) and not a.is_fully_addressable:
        return jax.jit(lambda v: v.astype(dtype), out_shardings=sharding)(a)
    host = np.asarray(a, dtype)
    if host.ndim >= 1:
        _check_divisible(host.shape[0], sharding.mesh, sharding.spec[0])
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])
