"""Where the campaigns' bench runs execute: local processes or a Dask cluster.

One function for every campaign (fault, walk, parameter push): `run_all(fn, items, opts, ...)`
calls `fn(item, opts)` for each item in parallel and returns the results in completion order.
`fn` must be a top-level function (process pools and Dask workers import it); it returns one
JSON-able result, or a list of them when `flatten` is set (a fault-campaign group).
"""


def _emit(got, out, progress, flatten):
    for r in (got if flatten else [got]):
        out.append(r)
        progress(r, len(out))


def run_local(fn, items, opts, jobs, progress, flatten=False):
    from concurrent.futures import ProcessPoolExecutor, as_completed

    out = []
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        futs = [ex.submit(fn, it, opts) for it in items]
        for fut in as_completed(futs):
            _emit(fut.result(), out, progress, flatten)
    return out


def run_dask(fn, items, opts, address, jobs, progress, flatten=False):
    """address: a scheduler (tcp://host:8786) or "local" for a LocalCluster of `jobs` workers."""
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(address)
    out = []
    try:
        futs = client.map(fn, items, opts=opts, pure=False)
        for fut in as_completed(futs):
            _emit(fut.result(), out, progress, flatten)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return out


def run_all(fn, items, opts, jobs, dask=None, progress=None, flatten=False):
    progress = progress or (lambda r, i: None)
    if dask:
        return run_dask(fn, items, opts, dask, jobs, progress, flatten)
    return run_local(fn, items, opts, jobs, progress, flatten)
