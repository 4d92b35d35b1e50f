"""Where chunks run: in this process on every local XLA device, or on a Dask cluster.

Every engine runs the same chunk function (:func:`.study.compute_chunk`) on
the same chunk shape, so the numbers do not depend on the engine.  Results
come back to the driver, which alone writes files (a remote cluster needs no
shared file system).

* :class:`InProcess` (no ``--scheduler``): one thread per local XLA device,
  each taking the next chunk; nothing to start.  On a CPU the device count is
  ``--xla_force_host_platform_device_count`` (the CLI's ``--host-devices``,
  default 1: on the 2-core machine two devices ran no faster than one, whose
  XLA program already keeps about 1.35 cores busy).
* :class:`Dask` (``--scheduler local:W``): a ``distributed.LocalCluster`` of W
  single-threaded worker processes; ``--scheduler tcp://HOST:8786``: a running
  cluster (``dask scheduler`` on one machine, ``dask worker tcp://HOST:8786
  --nthreads 1`` on each).  Each chunk is a task with retries, so a worker
  killed mid-run costs only its chunk.
"""

from __future__ import annotations

import queue
import threading

from .study import StudySpec, compute_chunk, get_study


class InProcess:
    """Chunks on every local XLA device (one driver thread per device)."""

    name = "in-process"

    def __init__(self, devices=None):
        import jax

        self.devices = list(devices) if devices is not None else jax.local_devices()

    def run(self, spec: StudySpec, chunks):
        chunks = list(chunks)
        if not chunks:
            return
        study = get_study(spec)
        if len(self.devices) == 1:
            for c in chunks:
                yield study.run_chunk(c, self.devices[0])
            return
        todo: queue.Queue = queue.Queue()
        for c in chunks:
            todo.put(c)
        done: queue.Queue = queue.Queue(maxsize=2 * len(self.devices))  # bounded: results are consumed as they come
        stop = threading.Event()
        compiling = threading.Lock()  # one device compiles at a time: the compiles' memory does not add up

        def worker(device):
            first = True
            while not stop.is_set():
                try:
                    c = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    if first:
                        with compiling:
                            r = study.run_chunk(c, device)
                        first = False
                    else:
                        r = study.run_chunk(c, device)
                    done.put(("ok", r))
                except BaseException as exc:  # noqa: BLE001 - handed to the driver, which re-raises
                    done.put(("error", exc))
                    return

        threads = [threading.Thread(target=worker, args=(d,), daemon=True) for d in self.devices]
        for t in threads:
            t.start()
        try:
            for _ in chunks:
                kind, item = done.get()
                if kind == "error":
                    raise item
                yield item
        finally:
            stop.set()
            for t in threads:
                t.join()


class Dask:
    """Chunks as tasks on a Dask cluster (a LocalCluster it starts, or a running scheduler)."""

    name = "dask"

    def __init__(self, scheduler: str, retries: int = 2, worker_env: dict | None = None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - an optional dependency
            raise RuntimeError("--scheduler needs dask[distributed]: pip install 'jaxauv[dask]'") from None
        self.retries = retries
        self.cluster = None
        if scheduler.startswith("local"):
            workers = 1
            if ":" in scheduler:
                try:
                    workers = int(scheduler.split(":", 1)[1])
                except ValueError:
                    workers = 0
            if workers < 1:
                from ..io import ConfigError
                raise ConfigError(f"--scheduler: {scheduler!r}: expected local:W with W >= 1")
            env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1", "OMP_NUM_THREADS": "1"}
            import jax
            cache = jax.config.jax_compilation_cache_dir
            if cache:  # the workers load what this process compiled instead of compiling it again each
                env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                           JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
            env.update(worker_env or {})
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None, env=env, silence_logs=40)
            self.client = Client(self.cluster)
            self.name = f"dask local:{workers}"
        else:
            from ..io import ConfigError
            try:
                self.client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(f"--scheduler: {scheduler}: cannot reach a Dask scheduler there "
                                  f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
            self.name = f"dask {scheduler}"

    def run(self, spec: StudySpec, chunks):
        from distributed import as_completed

        chunks = list(chunks)
        if not chunks:
            return
        key = spec.digest()
        futures = [self.client.submit(compute_chunk, spec, c, retries=self.retries, pure=False,
                                      key=f"jaxauv-chunk-{key}-{c}") for c in chunks]
        try:
            for fut in as_completed(futures):
                r = fut.result()
                fut.release()
                yield r
        finally:
            for f in futures:
                f.cancel()

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_engine(scheduler: str | None):
    """``None`` -> :class:`InProcess`; ``local``, ``local:W`` or an address -> :class:`Dask`."""
    return InProcess() if not scheduler else Dask(scheduler)
