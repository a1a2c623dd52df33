"""Streaming a batch larger than memory through one compiled function, chunk by chunk,
with every finished chunk on disk at once (resumable, layout-independent).

A job of n rows (patients, sweep points) is cut into chunks of `chunk` rows; row i is
made from its index alone (`make_batch(indices)`), so what row i is does not depend on
the chunk in which it is computed, the device count or the number of processes (its
numbers agree to round-off across chunk sizes, ~1e-13 relative: XLA compiles each
per-call batch size on its own; measured 2026-12-17, NPIC 1,000 steps). Each
finished chunk is one `.npz` (numpy; one array per column, leading axis = rows of the
chunk) written atomically (temp file, fsync, rename: `files.write_bytes_atomic`), and
stamped with the job's fingerprint (config + seed + code). A killed job resumes from
the chunk files: finished chunks are never recomputed, the chunk in flight is lost.

Layout: FOLDER/manifest.json (fingerprint, n, chunk, columns: written once), chunk_KKKKKK.npz,
events.jsonl (one line per chunk started / written: the audit that nothing ran twice).
With several processes (`jb.init_distributed`) every chunk is split over the devices of
all of them (`jb.shard_batch`), gathered (`jb.gather`) and written by process 0 only.
Independent workers (a SLURM job array) take chunks k with k % parts == part and
write their own chunk files into the same folder.

Statistics are computed from the chunk files one column at a time: the memory bound is
one column of every row (n x width x 8 bytes: 24 MB for 10^6 patients x 3 rings) plus
the status column, never the whole table.
"""

import io
import json
import os
import re
import time
from pathlib import Path

import numpy as np

import jaxbrace as jb

from .files import CheckpointMismatch, JobError, write_bytes_atomic, write_json

_CHUNK = re.compile(r"chunk_(\d{6})\.npz$")


class ChunkStore:
    """The chunk files of one job in `folder` (see the module doc)."""

    def __init__(self, folder, fingerprint: str, n: int, chunk: int, meta: dict | None = None):
        if n < 1 or chunk < 1:
            raise ValueError(f"ChunkStore: n and chunk must be >= 1, got n={n}, chunk={chunk}")
        self.folder, self.fingerprint = Path(folder), str(fingerprint)
        self.n, self.chunk = int(n), int(chunk)
        self.n_chunks = -(-self.n // self.chunk)
        self.meta = dict(meta or {})

    @property
    def manifest_path(self) -> Path:
        return self.folder / "manifest.json"

    def path(self, k: int) -> Path:
        return self.folder / f"chunk_{k:06d}.npz"

    def rows(self, k: int) -> tuple[int, int]:
        """[start, stop) of chunk k."""
        return k * self.chunk, min(self.n, (k + 1) * self.chunk)

    def open(self, resume: bool, write: bool = True) -> list[int]:
        """Check (or write) the manifest; returns the finished chunks.

        A folder of another job (fingerprint differs) is CheckpointMismatch; one with
        finished chunks of this job needs resume=True (JobError otherwise)."""
        if self.manifest_path.exists():
            old = json.loads(self.manifest_path.read_text())
            if old.get("fingerprint") != self.fingerprint:
                raise CheckpointMismatch(
                    f"{self.folder} holds chunks of another job (config, seed, size or code differ): "
                    "remove the folder or choose another --out")
        done = self.finished()
        if done and not resume:
            raise JobError(f"{self.folder} holds {len(done)} of {self.n_chunks} finished chunks of this job: "
                           "pass --resume to continue, or remove the folder")
        if write and not self.manifest_path.exists():
            write_json(self.manifest_path, dict(fingerprint=self.fingerprint, n=self.n, chunk=self.chunk,
                                                n_chunks=self.n_chunks, **self.meta))
        return done

    def finished(self) -> list[int]:
        """Chunks whose file is there and carries this job's fingerprint."""
        if not self.folder.is_dir():
            return []
        out = []
        for p in self.folder.iterdir():
            m = _CHUNK.match(p.name)
            if m and int(m.group(1)) < self.n_chunks:
                with np.load(p) as z:
                    if str(z["_fingerprint"]) == self.fingerprint:
                        out.append(int(m.group(1)))
        return sorted(out)

    def write(self, k: int, columns: dict, seconds: float, writer: str = "p0"):
        """Write chunk k (columns: name -> array with rows(k) leading rows), then log it."""
        start, stop = self.rows(k)
        for name, v in columns.items():
            if np.shape(v)[:1] != (stop - start,):
                raise ValueError(f"chunk {k}: column {name} has shape {np.shape(v)}, "
                                 f"expected {stop - start} rows")
        buf = io.BytesIO()
        np.savez(buf, _fingerprint=np.array(self.fingerprint), _chunk=np.array(k), **columns)
        write_bytes_atomic(self.path(k), buf.getvalue())
        self.log("written", k, writer, seconds=round(seconds, 4), rows=stop - start)

    def log(self, event: str, k: int, writer: str = "p0", **extra):
        """Append one line to events.jsonl (O_APPEND: concurrent workers do not interleave)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        line = json.dumps(dict(event=event, chunk=k, writer=writer, time=round(time.time(), 3), **extra))
        fd = os.open(self.folder / "events.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, (line + "\n").encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def events(self) -> list[dict]:
        path = self.folder / "events.jsonl"
        if not path.exists():
            return []
        return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]

    def columns(self) -> list[str]:
        with np.load(self.path(0)) as z:
            return [c for c in z.files if not c.startswith("_")]

    def column(self, name: str) -> np.ndarray:
        """One column over every row (all chunks must be finished)."""
        parts = []
        for k in range(self.n_chunks):
            with np.load(self.path(k)) as z:
                parts.append(z[name])
        return np.concatenate(parts)

    def table(self, names=None) -> dict:
        """Columns by name (default: all); the whole table in memory, for small jobs and tests."""
        return {c: self.column(c) for c in (names or self.columns())}


def run_chunks(store: ChunkStore, make_batch, compute, *, device_batch: int = 8, resume: bool = False,
               part: int = 0, parts: int = 1, index_columns=None, on_chunk=None) -> dict:
    """Compute every unfinished chunk of `store` (this worker's share) and write it.

    make_batch(indices (b,) int) -> pytree with leading axis b, row j made from indices[j]
    alone; compute(batch) -> dict name -> array (b, ...), one compiled function: b is
    always device_batch x the global device count (a chunk takes as many calls as it
    needs, the last padded with the chunk's last row, the padding dropped). Every device
    thus always computes device_batch rows, which makes a row's result bit for bit the same
    on any number of devices and processes (XLA's vectorised code differs in the last bits
    between batch sizes). With several processes every process calls this alike; process 0
    reads the folder, says which chunks are left, and writes. Every chunk file also has
    the column `row` (the row indices) and, with index_columns(indices) -> dict name ->
    numpy array, those columns (e.g. the design). on_chunk(k, rows): after each chunk.
    Returns counts and timings of this call.
    """
    import jax

    first = jax.process_index() == 0
    writer = f"p{jax.process_index()}" if parts == 1 else f"part{part}"
    mask, error = np.zeros(store.n_chunks, bool), None
    if first:
        try:
            mask[store.open(resume)] = True
        except JobError as err:  # the other processes must stop too, not wait for chunks
            error = err
    mask, failed = jb.broadcast_from_first((mask, np.array(error is not None)))
    if error is not None:
        raise error
    if bool(failed):
        raise JobError("process 0 could not open the chunk folder (its message says why)")
    mask = np.asarray(mask, bool)
    todo = [k for k in range(store.n_chunks) if not mask[k] and k % parts == part]
    n_dev = len(jax.devices())
    b = int(device_batch) * n_dev
    t_all = time.perf_counter()
    for k in todo:
        start, stop = store.rows(k)
        if first:
            store.log("started", k, writer)
        t = time.perf_counter()
        outs = []
        for s in range(start, stop, b):
            idx = np.minimum(np.arange(s, s + b), stop - 1)
            outs.append(jb.gather(compute(jb.shard_batch(make_batch(idx)))))
        if first:
            rows = np.arange(start, stop)
            cols = dict(row=rows, **(index_columns(rows) if index_columns else {}))
            cols.update({c: np.concatenate([np.asarray(o[c]) for o in outs])[:stop - start] for c in outs[0]})
            store.write(k, cols, time.perf_counter() - t, writer)
        if on_chunk is not None:
            on_chunk(k, stop - start)
    return dict(chunks_before=int(mask.sum()), chunks_computed=len(todo),
                rows_computed=sum(store.rows(k)[1] - store.rows(k)[0] for k in todo),
                seconds=round(time.perf_counter() - t_all, 3), batch=b, devices=n_dev,
                processes=jax.process_count())


def column_statistics(values: np.ndarray, ok: np.ndarray, alpha: float = 0.9) -> dict:
    """mean, std, p5/p50/p95, CVaR_alpha (mean of the worst 1 - alpha, high = worst) and a
    95 % CI of the mean over the ok rows; trailing axes (rings) kept."""
    v = np.asarray(values, float)[np.asarray(ok, bool)]
    if v.shape[0] == 0:
        return dict(n=0)
    tl = lambda a: np.asarray(a, float).tolist()
    mean = v.mean(0)
    std = v.std(0, ddof=1) if v.shape[0] > 1 else np.zeros(v.shape[1:])
    half = 1.96 * std / np.sqrt(v.shape[0])
    k = max(1, int(round((1 - alpha) * v.shape[0])))
    cvar = np.sort(v, axis=0)[-k:].mean(0)
    p5, p50, p95 = np.percentile(v, [5, 50, 95], axis=0)
    return dict(n=int(v.shape[0]), mean=tl(mean), std=tl(std), p5=tl(p5), p50=tl(p50), p95=tl(p95),
                **{f"cvar{int(round(alpha * 100))}": tl(cvar)}, ci95=[tl(mean - half), tl(mean + half)])


def summarise(store: ChunkStore, status: str = "metrics.status", names=None, alpha: float = 0.9) -> dict:
    """Status counts and `column_statistics` of every numeric column (or `names`) over the
    rows that did not diverge, read one column at a time from the chunk files."""
    st = store.column(status)
    ok = st != jb.STATUS_DIVERGED
    out = dict(n=store.n, status_counts={jb.STATUS_NAMES[s]: int(np.sum(st == s)) for s in jb.STATUS_NAMES},
               diverged_rows=int(np.sum(~ok)), columns={})
    for c in names or store.columns():
        if c == status:
            continue
        v = store.column(c)
        if np.issubdtype(v.dtype, np.floating):
            out["columns"][c] = column_statistics(v, ok, alpha)
        del v
    return out
